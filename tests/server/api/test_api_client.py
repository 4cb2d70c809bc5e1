"""A client generated from the app's /openapi.json reads its answers: datamodel-code-generator
writes pydantic models from the document (no network), and plain HTTP answers from a served app
are parsed into them: a run with its result, a job, a reading with its force trace, and the two
error shapes (``ErrorPublic`` for a 404, ``HTTPValidationError`` for a 422). Each parse gives
back the JSON it read, so a field the document leaves out, or types differently, fails."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import httpx
import pytest
from api_support import Api, live_server

pytestmark = pytest.mark.slow  # the generator takes a few seconds, the run more


@pytest.fixture(scope="module")
def generated(api: Api, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The models datamodel-code-generator writes from the app's document, imported (as a
    module of its own while the tests run: its generic models are made at import)."""
    tmp = tmp_path_factory.mktemp("client")
    document, models = tmp / "openapi.json", tmp / "stalkbot_models.py"
    document.write_text(json.dumps(api.client.get("/openapi.json").json()))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "datamodel_code_generator",
            "--input",
            str(document),
            "--input-file-type",
            "openapi",
            "--output-model-type",
            "pydantic_v2.BaseModel",
            "--output",
            str(models),
            "--target-python-version",
            "3.11",
            "--disable-timestamp",
            "--formatters",
            "builtin",
        ],
        check=True,
        timeout=120,
    )
    spec = importlib.util.spec_from_file_location("stalkbot_models", models)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules[spec.name]


@pytest.fixture(scope="module")
def http(api: Api) -> Iterator[httpx.Client]:
    """Plain HTTP to the app served on a free port, as a viewer (who may read everything)."""
    with live_server(api.app) as url, httpx.Client(base_url=url, timeout=30) as client:
        client.headers.update(api.auth("viewer"))
        yield client


def parsed(model: Any, response: httpx.Response, status: int) -> Any:
    """``response``'s body as the generated ``model``, checked to give back the same JSON."""
    assert response.status_code == status, response.text
    value = model.model_validate_json(response.content)
    assert value.model_dump(mode="json", by_alias=True) == response.json()
    return value


def test_a_generated_client_reads_a_run_and_its_job(
    generated: ModuleType, http: httpx.Client, cylinder_run: dict[str, Any]
) -> None:
    run = parsed(generated.RunPublic, http.get(f"/api/runs/{cylinder_run['id']}"), 200)
    assert run.status.value == "done" and run.pipeline.value == "cylinder"
    assert run.result is not None and len(run.result.stalks) == len(
        cylinder_run["result"]["stalks"]
    )
    job = parsed(generated.JobPublic, http.get(f"/api/jobs/{cylinder_run['id']}"), 200)
    assert job.status.value == "done" and job.progress == 1.0


def test_a_generated_client_reads_a_reading(
    api: Api, generated: ModuleType, http: httpx.Client
) -> None:
    plot = api.ok("POST", "/api/plots", "labeller", json={"row": "client", "plot": "1"})
    body = {
        "plot_id": plot["id"],
        "force_n": 61.5,
        "diameter_m": 0.018,
        "force_trace_n": [0.0, 30.0, 61.5, 12.0],
        "trace_t_s": [0.0, 0.01, 0.02, 0.03],
        "taken_at": "2026-06-01T10:00:00Z",
    }
    reading_id = api.ok("POST", "/api/readings", "labeller", json=body)["id"]
    reading = parsed(generated.ReadingDetail, http.get(f"/api/readings/{reading_id}"), 200)
    assert reading.plot_id == plot["id"] and reading.force_trace_n == body["force_trace_n"]
    assert reading.taken_at.utcoffset() is not None  # the document's date-time has a zone


def test_a_generated_client_reads_both_error_shapes(
    generated: ModuleType, http: httpx.Client
) -> None:
    missing = parsed(generated.ErrorPublic, http.get("/api/runs/2147483647"), 404)
    assert "2147483647" in missing.detail
    error = parsed(generated.HTTPValidationError, http.get("/api/runs?limit=0"), 422)
    assert [e.loc for e in error.detail] == [["query", "limit"]]
