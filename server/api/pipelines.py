"""``GET /api/pipelines`` and ``GET /api/pipelines/{name}/params``: each pipeline's parameter
model as JSON schema, its named sets and their values (the console builds its form from it)."""

from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel

from server.api.deps import CurrentUser
from server.services.tasks import presets

router = APIRouter(prefix="/pipelines", tags=["pipelines"])

PipelineName = Literal["cylinder", "stalks", "grasp"]
DESCRIPTIONS = {
    "cylinder": "A: cylinder RANSAC on an arm-camera cloud (thesis ch. 5, Table 5.1)",
    "stalks": "B: stalks in a stitched cloud (thesis ch. 6, Algorithm 2, Table 6.1)",
    "grasp": "C: grasp points in mast-camera frames (thesis ch. 7, Table 7.1)",
}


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
    """The three detection pipelines."""
    return [PipelineInfo(name=n, description=d) for n, d in DESCRIPTIONS.items()]  # type: ignore[arg-type]


@router.get("/{name}/params", response_model=PipelineParams)
def pipeline_params(name: PipelineName, user: CurrentUser) -> PipelineParams:
    """The parameter model of pipeline ``name``: JSON schema, named sets, defaults."""
    known = presets(name)
    sets = {k: make().model_dump(mode="json") for k, make in known["sets"].items()}
    model = type(known["sets"][known["default"]]())
    return PipelineParams(
        name=name,
        default_set=known["default"],
        defaults=sets[known["default"]],
        sets=sets,
        json_schema=model.model_json_schema(),
    )
