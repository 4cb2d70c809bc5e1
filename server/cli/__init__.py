"""The ``stalkbot`` command line. Importing this package registers every command."""

from server.cli import arm as _arm  # noqa: F401
from server.cli import cylinder as _cylinder  # noqa: F401
from server.cli import demo as _demo  # noqa: F401
from server.cli import evaluate as _evaluate  # noqa: F401
from server.cli import frontend as _frontend  # noqa: F401
from server.cli import grasp as _grasp  # noqa: F401
from server.cli import stalks as _stalks  # noqa: F401
from server.cli import twin as _twin  # noqa: F401
from server.cli.app import app, main

__all__ = ["app", "main"]
