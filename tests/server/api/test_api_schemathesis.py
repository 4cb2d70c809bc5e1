"""schemathesis against the app's own OpenAPI document: every operation, positive and negative
examples (a bounded number each), sent with an operator's token to a real server (uvicorn on a
free port of 127.0.0.1), and no answer may be a server error (5xx).

Nothing is excluded: the state WebSocket is not in the OpenAPI document, and the rest can run
here. A job an example starts (a twin, a run, a drive, a measurement) is cancelled at once, so
the examples do not queue minutes of work; a drive or a measurement nobody sends heartbeats for
stops itself within the supervisor's 0.5 s. Some objects exist before the examples run (a
cloud, a label, a plot, a reading, a finished run), so small ids reach past the 404s."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from api_support import CYLINDER_FAST, Api, live_server, open_api, stalk_cloud, upload
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from pipeline.cloud import PointCloud, write_cloud
from server.app import create_app
from server.settings import Settings

EXAMPLES = 12
"""Per operation; 42 operations with positive and negative examples keep the test near 30 s."""

JOB_ROUTES = {
    ("POST", "/api/datasets/twin"),
    ("POST", "/api/runs"),
    ("POST", "/api/robot/move"),
    ("POST", "/api/robot/measure"),
    ("POST", "/api/maps"),
    ("POST", "/api/batches"),
}


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, str]]:
    """An app of the module's own with a few objects, served over HTTP."""
    tmp = tmp_path_factory.mktemp("fuzz")
    with open_api(tmp / "data") as api:
        xyz = np.random.default_rng(0).uniform(-0.5, 0.5, (200, 3))
        upload(api, write_cloud(PointCloud(xyz), tmp / "small.ply"))
        cloud_id = upload(api, stalk_cloud(tmp / "stalk.ply", world=True)).json()["id"]
        body = {"cloud_id": cloud_id, "pipeline": "cylinder", "params": CYLINDER_FAST}
        run_id = api.ok("POST", "/api/runs", json=body)["id"]
        assert api.wait(run_id)["status"] == "done"
        label = {"cloud_id": 1, "base": [0, 0, 0], "top": [0, 0, 1], "radius": 0.01}
        label_id = api.ok("POST", "/api/labels", "labeller", json=label)["id"]
        plot_id = api.ok("POST", "/api/plots", "labeller", json={"row": "1", "plot": "1"})["id"]
        reading = {"label_id": label_id, "plot_id": plot_id, "force_n": 70.0}
        api.ok("POST", "/api/readings", "labeller", json=reading)
        with live_server(api.app) as url:
            yield api, url


def _document() -> dict[str, Any]:
    """The app's OpenAPI document (an app that is never started: the document is the same)."""
    return create_app(Settings(data=Path("unused"))).openapi()


schema = schemathesis.openapi.from_dict(_document())


@pytest.mark.slow
@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)
def test_no_operation_answers_a_server_error(case: Any, fuzzed: tuple[Api, str]) -> None:
    api, url = fuzzed
    response = case.call_and_validate(
        base_url=url, headers=api.auth("operator"), checks=[not_a_server_error], timeout=30
    )
    assert response.status_code < 500, (case.method, case.path, response.text[:300])
    if (case.method.upper(), case.path) in JOB_ROUTES and response.status_code == 202:
        job_id = response.json()["id"]
        api.client.post(f"/api/jobs/{job_id}/cancel", headers=api.auth())


def test_the_document_has_every_operation(fuzzed: tuple[Api, str]) -> None:
    api, _ = fuzzed
    paths = api.app.openapi()["paths"]
    operations = sum(len(ops) for ops in paths.values())
    assert operations >= 40, operations
    for path, ops in paths.items():
        for method, op in ops.items():
            ok = [code for code in op["responses"] if code.startswith("2")]
            assert ok, (method, path)
            if method == "delete":
                continue
            content = op["responses"][ok[0]].get("content") or {}
            if "application/json" in content:
                # FastAPI documents an empty schema for a JSON answer without a model
                assert content["application/json"].get("schema"), (method, path, "no model")
            else:  # a file (CSV, PNG, a cloud, an MCAP): only downloaded
                assert method == "get", (method, path, "answers no JSON")
