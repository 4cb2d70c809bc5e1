"""The ``stalkbot`` command line (:mod:`server.cli.app`); one module per command group."""

from server.cli.app import app, main

__all__ = ["app", "main"]
