"""BrAPI v2.1 models (pydantic), written from the specification's own schema files: the
``brapi-V2.1`` branch of github.com/plantbreeding/BrAPI, ``Specification/``:

- ``BrAPI-Phenotyping/ObservationUnits/Schemas/``: ``ObservationUnitNewRequest.yaml``,
  ``ObservationUnit.yaml``, ``ObservationUnitPosition.yaml``, ``ObservationUnitLevel.yaml``,
  ``ObservationUnitLevelRelationship.yaml``, ``ObservationTreatment.yaml``;
- ``BrAPI-Phenotyping/ObservationVariables/Schemas/``: ``ObservationVariableNewRequest.yaml``,
  ``ObservationVariable.yaml``;
- ``BrAPI-Phenotyping/Observations/Schemas/``: ``ObservationNewRequest.yaml``,
  ``Observation.yaml``, ``SeasonObs.yaml``;
- ``Components/Schemas/``: ``VariableBaseClass.yaml``, ``TraitBaseClass.yaml``,
  ``MethodBaseClass.yaml``, ``ScaleBaseClass.yaml``, ``DataTypes.yaml`` (TraitDataType),
  ``ObservationUnitHierarchyLevel.yaml``, ``OntologyReference.yaml``,
  ``ExternalReferences.yaml``, ``geoJSON.yaml``, ``metadata.yaml`` (the response envelope).

Field names are the specification's (camelCase, ``fileURL``, ``referenceID``), required fields
are its ``required`` lists, enums its ``enum`` lists. The specification leaves its objects open
(no ``additionalProperties: false``), but these models forbid unknown keys and do not coerce
types: what stalkbot writes and what the tests' BrAPI server receives must be exactly the
specification's, so a misspelt key or a number where a string belongs fails. Optional fields
are omitted when dumped (:func:`dump`), as BrAPI servers expect. ``*NewRequest`` models are
the bodies of the ``POST`` endpoints (no DbId); the others are what a server answers.
"""

# ruff: noqa: N815 -- the specification's camelCase names are the fields' names

from __future__ import annotations

import math
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

BRAPI_VERSION = "2.1"
SPEC = "github.com/plantbreeding/BrAPI, branch brapi-V2.1, Specification/BrAPI-Phenotyping"

Item = TypeVar("Item", bound=BaseModel)

Timestamp = Annotated[AwareDatetime, Field(strict=False)]
"""ISO 8601 date-time with its zone (``format: date-time``); parsed from JSON text, which
strict mode would refuse."""
AdditionalInfo = dict[str, str]
"""``additionalInfo``: the specification's ``additionalProperties: {type: string}``."""


class Spec(BaseModel):
    """A BrAPI object: unknown keys and coerced types are refused."""

    model_config = ConfigDict(extra="forbid", strict=True)


# --- Components/Schemas --------------------------------------------------------------------


class ExternalReference(Spec):
    """An item of ``ExternalReferences`` (``referenceID`` is deprecated in v2.1)."""

    referenceId: str | None = None
    referenceID: str | None = None
    referenceSource: str | None = None


class DocumentationLink(Spec):
    URL: str | None = None
    type: Literal["OBO", "RDF", "WEBPAGE"] | None = None


class OntologyReference(Spec):
    documentationLinks: list[DocumentationLink] | None = None
    ontologyDbId: str
    ontologyName: str
    version: str | None = None


class PointGeometry(Spec):
    coordinates: list[float] = Field(min_length=2)
    type: Literal["Point"]


class PolygonGeometry(Spec):
    coordinates: list[list[Annotated[list[float], Field(min_length=2)]]]
    type: Literal["Polygon"]


class GeoJSON(Spec):
    """One GeoJSON feature (RFC 7946) on WGS84: a point or a polygon."""

    geometry: Annotated[PointGeometry | PolygonGeometry, Field(discriminator="type")] | None = None
    type: Literal["Feature"] | None = None


class TraitBaseClass(Spec):
    additionalInfo: AdditionalInfo | None = None
    alternativeAbbreviations: list[str] | None = None
    attribute: str | None = None
    attributePUI: str | None = None
    entity: str | None = None
    entityPUI: str | None = None
    externalReferences: list[ExternalReference] | None = None
    mainAbbreviation: str | None = None
    ontologyReference: OntologyReference | None = None
    status: str | None = None
    synonyms: list[str] | None = None
    traitClass: str | None = None
    traitDescription: str | None = None
    traitName: str
    traitPUI: str | None = None


