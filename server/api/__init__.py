"""The REST API: one router per resource, all under ``/api``."""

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

ROUTERS = (
    # The robot's routes first: a request is matched against the routes in order, and the
    # e-stop, the heartbeat and the state must not wait behind the others' matching.
    robot.router,
    robot_field.router,
    health.router,
    jobs.router,
    clouds.router,
    datasets.router,
    ingest.router,
    runs.router,
    batches.router,
    pipelines.router,
    labels.router,
    plots.router,
    readings.router,
    review.router,
    studies.router,
    maps.router,
    viewer.router,
    export.router,
)
"""Every resource's router, each included in the app under ``/api`` (not through one router
holding them: FastAPI matches a request through every level of included routers)."""
