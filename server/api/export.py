"""``/api/export``: the store in other systems' formats.

``GET /api/export/brapi`` answers the penetrometer readings and stalk counts as BrAPI v2.1
(:mod:`server.services.export.brapi_export` says what becomes what): without ``?resource=``, one
JSON object ``{"observationVariables", "observationUnits", "observations"}`` of three BrAPI list
responses; with ``?resource=observationvariables|observationunits|observations``, that list
response alone. ``?page=`` (from 0) and ``?pageSize=`` (default 1000, BrAPI's) page each list
as BrAPI does: ``metadata.pagination`` has the page, its size, the total count and pages. The
export is built whole from the store and then paged, which is quick for the thousands of
readings a season holds.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from server.api.deps import CurrentUser, SessionDep
from server.api.responses import SIGNED_IN
from server.api.schemas import MAX_ID
from server.services.export.brapi import (
    ListResponse,
    Observation,
    ObservationUnit,
    ObservationVariable,
    dump,
)
from server.services.export.brapi_export import export_store

router = APIRouter(prefix="/export", tags=["export"], responses=SIGNED_IN)

MAX_PAGE_SIZE = 10_000
BrapiResource = Literal["observationvariables", "observationunits", "observations"]


class BrapiDocument(BaseModel):
    """The whole export: a BrAPI list response per list."""

    observationVariables: ListResponse[ObservationVariable]  # noqa: N815 -- BrAPI's names
    observationUnits: ListResponse[ObservationUnit]  # noqa: N815
    observations: ListResponse[Observation]


class BrapiObservationVariables(ListResponse[ObservationVariable]):
    """``?resource=observationvariables``."""


class BrapiObservationUnits(ListResponse[ObservationUnit]):
    """``?resource=observationunits``."""


class BrapiObservations(ListResponse[Observation]):
    """``?resource=observations``."""


@router.get(
    "/brapi",
    response_model=None,
    responses={
        200: {
            "description": "the whole export, or the one list ``resource`` names",
            "model": BrapiDocument
            | BrapiObservationVariables
            | BrapiObservationUnits
            | BrapiObservations,
        }
    },
)
def export_brapi(
    session: SessionDep,
    user: CurrentUser,
    resource: Annotated[
        BrapiResource | None, Query(description="one list only (default: all three)")
    ] = None,
    page: Annotated[int, Query(ge=0, le=MAX_ID, description="page, from 0")] = 0,
    page_size: Annotated[
        int, Query(alias="pageSize", ge=1, le=MAX_PAGE_SIZE, description="items per page")
    ] = 1000,
) -> JSONResponse:
    """Penetrometer readings and stalk counts as BrAPI v2.1 JSON (observation variables,
    units and observations), paged as BrAPI pages."""
    export = export_store(session)
    if resource is None:
        return JSONResponse(export.document(page, page_size))
    return JSONResponse(dump(export.envelope(resource, page, page_size)))