class MethodBaseClass(Spec):
    additionalInfo: AdditionalInfo | None = None
    bibliographicalReference: str | None = None
    description: str | None = None
    externalReferences: list[ExternalReference] | None = None
    formula: str | None = None
    methodClass: str | None = None
    methodName: str
    methodPUI: str | None = None
    ontologyReference: OntologyReference | None = None


TraitDataType = Literal["Code", "Date", "Duration", "Nominal", "Numerical", "Ordinal", "Text"]


class Category(Spec):
    label: str | None = None
    value: str | None = None


class ValidValues(Spec):
    """``min`` and ``max`` (integers) are deprecated in v2.1 for ``minimumValue`` and
    ``maximumValue`` (strings); servers still on v2.0 read only the former."""

    categories: list[Category] | None = None
    max: int | None = None
    maximumValue: str | None = None
    min: int | None = None
    minimumValue: str | None = None


class ScaleBaseClass(Spec):
    additionalInfo: AdditionalInfo | None = None
    dataType: TraitDataType | None = None
    decimalPlaces: int | None = None
    externalReferences: list[ExternalReference] | None = None
    ontologyReference: OntologyReference | None = None
    scaleName: str
    scalePUI: str | None = None
    units: str | None = None
    validValues: ValidValues | None = None


class VariableTrait(TraitBaseClass):
    """``VariableBaseClass.trait``: a trait, its DbId optional."""

    traitDbId: str | None = None


class VariableMethod(MethodBaseClass):
    """``VariableBaseClass.method``: a method, its DbId optional."""

    methodDbId: str | None = None


class VariableScale(ScaleBaseClass):
    """``VariableBaseClass.scale``: a scale, its DbId required (the specification's)."""

    scaleDbId: str


class VariableBaseClass(Spec):
    additionalInfo: AdditionalInfo | None = None
    commonCropName: str | None = None
    contextOfUse: list[str] | None = None
    defaultValue: str | None = None
    documentationURL: str | None = None
    externalReferences: list[ExternalReference] | None = None
    growthStage: str | None = None
    institution: str | None = None
    language: str | None = None
    method: VariableMethod
    ontologyReference: OntologyReference | None = None
    scale: VariableScale
    scientist: str | None = None
    status: str | None = None
    submissionTimestamp: Timestamp | None = None
    synonyms: list[str] | None = None
    trait: VariableTrait


# --- ObservationVariables ------------------------------------------------------------------


class ObservationVariableNewRequest(VariableBaseClass):
    """The body item of ``POST /variables``."""

    observationVariableName: str
    observationVariablePUI: str | None = None


class ObservationVariable(ObservationVariableNewRequest):
    """A trait, a method and a scale: the context of an observation."""

    observationVariableDbId: str


# --- ObservationUnits ----------------------------------------------------------------------

PositionCoordinateType = Literal[
    "LONGITUDE",
    "LATITUDE",
    "PLANTED_ROW",
    "PLANTED_INDIVIDUAL",
    "GRID_ROW",
    "GRID_COL",
    "MEASURED_ROW",
    "MEASURED_COL",
]
"""``positionCoordinateXType`` / ``YType``; ``MEASURED_ROW`` / ``MEASURED_COL`` are "the
distance in meters from a defined 0-th row / column"."""


class ObservationUnitLevel(Spec):
    """``ObservationUnitHierarchyLevel`` (levelName, levelOrder) with a ``levelCode``."""

    levelCode: str | None = None
    levelName: str | None = None
    levelOrder: int | None = None


class ObservationUnitLevelRelationship(ObservationUnitLevel):
    observationUnitDbId: str | None = None


class ObservationUnitPosition(Spec):
    entryType: Literal["CHECK", "TEST", "FILLER"] | None = None
    geoCoordinates: GeoJSON | None = None
    observationLevel: ObservationUnitLevel | None = None
    observationLevelRelationships: list[ObservationUnitLevelRelationship] | None = None
    positionCoordinateX: str | None = None
    positionCoordinateXType: PositionCoordinateType | None = None
    positionCoordinateY: str | None = None
    positionCoordinateYType: PositionCoordinateType | None = None


class ObservationTreatment(Spec):
    factor: str | None = None
    modality: str | None = None


