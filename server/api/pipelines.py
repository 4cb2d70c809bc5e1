"""``GET /api/pipelines`` and ``GET /api/pipelines/{name}/params``: each pipeline's parameter
model as JSON schema, its named sets and their values (the console builds its form from it)."""

from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel

from pipeline.registry import PIPELINES
from pipeline.results import PipelineName
from server.api.deps import CurrentUser
from server.api.responses import SIGNED_IN

router = APIRouter(prefix="/pipelines", tags=["pipelines"], responses=SIGNED_IN)


class PipelineInfo(BaseModel):
    name: PipelineName
    description: str


class PipelineParams(BaseModel):
    """``defaults`` are the set a run uses unless told (``default_set``); ``sets`` holds
    every named set's values (``thesis``: the thesis's table); ``schema`` is the model's JSON
    schema with its bounds."""

    name: PipelineName
    default_set: str
    defaults: dict[str, Any]
    sets: dict[str, dict[str, Any]]
    json_schema: dict[str, Any]


@router.get("", response_model=list[PipelineInfo])
def list_pipelines(user: CurrentUser) -> list[PipelineInfo]:
    """The detection pipelines."""
    return [PipelineInfo(name=p.name, description=p.description) for p in PIPELINES.values()]


@router.get("/{name}/params", response_model=PipelineParams)
def pipeline_params(name: PipelineName, user: CurrentUser) -> PipelineParams:
    """The parameter model of pipeline ``name``: JSON schema, named sets, defaults."""
    entry = PIPELINES[name]
    sets = {k: make().model_dump(mode="json") for k, make in entry.parameter_sets.items()}
    return PipelineParams(
        name=name,
        default_set=entry.default_set,
        defaults=sets[entry.default_set],
        sets=sets,
        json_schema=entry.params_model.model_json_schema(),
    )
