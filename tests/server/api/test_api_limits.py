"""The server's limits over HTTP: a job over the bounds on queued and running jobs is 429 with
Retry-After (server/services/jobs.py's admission, server/app.py's handler), and a request over a
cost bound is 422 naming the limit before anything is queued (server/api/schemas.py, the routes)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from typing import Any

import pytest
from api_support import Api, open_api
from jobs_support import hold, keep

TINY_TWIN = {"profile": "duo3d", "frames": 1, "scale": 0.1, "stereo": False}


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    """An app of the module's own: at most 2 jobs per user and 3 in all."""
    with open_api(tmp_path_factory.mktemp("limits"), max_jobs_per_user=2, max_jobs_total=3) as api:
        yield api


def _post_twin(api: Api, token: str) -> tuple[int, dict[str, str], dict[str, Any]]:
    r = api.client.post(
        "/api/datasets/twin", json=TINY_TWIN, headers={"Authorization": f"Bearer {token}"}
    )
    return r.status_code, dict(r.headers), r.json()


def test_over_the_bounds_a_submit_is_429_with_retry_after(limited: Api) -> None:
    api, jobs = limited, limited.app.state.jobs
    me = api.ok("GET", "/api/me")["id"]
    # two jobs of the operator's that take a while and no CPU
    held = [
        int(jobs.submit("hold", hold, (60.0,), keep, where="thread", user_id=me).id or 0)
        for _ in range(2)
    ]
    code, headers, body = _post_twin(api, api.tokens["operator"])
    assert code == 429, body
    assert int(headers["retry-after"]) >= 1
    assert str(body["detail"]).startswith(
        "you have 2 jobs queued or running (the most per user, STALKBOT_MAX_JOBS_PER_USER); "
        "wait for one to end or cancel one: POST /api/jobs/{id}/cancel"
    )
    assert api.ok("GET", "/api/jobs", params={"kind": "twin"})["total"] == 0  # nothing stored

    other = api.user(f"second-{uuid.uuid4().hex[:6]}", "operator")
    code, _, body = _post_twin(api, other)
    assert code == 202, body  # another user is admitted: 3 jobs in all now
    started = [int(body["id"])]
    third = api.user(f"third-{uuid.uuid4().hex[:6]}", "operator")
    code, headers, body = _post_twin(api, third)
    assert code == 429 and "(the most in total, STALKBOT_MAX_JOBS_TOTAL)" in str(body["detail"])
    assert int(headers["retry-after"]) >= 1

    api.ok("POST", f"/api/jobs/{held[0]}/cancel")
    assert api.wait(held[0])["status"] == "cancelled"
    code, _, body = _post_twin(api, api.tokens["operator"])
    assert code == 202, body  # one of the operator's ended: admitted again
    started.append(int(body["id"]))
    for job_id in [held[1], *started]:
        api.ok("POST", f"/api/jobs/{job_id}/cancel")
        assert api.wait(job_id, timeout_s=60)["status"] == "cancelled"


def test_a_request_over_a_cost_bound_is_422_naming_it(limited: Api) -> None:
    api = limited
    jobs_before = api.ok("GET", "/api/jobs")["total"]

    def refused(path: str, body: dict[str, Any]) -> str:
        r = api.client.post(path, json=body, headers=api.auth())
        assert r.status_code == 422, (path, r.status_code, r.text)
        return r.text

    big = {"profile": "flash", "frames": 55, "scale": 1.0}
    text = refused("/api/datasets/twin", big)
    assert "1,004 megapixels" in text and "at most 1,000 (MAX_TWIN_MEGAPIXELS)" in text
    too_many = refused("/api/datasets/twin", {"profile": "duo3d", "frames": 201})
    assert '"loc":["body","frames"]' in too_many and "less than or equal to 200" in too_many
    assert "at most 100 items" in refused("/api/maps", {"dataset_ids": list(range(1, 102))})
    batch = {"dataset_ids": list(range(1, 502)), "pipeline": "cylinder"}
    assert "at most 500 items" in refused("/api/batches", batch)
    assert "less than or equal to 500" in refused(
        "/api/studies", {"pipeline": "cylinder", "trials": 501}
    )
    assert api.ok("GET", "/api/jobs")["total"] == jobs_before  # nothing was queued
