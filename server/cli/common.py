"""What the command modules share: the one-line failure, parameter files, and option defaults
read from the library's parameter models (so no number is written twice)."""

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from pydantic import BaseModel, ValidationError

from pipeline.errors import StalkbotError
from pipeline.results import first_validation_error, read_json

Model = TypeVar("Model", bound=BaseModel)


def fail(message: str) -> NoReturn:
    """Raise the error a command uses to stop with ``message`` (no traceback)."""
    raise StalkbotError(message)


def read_model(path: Path, model: type[Model], what: str) -> Model:
    """A parameter or configuration model from a JSON file (missing keys take the defaults),
    or a one-line error: ``PATH: not WHAT (field: problem)``."""
    try:
        return model.model_validate(read_json(path))
    except ValidationError as exc:
        fail(f"{path}: not {what} ({first_validation_error(exc)})")


def build_model(model: type[Model], what: str, **values: Any) -> Model:
    """``model(**values)`` from command-line options, or a one-line error naming the option."""
    try:
        return model(**values)
    except ValidationError as exc:
        err = exc.errors()[0]
        option = "--" + str(err["loc"][0]).replace("_", "-") if err["loc"] else what
        fail(f"bad {what}: {option}: {err['msg']}")


def default(model: type[BaseModel], field: str) -> Any:
    """The default of ``model.field``: a command-line option's default comes from here."""
    info = model.model_fields[field]
    return info.get_default(call_default_factory=True)


def argument_default(function: Callable[..., Any], name: str) -> Any:
    """The default of ``function``'s keyword ``name``, for an option that passes it on."""
    value = inspect.signature(function).parameters[name].default
    if value is inspect.Parameter.empty:
        raise TypeError(f"{function.__qualname__}() has no default for {name!r}")
    return value


def vector_text(values: Any) -> str:
    """A vector as the ``x,y,z`` text a command-line option takes."""
    return ",".join(f"{float(v):g}" for v in values)
