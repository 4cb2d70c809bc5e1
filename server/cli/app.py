"""The ``stalkbot`` command: the Typer application and its command groups.

Command modules register themselves on these groups; :func:`main` turns user errors
(:class:`pipeline.errors.StalkbotError`) into one line on stderr and a non-zero exit, and prints
library warnings as one line each, so a user never sees a traceback for their own mistake.
"""

import sys
import warnings
from pathlib import Path
from typing import NoReturn, TypeVar

import typer
from pydantic import BaseModel, ValidationError

from pipeline.errors import StalkbotError
from pipeline.results import first_validation_error, read_json

app = typer.Typer(
    name="stalkbot",
    help="Find stalks in stereo point clouds, grasp them and measure rind strength.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
twin_app = typer.Typer(help="Digital-twin sorghum fields with known truth.", no_args_is_help=True)
stereo_app = typer.Typer(help="Stereo matching: disparity maps and clouds.", no_args_is_help=True)
detect_app = typer.Typer(help="Run a detection pipeline on a cloud.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks that print measured figures.", no_args_is_help=True)
arm_app = typer.Typer(help="The arm, gripper and penetrometer.", no_args_is_help=True)
app.add_typer(twin_app, name="twin")
app.add_typer(stereo_app, name="stereo")
app.add_typer(detect_app, name="detect")
app.add_typer(bench_app, name="bench")
app.add_typer(arm_app, name="arm")

EXIT_USER_ERROR = 1


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: str | None = None,
) -> None:
    print(f"warning: {message}", file=sys.stderr)


def fail(message: str) -> NoReturn:
    """Raise the error a command uses to stop with ``message`` (no traceback)."""
    raise StalkbotError(message)


Model = TypeVar("Model", bound=BaseModel)


def read_model(path: Path, model: type[Model], what: str) -> Model:
    """A parameter or configuration model from a JSON file (missing keys take the defaults),
    or a one-line error: ``PATH: not WHAT (field: problem)``."""
    try:
        return model.model_validate(read_json(path))
    except ValidationError as exc:
        fail(f"{path}: not {what} ({first_validation_error(exc)})")


def main() -> None:
    """Entry point of the ``stalkbot`` console script."""
    warnings.showwarning = _one_line_warning
    try:
        app()
    except StalkbotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
