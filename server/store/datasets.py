"""A dataset's records: the dataset row and one cloud row per frame, from the facts a worker
found in the dataset's folder (:func:`server.services.tasks.dataset_facts`)."""

from __future__ import annotations

from typing import Any

from sqlmodel import Session

from server.store.models import Cloud, Dataset, Job


def record_dataset(
    session: Session, job: Job, facts: dict[str, Any], rel: str, name: str, kind: str
) -> Dataset:
    """The dataset row and one cloud row per frame, from
    :func:`server.services.tasks.dataset_facts`."""
    ds = Dataset(
        name=name,
        kind=kind,
        path=rel,
        profile=facts["profile"],
        seed=facts["seed"],
        frames=len(facts["frames"]),
        manifest_sha256=facts["manifest_sha256"],
        has_truth=facts["has_truth"],
        generator=facts["generator"],
        job_id=job.id,
        user_id=job.user_id,
    )
    session.add(ds)
    session.flush()
    for f in facts["frames"]:
        cloud_facts = {k: v for k, v in f.items() if k not in ("index", "cloud", "pose")}
        session.add(
            Cloud(
                name=f"{name} frame {f['index']}",
                path=f"{rel}/{f['cloud']}",
                dataset_id=ds.id,
                frame_index=f["index"],
                pose=f["pose"],
                user_id=job.user_id,
                **cloud_facts,
            )
        )
    return ds
