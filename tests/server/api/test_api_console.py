"""The console's files at / (public, like any web page: the API behind it needs a token) and the
first start's starter field, which the simulated robot stands in once it is made."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from api_support import Api, open_api

TEST_IDS = (
    "login-token",
    "login-submit",
    "estop",
    "estop-reset",
    "robot-state",
    "dataset-generate",
    "run-start",
    "run-status",
    "detections-count",
    "measure",
    "reading-latest",
)


def test_the_console_is_served(api: Api) -> None:
    r = api.client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for test_id in TEST_IDS:
        assert f'data-testid="{test_id}"' in r.text, test_id
    for asset, kind in (("/app.js", "javascript"), ("/app.css", "text/css")):
        got = api.client.get(asset)
        assert got.status_code == 200 and kind in got.headers["content-type"], asset
    for text in (r.text, api.client.get("/app.js").text, api.client.get("/app.css").text):
        assert "http://" not in text and "https://" not in text  # nothing from the network
    assert api.client.get("/api/health").json() == {"status": "ok"}  # the API still answers
    assert api.client.get("/api/me").status_code == 401


@pytest.mark.slow
def test_the_first_start_makes_a_field_and_stands_the_robot_in_it(tmp_path: Path) -> None:
    with open_api(tmp_path, starter_field=True) as api:
        deadline = time.monotonic() + 120
        while (state := api.ok("GET", "/api/robot/state", "viewer"))["field_dataset_id"] is None:
            assert time.monotonic() < deadline, state
            time.sleep(0.1)
        datasets = api.ok("GET", "/api/datasets", "viewer")["items"]
        assert [d["id"] for d in datasets] == [state["field_dataset_id"]]
        assert datasets[0]["profile"] == "s7" and datasets[0]["has_truth"]
        assert state["x_m"] == pytest.approx(1.0)
    with open_api(tmp_path, starter_field=True) as again:  # a restart makes no second field
        state = again.ok("GET", "/api/robot/state", "viewer")
        assert state["field_dataset_id"] == datasets[0]["id"]
        assert again.ok("GET", "/api/datasets", "viewer")["total"] == 1
