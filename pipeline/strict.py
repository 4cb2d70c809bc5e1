"""Parameters read as strictly as their JSON Schema is written.

A pipeline's parameter models are lax, as pydantic's defaults are: ``false`` or ``"1"`` for a
number, ``3.5`` cut to an integer field. The command line and the library want that (a
parameter file's ``"0.5"`` is 0.5); a request to the API does not: a client generated from the
schema must be told no where the schema says no. :class:`StrictJson` reads a model that way
without a second copy of the model.
"""

from __future__ import annotations

from typing import Any

from pydantic import GetCoreSchemaHandler, TypeAdapter
from pydantic_core import core_schema, to_json


def whole(v: Any) -> Any:
    """A whole float as the integer it is (JSON Schema's ``integer`` holds ``3.0``); anything
    else as it came, for a strict ``int`` to take or refuse."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


def wholes(value: Any) -> Any:
    """:func:`whole` through dicts, lists and tuples."""
    if isinstance(value, dict):
        return {k: wholes(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [wholes(v) for v in value]
    return whole(value)


class StrictJson:
    """``Annotated[Model, StrictJson()]``: a model of another package's (a pipeline's parameter
    model) in a request, read as strictly as its schema is written: the value is validated as
    the JSON it is, in pydantic's strict mode (a number is a JSON number, an array a tuple's
    items), where the model's own lax fields would take ``false`` or ``"1"`` for a number. The
    model must take its own JSON back (no validator before its fields': they would see Python
    values, which strict mode reads as Python's)."""

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        adapter: TypeAdapter[Any] = TypeAdapter(source)

        def validate(value: Any, inner: core_schema.ValidatorFunctionWrapHandler) -> Any:
            if not isinstance(value, dict):
                return inner(value)  # a model already, or refused by the model as it is
            # NaN stays NaN, to be refused; 3.0 is JSON Schema's integer, as Integer takes it
            text = to_json(wholes(value), inf_nan_mode="constants")
            return adapter.validate_json(text, strict=True)

        return core_schema.no_info_wrap_validator_function(validate, handler(source))
