"""The REST API: one router per resource, all under ``/api``."""

from fastapi import APIRouter

from server.api import clouds, datasets, health, jobs, pipelines, runs

api_router = APIRouter()
for module in (health, jobs, clouds, datasets, runs, pipelines):
    api_router.include_router(module.router)
