"""The robot's e-stop, heartbeat and state answered ahead of the routers for a known token:
the same answers as the routes (a token's first request goes to the route, the next ones take
the fast path), and everything the routes refuse still refused by them with their reasons."""

from __future__ import annotations

import pytest
from api_support import Api

from server.api.robot import Ack, EstopAck, RobotState
from server.store.users import hash_token


@pytest.fixture
def fresh(api: Api) -> dict[str, str]:
    """Tokens no request has used yet (not in the server's users cache)."""
    import uuid

    tag = uuid.uuid4().hex[:6]
    return {role: api.user(f"fast-{role}-{tag}", role) for role in ("viewer", "operator")}


def _get(api: Api, path: str, token: str) -> object:
    return api.client.get(path, headers={"Authorization": f"Bearer {token}"})


def _post(api: Api, path: str, token: str, **kw: object) -> object:
    return api.client.post(path, headers={"Authorization": f"Bearer {token}"}, **kw)


def test_the_first_and_the_next_answers_are_the_same(api: Api, fresh: dict[str, str]) -> None:
    viewer, operator = fresh["viewer"], fresh["operator"]
    assert hash_token(viewer) not in api.app.state.users  # not known yet: the route answers
    first = _get(api, "/api/robot/state", viewer)
    assert hash_token(viewer) in api.app.state.users
    second = _get(api, "/api/robot/state", viewer)  # known now: the fast path answers
    assert first.status_code == second.status_code == 200
    a, b = RobotState.model_validate(first.json()), RobotState.model_validate(second.json())
    assert set(first.json()) == set(second.json()) and a.backend == b.backend

    for _ in range(2):
        r = _post(api, "/api/robot/estop", viewer, content=b"{}")  # a body is read and ignored
        assert r.status_code == 200
        ack = EstopAck.model_validate(r.json())
        assert ack.latched and ack.state == "estopped" and ack.latched_at_s is not None
    api.ok("POST", "/api/robot/reset")
    for _ in range(2):
        r = _post(api, "/api/robot/heartbeat", operator)
        assert r.status_code == 200 and Ack.model_validate(r.json()).state == "inactive"


def test_what_the_routes_refuse_is_still_refused(api: Api, fresh: dict[str, str]) -> None:
    viewer = fresh["viewer"]
    _get(api, "/api/robot/state", viewer)  # cached
    for _ in range(2):
        r = _post(api, "/api/robot/heartbeat", viewer)
        assert r.status_code == 403 and "operator" in r.json()["detail"], r.text
    r = _post(api, "/api/robot/estop", "not-a-token")
    assert r.status_code == 401 and "unknown token" in r.json()["detail"]
    r = api.client.get("/api/robot/state")
    assert r.status_code == 401
    r = api.client.get("/api/robot/state", headers={"Authorization": f"Basic {viewer}"})
    assert r.status_code == 401
