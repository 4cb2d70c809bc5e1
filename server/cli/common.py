"""What the command modules share: the one-line failure, parameter files, option defaults
read from the library's parameter models (so no number is written twice), and the server's
settings and store for the commands that work on it."""

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import typer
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


Data = Annotated[
    Path | None, typer.Option(help="data directory [STALKBOT_DATA, or the user's data folder]")
]
"""The ``--data`` option of every command that works on the server's store."""


def server_settings(**given: Any) -> Any:
    """The server's settings: the options given (None: not given), then the environment's
    ``STALKBOT_*`` / ``DATABASE_URL``, then the defaults."""
    from server.settings import Settings

    return build_model(
        Settings, "server settings", **{k: v for k, v in given.items() if v is not None}
    )


def open_store(data: Path | None, *, create: bool = False) -> tuple[Any, Any]:
    """The server's settings and its store's engine, migrated to the newest revision. Without
    ``create`` a SQLite store that does not exist yet is a one-line error (a command that
    reads the store has nothing to read); with it the data folder and the store are made."""
    from sqlalchemy.engine import make_url

    from server.store.db import make_engine, migrate

    settings = server_settings(data=data)
    url = settings.database()
    if create:
        settings.data.mkdir(parents=True, exist_ok=True)
    else:
        try:
            parsed = make_url(url)
        except Exception:  # SQLAlchemy's ArgumentError; make_engine says what is wrong with it
            parsed = None
        if parsed is not None and parsed.get_backend_name() == "sqlite":
            path = Path(parsed.database or "")
            if not path.is_file():
                fail(f"no stalkbot store at {path} (stalkbot serve --data DIR makes one)")
    engine = make_engine(url)
    migrate(engine)
    return settings, engine