class ObservationUnitNewRequest(Spec):
    """The body item of ``POST /observationunits`` (the specification requires none of it)."""

    additionalInfo: AdditionalInfo | None = None
    crossDbId: str | None = None
    crossName: str | None = None
    externalReferences: list[ExternalReference] | None = None
    germplasmDbId: str | None = None
    germplasmName: str | None = None
    locationDbId: str | None = None
    locationName: str | None = None
    observationUnitName: str | None = None
    observationUnitPUI: str | None = None
    observationUnitPosition: ObservationUnitPosition | None = None
    programDbId: str | None = None
    programName: str | None = None
    seedLotDbId: str | None = None
    seedLotName: str | None = None
    studyDbId: str | None = None
    studyName: str | None = None
    treatments: list[ObservationTreatment] | None = None
    trialDbId: str | None = None
    trialName: str | None = None


# --- Observations --------------------------------------------------------------------------


class SeasonObs(Spec):
    """``season`` is deprecated in v2.1 for ``seasonName``."""

    season: str | None = None
    seasonDbId: str
    seasonName: str | None = None
    year: int | None = None


class ObservationNewRequest(Spec):
    """The body item of ``POST /observations``: ``value`` is always a string."""

    additionalInfo: AdditionalInfo | None = None
    collector: str | None = None
    externalReferences: list[ExternalReference] | None = None
    geoCoordinates: GeoJSON | None = None
    germplasmDbId: str | None = None
    germplasmName: str | None = None
    observationTimeStamp: Timestamp | None = None
    observationUnitDbId: str | None = None
    observationUnitName: str | None = None
    observationVariableDbId: str | None = None
    observationVariableName: str | None = None
    season: SeasonObs | None = None
    studyDbId: str | None = None
    uploadedBy: str | None = None
    value: str | None = None


class Observation(ObservationNewRequest):
    """A value of a variable observed on a unit."""

    observationDbId: str


class ObservationUnit(ObservationUnitNewRequest):
    """A plot or a plant observed (``observations`` only when a client asks for them)."""

    observationUnitDbId: str
    observations: list[Observation] | None = None


# --- The response envelope (Components/Schemas/metadata.yaml) -------------------------------


class Pagination(Spec):
    """``basePagination``: pages count from 0; ``pageSize`` is the number of items returned."""

    currentPage: int = Field(ge=0)
    pageSize: int = Field(ge=0)
    totalCount: int | None = Field(None, ge=0)
    totalPages: int | None = Field(None, ge=0)


class Status(Spec):
    message: str
    messageType: Literal["DEBUG", "ERROR", "WARNING", "INFO"]


class DataFile(Spec):
    fileDescription: str | None = None
    fileMD5Hash: str | None = None
    fileName: str | None = None
    fileSize: int | None = None
    fileType: str | None = None
    fileURL: str


class Metadata(Spec):
    datafiles: list[DataFile] | None = None
    pagination: Pagination | None = None
    status: list[Status] | None = None


class ListResult(Spec, Generic[Item]):
    data: list[Item]


class ListResponse(Spec, Generic[Item]):
    """A list response: ``{"@context"?, "metadata", "result": {"data": [...]}}``."""

    model_config = ConfigDict(serialize_by_alias=True, validate_by_name=True)

    context: list[str] | None = Field(None, alias="@context")
    metadata: Metadata
    result: ListResult[Item]


def pagination(total: int, page: int, page_size: int) -> tuple[slice, Pagination]:
    """The slice of ``total`` items page ``page`` of ``page_size`` selects, and its pagination
    (``totalPages = ceil(totalCount / pageSize requested)``, the specification's formula)."""
    start = min(page * page_size, total)
    stop = min(start + page_size, total)
    pages = math.ceil(total / page_size)
    return slice(start, stop), Pagination(
        currentPage=page, pageSize=stop - start, totalCount=total, totalPages=pages
    )


def envelope(
    model: type[Item],
    items: list[Item],
    *,
    page: int = 0,
    page_size: int | None = None,
    status: list[Status] | None = None,
) -> ListResponse[Item]:
    """Page ``page`` (of ``page_size``; default: everything on one page) of ``items`` (of
    ``model``) as a BrAPI list response."""
    size = max(len(items), 1) if page_size is None else page_size
    selected, paging = pagination(len(items), page, size)
    # parametrised by the item model: a response typed by the bound alone would dump each
    # item as a bare BaseModel, without its fields
    return ListResponse[model](  # type: ignore[valid-type]
        metadata=Metadata(datafiles=[], pagination=paging, status=status or []),
        result=ListResult[model](data=items[selected]),  # type: ignore[valid-type]
    )


def dump(model: BaseModel) -> Any:
    """A model as BrAPI JSON: the specification's names, optional fields left out."""
    return model.model_dump(mode="json", by_alias=True, exclude_none=True)
