"""Post an export (:class:`server.services.export.brapi_export.BrapiExport`) to a BrAPI v2.1 server.

The specification's ``POST /variables``, ``POST /observationunits`` and ``POST /observations``
each take a list of ``*NewRequest`` objects (no DbIds: the server makes them) and answer a list
response of the objects created, with their DbIds. So the variables go first, then the plot
units, then the plant units (whose ``observationLevelRelationships`` name their plot by the id
the server gave it), then the observations, their unit and variable ids replaced by the
server's; each list in batches of ``batch_size``. A created object is matched to the one sent
by its external reference (source ``stalkbot``), or, when the server drops those, by its place
in the answer.

The requests carry ``Authorization: Bearer TOKEN``; an answer other than 200 stops the push
with the endpoint, the status and the server's message, and says what was created before it
(a BrAPI server has no transaction across requests to undo it with). Only the standard library
(urllib) is used: the push is the only HTTP client stalkbot has.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field

from pipeline.errors import StalkbotError
from server.services.export.brapi import (
    Observation,
    ObservationNewRequest,
    ObservationUnit,
    ObservationUnitNewRequest,
    ObservationVariable,
    ObservationVariableNewRequest,
    dump,
)
from server.services.export.brapi_export import BrapiExport, level_of
from server.services.export.brapi_variables import SOURCE

BASE_PATH = "/brapi/v2"


class PushParams(BaseModel):
    """How an export is posted: ``batch_size`` objects per request, each request given
    ``timeout_s`` to answer."""

    model_config = ConfigDict(extra="forbid")

    batch_size: int = Field(100, ge=1, le=10_000, description="objects per POST")
    timeout_s: float = Field(60.0, gt=0.0, le=3600.0, description="seconds per request")


@dataclass
class PushReport:
    """What a push created: how many of each list, and the server's DbId of each of ours."""

    created: dict[str, int] = field(
        default_factory=lambda: {"variables": 0, "observationunits": 0, "observations": 0}
    )
    server_ids: dict[str, str] = field(default_factory=dict)
    requests: int = 0

    def summary(self) -> str:
        c = self.created
        return (
            f"{c['variables']} variables, {c['observationunits']} observation units, "
            f"{c['observations']} observations"
        )


def base_url(url: str) -> str:
    """The server's BrAPI base (``.../brapi/v2``): ``url`` as given when it ends so, else with
    ``/brapi/v2`` added; only http and https."""
    parts = urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise StalkbotError(
            f"--push {url!r}: not an http(s) URL of a BrAPI server, e.g. "
            "https://test-server.brapi.org/brapi/v2"
        )
    if parts.query or parts.fragment:
        raise StalkbotError(f"--push {url!r}: give the server's base URL, without ?query or #")
    path = parts.path.rstrip("/")
    if not path.endswith(BASE_PATH):
        path += BASE_PATH
    return f"{parts.scheme}://{parts.netloc}{path}"


class _NoRedirects(urllib.request.HTTPRedirectHandler):
    # urllib would resend a POST as a GET without its body, and the token to wherever the
    # redirect points; a redirect is reported instead, so the user gives the final URL
    def redirect_request(self, *args: Any, **kw: Any) -> None:
        return None


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


class _Client:
    def __init__(self, base: str, token: str, timeout_s: float, report: PushReport) -> None:
        self.base, self.token, self.timeout_s, self.report = base, token, timeout_s, report
        self.opener = urllib.request.build_opener(_NoRedirects)

    def fail(self, url: str, problem: str) -> StalkbotError:
        done = self.report.summary()
        return StalkbotError(f"BrAPI push: POST {url} {problem} (created before it: {done})")

    def post(self, endpoint: str, body: list[Any]) -> list[Any]:
        """POST ``body`` to ``endpoint``; the answer's ``result.data``."""
        url = f"{self.base}/{endpoint}"
        request = urllib.request.Request(
            url,
            data=json.dumps(body).encode(),
            method="POST",
            headers={
                "Content-Type": "application/json",
                "Accept": "application/json",
                "Authorization": f"Bearer {self.token}",
            },
        )
        self.report.requests += 1
        try:
            with self.opener.open(request, timeout=self.timeout_s) as response:
                status, text = response.status, response.read().decode("utf-8", "replace")
        except urllib.error.HTTPError as exc:
            message = _one_line(exc.read().decode("utf-8", "replace")) or "no message"
            raise self.fail(url, f"answered {exc.code} {exc.reason}: {message}") from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise self.fail(url, f"failed: cannot reach the server ({reason})") from None
        if status != 200:  # the specification's only success answer
            raise self.fail(url, f"answered {status}, not 200: {_one_line(text)}")
        try:
            answer = json.loads(text)
            data = answer["result"]["data"]
            if not isinstance(answer["metadata"], dict) or not isinstance(data, list):
                raise TypeError
        except (ValueError, KeyError, TypeError):
            raise self.fail(
                url, f"answered something that is not a BrAPI list response: {_one_line(text)}"
            ) from None
        return data


