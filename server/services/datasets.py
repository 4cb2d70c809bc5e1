"""Twin fields generated as jobs: a worker writes the dataset into a fresh folder under
``datasets/`` of the data directory, and the job's end records it in one transaction."""

from __future__ import annotations

import uuid
from typing import Any

from sqlmodel import Session

from pipeline.twin.request import TwinRequest
from server.services.jobs import JobManager
from server.services.tasks import generate_twin
from server.settings import Settings
from server.store.datasets import record_dataset
from server.store.models import Job


def submit_twin(
    jobs: JobManager,
    settings: Settings,
    body: TwinRequest,
    user_id: int | None,
) -> Job:
    """Start generating the twin ``body`` asks for as a job (its result names the dataset)."""
    rel = f"datasets/{uuid.uuid4().hex}"
    (settings.data / "datasets").mkdir(parents=True, exist_ok=True)
    name = f"twin {body.profile} seed {body.seed}"

    def store(session: Session, job: Job, facts: dict[str, Any]) -> dict[str, Any]:
        ds = record_dataset(session, job, facts, rel, name, "twin")
        return {"dataset_id": ds.id}

    return jobs.submit(
        "twin",
        generate_twin,
        (body.model_dump(), str(settings.data / rel)),
        store,
        params=body.model_dump(),
        user_id=user_id,
    )
