"""The REST API: one router per resource, all under ``/api``."""

from fastapi import APIRouter

from server.api import (
    batches,
    clouds,
    datasets,
    export,
    health,
    ingest,
    jobs,
    labels,
    maps,
    pipelines,
    plots,
    readings,
    review,
    robot,
    robot_field,
    runs,
    studies,
    viewer,
)

api_router = APIRouter()
# The robot's routes first: a request is matched against the routes in order, and the e-stop,
# the heartbeat and the state are the ones that must not wait behind the others' matching.
api_router.include_router(robot.router)
api_router.include_router(robot_field.router)
for module in (
    health,
    jobs,
    clouds,
    datasets,
    ingest,
    runs,
    batches,
    pipelines,
    labels,
    plots,
    readings,
    review,
    studies,
    maps,
    viewer,
    export,
):
    api_router.include_router(module.router)
