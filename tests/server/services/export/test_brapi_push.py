"""Pushing the export to a BrAPI v2.1 server: a server of the tests' own (``brapi_support``)
checks each request's path, bearer token and body (validated with the NewRequest models, and
every DbId a body names must be one the server made), the push posts in batches and puts the
server's DbIds where one object names another; a refusal, an unreachable server, a redirect
and an answer that is no BrAPI response each stop it with the endpoint and what happened."""

from __future__ import annotations

import json
import socket
import urllib.request
from typing import Any

import pytest
from brapi_support import fake_brapi, fill_store
from sqlmodel import Session

from pipeline.errors import StalkbotError
from server.services.export.brapi_export import BrapiExport, export_store
from server.services.export.brapi_push import PushParams, base_url, push
from server.settings import Settings
from server.store.db import make_engine

TOKEN = "brapi-secret"


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> BrapiExport:
    data = tmp_path_factory.mktemp("store")
    fill_store(data)
    engine = make_engine(Settings(data=data).database())
    with Session(engine) as session:
        found = export_store(session)
    engine.dispose()
    return found


def _get(url: str) -> Any:
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


def test_push_in_batches_with_the_servers_ids(export: BrapiExport) -> None:
    with fake_brapi(TOKEN) as server:
        messages: list[str] = []
        report = push(export, server.url, TOKEN, PushParams(batch_size=2), messages.append)
        assert server.problems == []
        # 3 variables in 2 POSTs; 2 plots, then 2 plants; 5 observations in 3 POSTs
        assert [kind for kind, _ in server.posts] == [
            "variables",
            "variables",
            "observationunits",
            "observationunits",
            "observations",
            "observations",
            "observations",
        ]
        assert [len(body) for _, body in server.posts] == [2, 1, 2, 2, 2, 2, 1]
        assert report.requests == 7 and report.created == {
            "variables": 3,
            "observationunits": 4,
            "observations": 5,
        }
        assert len(messages) == 4 and all(server.url in m for m in messages)
        # new requests carry no DbIds of ours
        for kind, body in server.posts:
            for item in body:
                text = json.dumps({k: v for k, v in item.items() if k != "externalReferences"})
                assert "stalkbot-" not in text, (kind, item)
        # the server makes the trait, method and scale ids ("if left blank, the upload system
        # will automatically generate a scale ID")
        variable = server.posts[0][1][0]
        assert variable["scale"]["scaleDbId"] == "" and "traitDbId" not in variable["trait"]
        assert server.stored["variables"][0]["observationVariableDbId"] == "srv-variables-1"
        plants = server.posts[3][1]
        for plant in plants:
            [plot] = plant["observationUnitPosition"]["observationLevelRelationships"]
            assert plot["observationUnitDbId"] in {
                "srv-observationunits-1",
                "srv-observationunits-2",
            }
        ids = report.server_ids
        for ours in export.observations:
            sent = next(
                o
                for _, body in server.posts[4:]
                for o in body
                if o["externalReferences"][0]["referenceId"] == ours.observationDbId
            )
            assert sent["observationUnitDbId"] == ids[str(ours.observationUnitDbId)]
            assert sent["observationVariableDbId"] == ids[str(ours.observationVariableDbId)]
            assert sent["value"] == ours.value and sent["collector"] == ours.collector
        # read back through the server's own paging
        first = _get(f"{server.url}/observations?page=0&pageSize=2")
        assert first["metadata"]["pagination"] == {
            "currentPage": 0,
            "pageSize": 2,
            "totalCount": 5,
            "totalPages": 3,
        }
        values = []
        for page in range(3):
            values += [
                o["value"]
                for o in _get(f"{server.url}/observations?page={page}&pageSize=2")["result"]["data"]
            ]
        assert values == [o.value for o in export.observations]


def test_a_server_that_drops_the_references_is_matched_by_order(export: BrapiExport) -> None:
    with fake_brapi(TOKEN, drop_references=True) as server:
        report = push(export, server.url, TOKEN)
        assert server.problems == []
        assert report.requests == 4  # one POST per list, plants after plots
        assert report.server_ids[export.units[0].observationUnitDbId] == "srv-observationunits-1"
        assert report.server_ids[export.observations[-1].observationDbId] == "srv-observations-5"


def test_a_wrong_token_is_a_clear_error(export: BrapiExport) -> None:
    with fake_brapi(TOKEN) as server, pytest.raises(StalkbotError) as caught:
        push(export, server.url, "not-the-token")
    message = str(caught.value)
    assert f"POST {server.url}/variables answered 401" in message
    assert "Missing or expired authorization token" in message
    assert "created before it: 0 variables, 0 observation units, 0 observations" in message
    assert server.stored["variables"] == []


def test_a_server_error_says_where_and_what_was_created(export: BrapiExport) -> None:
    failing = {"observations": (500, "ERROR - database is down")}
    with fake_brapi(TOKEN, fail=failing) as server, pytest.raises(StalkbotError) as caught:
        push(export, server.url, TOKEN, PushParams(batch_size=2))
    message = str(caught.value)
    assert f"POST {server.url}/observations answered 500" in message
    assert "database is down" in message
    assert "3 variables, 4 observation units, 0 observations" in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("answer", "needle"),
    [
        ((302, "moved"), "answered 302"),  # not followed: the token stays with this server
        ((200, {"result": []}), "not a BrAPI list response"),
        ((201, {"metadata": {}, "result": {"data": []}}), "answered 201, not 200"),
    ],
)
def test_answers_that_are_not_a_brapi_success(
    export: BrapiExport, answer: tuple[int, Any], needle: str
) -> None:
    with fake_brapi(TOKEN, fail={"variables": answer}) as server:
        with pytest.raises(StalkbotError, match=needle):
            push(export, server.url, TOKEN)
        assert len(server.posts) == 1


def test_an_unreachable_server(export: BrapiExport) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(StalkbotError, match="cannot reach the server"):
        push(export, f"http://127.0.0.1:{port}", TOKEN, PushParams(timeout_s=5))


def test_the_base_url() -> None:
    assert base_url("http://h:8080") == "http://h:8080/brapi/v2"
    assert base_url("https://h/brapi/v2/") == "https://h/brapi/v2"
    assert base_url("https://h/breeding/") == "https://h/breeding/brapi/v2"
    for bad in ("ftp://h/brapi/v2", "file:///etc/passwd", "localhost:8000", "http://h/?a=1"):
        with pytest.raises(StalkbotError, match="--push"):
            base_url(bad)
    with pytest.raises(StalkbotError, match="--token"):
        push(BrapiExport([], [], []), "http://h", " ")
