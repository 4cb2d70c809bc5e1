"""A finished run's output in the store: its cloud (the stitched one, or its dataset's frame)
and one row per detected stalk. The API's runs and the batch runner store a run the same way."""

from __future__ import annotations

from typing import Any

from sqlmodel import Session, select

from server.store.models import Cloud, Detection, Run


def store_run_output(
    session: Session,
    run: Run,
    value: dict[str, Any],
    *,
    stitched_path: str | None,
    user_id: int | None,
) -> None:
    """Attach to ``run`` what :func:`server.services.tasks.detect_on_dataset` answered (``value``):
    the stitched cloud at ``stitched_path`` (relative to the data directory; None if the run
    stitched nothing) or else the dataset's frame cloud it ran on, its timings and its
    detections, in the caller's transaction."""
    result = value["result"]
    if stitched_path is not None:
        facts = {k: v for k, v in value["stitched"].items() if k != "path"}
        cloud = Cloud(
            name=f"run {run.id} stitched",
            path=stitched_path,
            dataset_id=run.dataset_id,
            pose=value["pose"],
            user_id=user_id,
            **facts,
        )
        session.add(cloud)
        session.flush()
        run.cloud_id = cloud.id
    elif "frame_cloud" in value:
        query = select(Cloud).where(
            Cloud.dataset_id == run.dataset_id, Cloud.frame_index == value["frame_cloud"]
        )
        first = session.exec(query).first()
        run.cloud_id = None if first is None else first.id
    run.timings_s = result.get("timings_s")
    session.add(run)
    session.flush()
    for k, s in enumerate(result.get("stalks", [])):
        session.add(
            Detection(
                run_id=run.id,
                k=k,
                base=list(s["base"]),
                top=list(s["top"]),
                radius_m=s.get("radius"),
                score=s.get("score"),
            )
        )