def _ours(created: Any) -> str | None:
    for ref in created.get("externalReferences") or []:
        if isinstance(ref, dict) and ref.get("referenceSource") == SOURCE:
            found = ref.get("referenceId") or ref.get("referenceID")
            return str(found) if found else None
    return None


def _post_all(
    client: _Client,
    endpoint: str,
    items: list[tuple[str, BaseModel]],
    id_field: str,
    batch_size: int,
) -> None:
    """Post ``items`` (our DbId, the new request) in batches; the server's DbIds into the
    report."""
    for start in range(0, len(items), batch_size):
        batch = items[start : start + batch_size]
        data = client.post(endpoint, [dump(body) for _, body in batch])
        url = f"{client.base}/{endpoint}"
        if len(data) != len(batch):
            raise client.fail(url, f"created {len(data)} objects of the {len(batch)} sent")
        sent = {ours for ours, _ in batch}
        for (ours_in_order, _), created in zip(batch, data, strict=True):
            server_id = created.get(id_field) if isinstance(created, dict) else None
            if not isinstance(server_id, str) or not server_id:
                raise client.fail(url, f"answered an object without its {id_field}")
            ours = _ours(created)
            client.report.server_ids[ours if ours in sent else ours_in_order] = server_id
        client.report.created[endpoint] += len(batch)


def _remap(ids: dict[str, str], ours: str | None, what: str) -> str | None:
    if ours is None:
        return None
    if ours not in ids:  # every unit and variable is posted before what names it
        raise StalkbotError(f"BrAPI push: {what} {ours} was not created on the server")
    return ids[ours]


def push(
    export: BrapiExport,
    url: str,
    token: str,
    params: PushParams | None = None,
    progress: Callable[[str], None] | None = None,
) -> PushReport:
    """Post ``export`` to the BrAPI server at ``url`` with ``token``; what it created."""
    p = params or PushParams()
    if not token.strip():
        raise StalkbotError("--token: a BrAPI server needs a token (Authorization: Bearer)")
    report = PushReport()
    client = _Client(base_url(url), token.strip(), p.timeout_s, report)
    ids = report.server_ids

    def send(endpoint: str, items: list[tuple[str, BaseModel]], id_field: str) -> None:
        _post_all(client, endpoint, items, id_field, p.batch_size)
        if progress is not None and items:
            progress(f"posted {len(items)} to {client.base}/{endpoint}")

    variables = [(v.observationVariableDbId, _new_variable(v)) for v in export.variables]
    send("variables", variables, "observationVariableDbId")
    # plots first: a plant names its plot by the server's id
    plots = [u for u in export.units if level_of(u) == "plot"]
    plants = [u for u in export.units if level_of(u) != "plot"]
    for units in (plots, plants):
        # a plant's new request is made only once its plot's server id is known
        send(
            "observationunits",
            [(u.observationUnitDbId, _new_unit(u, ids)) for u in units],
            "observationUnitDbId",
        )
    observations = [(o.observationDbId, _new_observation(o, ids)) for o in export.observations]
    send("observations", observations, "observationDbId")
    return report


def _new_variable(v: ObservationVariable) -> ObservationVariableNewRequest:
    # A trait or method DbId would name one the server already has; without them it makes
    # new ones. The scale's DbId is required, and "if left blank, the upload system will
    # automatically generate a scale ID" (VariableBaseClass.yaml).
    values = v.model_dump(exclude_none=True, exclude={"observationVariableDbId"})
    values["trait"].pop("traitDbId", None)
    values["method"].pop("methodDbId", None)
    values["scale"]["scaleDbId"] = ""
    return ObservationVariableNewRequest.model_validate(values)


def _new_unit(u: ObservationUnit, ids: dict[str, str]) -> ObservationUnitNewRequest:
    values = u.model_dump(exclude_none=True, exclude={"observationUnitDbId", "observations"})
    for rel in values.get("observationUnitPosition", {}).get("observationLevelRelationships", []):
        rel["observationUnitDbId"] = _remap(ids, rel.get("observationUnitDbId"), "unit")
    return ObservationUnitNewRequest.model_validate(values)


def _new_observation(o: Observation, ids: dict[str, str]) -> ObservationNewRequest:
    values = o.model_dump(exclude_none=True, exclude={"observationDbId"})
    values["observationUnitDbId"] = _remap(ids, o.observationUnitDbId, "unit")
    values["observationVariableDbId"] = _remap(ids, o.observationVariableDbId, "variable")
    return ObservationNewRequest.model_validate(values)
