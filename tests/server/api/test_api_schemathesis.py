"""schemathesis against the app's own OpenAPI document: every operation, positive and negative
examples (a bounded number each), sent with an operator's token to a real server (uvicorn on a
free port of 127.0.0.1), every check schemathesis has: no server error, every status code,
content type, header and body as documented, every schema-valid request accepted and every
schema-invalid one refused, and a request without the token refused (401).

Nothing is excluded: the state WebSocket is not in the OpenAPI document, and the rest can run
here. A job an example starts (a twin, a run, a drive, a measurement) is cancelled at once, so
the examples do not queue minutes of work; a drive or a measurement nobody sends heartbeats for
stops itself within the supervisor's 0.5 s. Some objects exist before the examples run (a
cloud, a label, a plot, a reading, a finished run), so small ids reach past the 404s.

A few rules are beyond JSON Schema (schemathesis.toml beside this file, which a command-line
run reads too); each is stated in its operation's description, and only there may a
schema-valid request be refused, with the status named."""

from __future__ import annotations

import secrets
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from api_support import CYLINDER_FAST, Api, live_server, open_api, stalk_cloud, upload
from hypothesis import HealthCheck, settings
from schemathesis.config import SchemathesisConfig
from sqlmodel import Session

from pipeline.cloud import PointCloud, write_cloud
from server.app import create_app
from server.settings import Settings
from server.store.models import Role, User
from server.store.users import hash_token

EXAMPLES = 8
"""Per operation; 67 operations with positive and negative examples keep the test near a
minute."""

TOKEN = secrets.token_urlsafe(32)
"""An operator's bearer token, on every case but those schemathesis makes to go without one
(they must answer 401); the cases are made before the app is, so the token is made first."""

SEQUENCES = 20
"""Sequences of calls along the document's links (schemathesis's examples of its stateful
phase)."""

JOB_ROUTES = {
    ("POST", "/api/datasets/twin"),
    ("POST", "/api/runs"),
    ("POST", "/api/robot/move"),
    ("POST", "/api/robot/jog"),
    ("POST", "/api/robot/measure"),
    ("POST", "/api/robot/capture"),
    ("POST", "/api/maps"),
    ("POST", "/api/batches"),
    ("POST", "/api/studies"),
    ("POST", "/api/datasets/ingest"),
}

CONFIG = Path(__file__).with_name("schemathesis.toml")
"""The rules beyond JSON Schema: for each operation with one, the statuses a schema-valid
request may still get (read by the command line's run too)."""
ALWAYS = {"2xx", "3xx", "401", "403", "404", "409", "429"}
"""What a schema-valid request may get anywhere."""


def unstated() -> dict[tuple[str, str], list[int]]:
    """(method, path) -> the statuses its rules beyond JSON Schema answer (CONFIG's)."""
    out = {}
    for op in tomllib.loads(CONFIG.read_text())["operations"]:
        method, path = op["include-name"].split(" ", 1)
        expected = op["checks"]["positive_data_acceptance"]["expected-statuses"]
        assert set(expected) >= ALWAYS, op
        out[(method, path)] = sorted(int(s) for s in set(expected) - ALWAYS)
    return out


def _config() -> SchemathesisConfig:
    data = tomllib.loads(CONFIG.read_text())
    data["auth"] = {"openapi": {"HTTPBearer": {"bearer": TOKEN}}}
    return SchemathesisConfig.from_dict(data)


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
        with Session(api.app.state.engine) as session:
            session.add(User(name="fuzzer", role=Role.operator, token_hash=hash_token(TOKEN)))
            session.commit()
        with live_server(api.app) as url:
            yield api, url


def _document() -> dict[str, Any]:
    """The app's OpenAPI document (an app that is never started: the document is the same)."""
    return create_app(Settings(data=Path("unused"))).openapi()


schema = schemathesis.openapi.from_dict(_document(), config=_config())


@pytest.mark.slow
@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)
def test_every_operation_answers_as_documented(case: Any, fuzzed: tuple[Api, str]) -> None:
    """Each case's answer passes every check schemathesis has (no checks named: its
    configuration enables them all); ``call_and_validate`` raises naming each check that
    failed."""
    api, url = fuzzed
    response = case.call_and_validate(base_url=url, timeout=30)
    assert response.status_code < 500, (case.method, case.path, response.text[:300])
    _cancel_job(api, case, response)


def _cancel_job(api: Api, case: Any, response: Any) -> None:
    if (case.method.upper(), case.path) in JOB_ROUTES and response.status_code == 202:
        job_id = response.json()["id"]
        api.client.post(f"/api/jobs/{job_id}/cancel", headers=api.auth())


@pytest.mark.slow
def test_operations_in_sequence_answer_as_documented(
    fuzzed: tuple[Api, str], tmp_path: Path
) -> None:
    """Sequences of calls along the links schemathesis infers from the document (an id one
    answer gives, another's path or body takes: a label made, read, changed, deleted, read
    again), every check on each call, the stateful ones too: what was made can be read, what
    was deleted is gone. schemathesis's own runner (its command line) makes the sequences:
    hypothesis's state machine cannot replay a sequence against a server whose state moved."""
    _, url = fuzzed
    command = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG)]
    command += ["--no-color", "run"]
    command += [f"{url}/openapi.json", "--phases", "stateful", "--checks", "all"]
    command += ["-H", f"Authorization: Bearer {TOKEN}", "--seed", "1", "--workers", "1"]
    command += ["-n", str(SEQUENCES)]
    # in a folder of its own: the runner keeps a cache (.schemathesis/) where it runs
    out = subprocess.run(
        command, capture_output=True, text=True, timeout=600, check=False, cwd=tmp_path
    )
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "Scenarios:" in out.stdout, out.stdout[-2000:]  # the sequences ran


def test_the_document_has_every_operation(fuzzed: tuple[Api, str]) -> None:
    api, _ = fuzzed
    paths = api.app.openapi()["paths"]
    operations = sum(len(ops) for ops in paths.values())
    assert operations >= 60, operations
    for path, ops in paths.items():
        for method, op in ops.items():
            ok = [code for code in op["responses"] if code.startswith("2")]
            assert ok, (method, path)
            if path != "/api/health":  # every other route needs a token
                assert "401" in op["responses"], (method, path)
            for code, answer in op["responses"].items():
                if code.startswith("4") and code != "422":
                    ref = answer["content"]["application/json"]["schema"]["$ref"]
                    assert ref.endswith("/ErrorPublic"), (method, path, code)
            if method == "delete":
                continue
            content = op["responses"][ok[0]].get("content") or {}
            if "application/json" in content:
                # FastAPI documents an empty schema for a JSON answer without a model
                assert content["application/json"].get("schema"), (method, path, "no model")
            else:  # a file (CSV, PNG, a cloud, an MCAP): only downloaded
                assert method == "get", (method, path, "answers no JSON")
                assert content, (method, path, "no content type")


def test_each_unstated_rule_is_in_its_description(fuzzed: tuple[Api, str]) -> None:
    api, _ = fuzzed
    paths = api.app.openapi()["paths"]
    for (method, path), statuses in unstated().items():
        op = paths[path][method.lower()]
        assert statuses, (method, path)
        for status in statuses:
            assert str(status) in op["responses"], (method, path, status)
