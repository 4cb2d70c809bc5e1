"""The error answers each route documents, composed from shared parts, and the one way a route
refuses a value the schema cannot check (:func:`invalid`, a 422 of FastAPI's own shape).

Every error the app answers itself has the body :class:`~server.api.schemas.ErrorPublic`
(``{"detail": str}``); a 422 always has FastAPI's ``HTTPValidationError`` (``detail``: a list of
``{loc, msg, type}``, ``loc`` naming the field), which FastAPI documents on every route that
takes input. A route lists its answers as ``responses=answers(SIGNED_IN, OPERATOR, ...)``.
"""

from __future__ import annotations

from typing import Any

from fastapi.exceptions import RequestValidationError

from server.api.schemas import ErrorPublic

Responses = dict[int | str, dict[str, Any]]

_RETRY_AFTER = {
    "description": "seconds to wait before trying again",
    "required": True,
    "schema": {"type": "integer", "minimum": 0},
}


def error(description: str, headers: dict[str, Any] | None = None) -> dict[str, Any]:
    """One documented error answer: ``{"detail": str}`` with ``description``."""
    answer: dict[str, Any] = {"model": ErrorPublic, "description": description}
    if headers:
        answer["headers"] = headers
    return answer


def answers(*parts: Responses) -> Responses:
    """The parts' answers in one ``responses=`` (a later part's code replaces an earlier's)."""
    out: Responses = {}
    for part in parts:
        out.update(part)
    return out


def conflict(description: str) -> Responses:
    """409: the request is well formed, but what it names is not in a state to allow it."""
    return {409: error(description)}


def not_found(description: str) -> Responses:
    """404 for an object the route looks up itself (not by the path dependencies)."""
    return {404: error(description)}


STORE: Responses = {
    503: error(
        "the store cannot be reached or written just now (PostgreSQL down, SQLite locked)",
        {"Retry-After": _RETRY_AFTER},
    ),
    507: error("the store's disk, or the data folder, is full"),
}
"""A route that reads or writes the store."""

SIGNED_IN: Responses = {
    401: error(
        "no bearer token, or one the server does not know",
        {
            "WWW-Authenticate": {
                "description": "Bearer",
                "required": True,
                "schema": {"type": "string"},
            }
        },
    ),
    **STORE,
}
"""A route that needs a token (any role); its user is read from the store."""

LABELLER: Responses = {403: error("the token's user is a viewer; this needs a labeller or above")}
OPERATOR: Responses = {403: error("the token's user is not an operator")}

PATH_ID: Responses = {
    404: error("the object the path's id names does not exist (or the id is not a whole number)")
}
"""A route with an object's id in its path (the dependencies of :mod:`server.api.deps`); the
route's ``{name:int}`` takes digits only, so a literal path beside it (``/api/labels/export.csv``)
is never read as an id."""

BODY: Responses = {
    400: error("the body cannot be parsed (not JSON, or broken multipart), or its size is garbled"),
    411: error("a chunked upload: send the body with a Content-Length"),
    413: error("the body is larger than the server takes (STALKBOT_MAX_UPLOAD_BYTES)"),
}
"""A POST, PUT or PATCH: the body limit (:class:`server.app.BodyLimit`) and its parsing."""

UPLOAD: Responses = {
    **BODY,
    400: error("the file cannot be read as what the route takes (the reader's reason)"),
    415: error("the file's name does not end in a suffix the route takes"),
}
"""A multipart file upload."""

JOB: Responses = {
    429: error(
        "too many jobs queued or running (the user's or the server's bound)",
        {"Retry-After": _RETRY_AFTER},
    ),
}
"""A route that queues a job (:class:`server.services.jobs.TooManyJobs`)."""

FILE_GONE: Responses = {410: error("the stored file is missing from the data folder")}

ROBOT: Responses = conflict(
    "the robot refused: e-stopped, faulted, busy, out of its limits, or no controller"
)
"""A route that commands the robot's controller."""


def csv_file(description: str) -> Responses:
    """200 as a CSV download."""
    return {
        200: {"description": description, "content": {"text/csv": {"schema": {"type": "string"}}}}
    }


def binary_file(description: str, media_type: str = "application/octet-stream") -> Responses:
    """200 as a file download of ``media_type``."""
    schema = {"type": "string", "format": "binary"}
    return {200: {"description": description, "content": {media_type: {"schema": schema}}}}


def invalid(
    loc: tuple[str | int, ...], msg: str, kind: str = "value_error"
) -> RequestValidationError:
    """A 422 for a value the schema cannot check (the route's own rule), in FastAPI's shape:
    ``loc`` names the field (``("body", "dataset_ids")``), ``msg`` what is wrong."""
    return RequestValidationError([{"loc": loc, "msg": msg, "type": kind}])
