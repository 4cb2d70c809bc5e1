"""The REST API: one router per resource, all under ``/api``."""

from fastapi import APIRouter

from server.api import (
    clouds,
    datasets,
    export,
    health,
    ingest,
    jobs,
    labels,
    pipelines,
    plots,
    readings,
    review,
    robot,
    robot_field,
    runs,
    viewer,
)

api_router = APIRouter()
for module in (
    health,
    jobs,
    clouds,
    datasets,
    ingest,
    runs,
    pipelines,
    labels,
    plots,
    readings,
    review,
    viewer,
    export,
):
    api_router.include_router(module.router)
api_router.include_router(robot.router)
api_router.include_router(robot_field.router)
