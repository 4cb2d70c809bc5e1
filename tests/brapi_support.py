"""What the BrAPI export tests share: a real store (SQLite, migrated) filled with plots, clouds,
labels and readings whose export is known, and a small BrAPI v2.1 server of the tests' own
(http.server on 127.0.0.1) that checks every request the way a real one would."""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from pydantic import BaseModel, TypeAdapter, ValidationError
from sqlmodel import Session

from server.services.export.brapi import (
    Observation,
    ObservationNewRequest,
    ObservationUnit,
    ObservationUnitNewRequest,
    ObservationVariable,
    ObservationVariableNewRequest,
    dump,
)
from server.settings import Settings
from server.store.db import make_engine, migrate
from server.store.models import Cloud, Label, LabelStatus, Plot, Reading, ReadingSource, User

T0 = datetime(2026, 6, 1, 10, 0, tzinfo=UTC)
POSE = [[1.0, 0, 0, 10.0], [0, 1.0, 0, 2.0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
"""T_world_cloud of the first cloud: a translation by (10, 2, 0) m."""


def at(minutes: int) -> datetime:
    return T0.replace(minute=minutes)


def _cloud(name: str, pose: list[list[float]] | None) -> Cloud:
    return Cloud(
        name=name,
        path=f"clouds/{name}.ply",
        format="ply",
        points=10,
        sha256="0" * 64,
        size_bytes=100,
        has_rgb=False,
        has_normals=False,
        pose=pose,
    )


def fill_store(data: Path) -> dict[str, int]:
    """The store in ``data`` (made and migrated) with a known export; the rows' ids by name.

    Plots p1 (row "1", plot "101", accession BTx623), p2 (row "A", plot "7"), p3 (unused).
    Labels: s1 accepted in p1 on the posed cloud, s2 accepted in p1 without a reading, s3
    proposed in p2 on the unposed cloud, s4 rejected in p1. Readings: r1 of s1 (force and
    diameter, automated), r2 of p2 (force only, manual), r3 of s3 (diameter only), r4 of
    nothing, r5 of s1 with neither value (a missed routine)."""
    engine = make_engine(Settings(data=data).database())
    migrate(engine)
    with Session(engine, expire_on_commit=False) as s:
        ana, op = (
            User(name="ana", role="labeller", token_hash="a" * 64),
            User(name="op", role="operator", token_hash="b" * 64),
        )
        p1 = Plot(row="1", plot="101", accession="BTx623")
        p2, p3 = Plot(row="A", plot="7"), Plot(row="2", plot="9")
        c1, c2 = _cloud("posed", POSE), _cloud("unposed", None)
        s.add_all([ana, op, p1, p2, p3, c1, c2])
        s.flush()

        def label(cloud: Cloud, plot: Plot, status: LabelStatus, x: float, minute: int) -> Label:
            return Label(
                cloud_id=cloud.id,
                base=[x, 0.1, 0.02],
                top=[x, 0.1, 1.5],
                radius_m=0.01,
                status=status,
                plot_id=plot.id,
                author_id=ana.id,
                updated_at=at(minute),
            )

        s1 = label(c1, p1, LabelStatus.accepted, 0.5, 1)
        s2 = label(c2, p1, LabelStatus.accepted, 0.8, 3)
        s3 = label(c2, p2, LabelStatus.proposed, 1.25, 2)
        s4 = label(c1, p1, LabelStatus.rejected, 0.9, 4)
        s.add_all([s1, s2, s3, s4])
        s.flush()
        common = {"taken_by": "op", "user_id": op.id}
        r1 = Reading(source=ReadingSource.automated, label_id=s1.id, force_n=72.31,
                     diameter_m=0.0183, outcome="measured", taken_at=at(10), **common)  # fmt: skip
        r2 = Reading(source=ReadingSource.manual, plot_id=p2.id, force_n=55.0, taken_by="kim",
                     taken_at=at(11), notes="hand penetrometer")  # fmt: skip
        r3 = Reading(source=ReadingSource.manual, label_id=s3.id, diameter_m=0.021,
                     taken_at=at(12), **common)  # fmt: skip
        r4 = Reading(source=ReadingSource.manual, force_n=60.0, taken_at=at(13), **common)
        r5 = Reading(source=ReadingSource.automated, label_id=s1.id, outcome="missed",
                     taken_at=at(14), **common)  # fmt: skip
        s.add_all([r1, r2, r3, r4, r5])
        s.commit()
        rows = {"ana": ana, "op": op, "p1": p1, "p2": p2, "p3": p3, "c1": c1, "c2": c2}
        rows |= {"s1": s1, "s2": s2, "s3": s3, "s4": s4}
        rows |= {"r1": r1, "r2": r2, "r3": r3, "r4": r4, "r5": r5}
        ids = {k: int(v.id or 0) for k, v in rows.items()}  # type: ignore[attr-defined]
    engine.dispose()
    return ids


# --- a BrAPI server of the tests' own -----------------------------------------------------

KINDS: dict[str, tuple[type[BaseModel], type[BaseModel], str]] = {
    "variables": (ObservationVariableNewRequest, ObservationVariable, "observationVariableDbId"),
    "observationunits": (ObservationUnitNewRequest, ObservationUnit, "observationUnitDbId"),
    "observations": (ObservationNewRequest, Observation, "observationDbId"),
}


@dataclass
class FakeBrapi:
    """What the server was sent and stored, and what it refused (``problems``, which a test
    expects empty unless it sent something wrong on purpose). ``fail`` answers an endpoint
    with a status and a message instead of storing anything."""

    token: str
    fail: dict[str, tuple[int, str]] = field(default_factory=dict)
    drop_references: bool = False
    url: str = ""
    posts: list[tuple[str, list[Any]]] = field(default_factory=list)
    stored: dict[str, list[dict[str, Any]]] = field(
        default_factory=lambda: {kind: [] for kind in KINDS}
    )
    problems: list[str] = field(default_factory=list)

    def known(self, kind: str) -> set[str]:
        return {item[KINDS[kind][2]] for item in self.stored[kind]}

    def create(self, kind: str, body: Any) -> tuple[int, Any]:
        """Check and store a POST's body; the status and the answer."""
        new_request, full, id_field = KINDS[kind]
        try:
            items = TypeAdapter(list[new_request]).validate_python(body)  # type: ignore[valid-type]
        except ValidationError as exc:
            self.problems.append(f"{kind}: {exc.errors()[0]}")
            return 400, f"ERROR - {T0.isoformat()} - Malformed JSON Request Object"
        # what a real server checks: the ids an object names exist here
        for item in items:
            named: list[tuple[str | None, str]] = []
            if isinstance(item, ObservationUnitNewRequest) and item.observationUnitPosition:
                rels = item.observationUnitPosition.observationLevelRelationships or []
                named += [(r.observationUnitDbId, "observationunits") for r in rels]
            if isinstance(item, ObservationNewRequest):
                named += [(item.observationUnitDbId, "observationunits")]
                named += [(item.observationVariableDbId, "variables")]
            for db_id, where in named:
                if db_id not in self.known(where):
                    self.problems.append(f"{kind}: names {db_id!r}, not a {where} DbId here")
                    return 404, f"ERROR - {T0.isoformat()} - {db_id} not found"
        created = []
        for item in items:
            values = dump(item)
            values[id_field] = f"srv-{kind}-{len(self.stored[kind]) + 1}"
            if self.drop_references:
                values.pop("externalReferences", None)
            self.stored[kind].append(dump(full.model_validate(values)))
            created.append(self.stored[kind][-1])
        return 200, self.page(created, 0, max(len(created), 1))

    @staticmethod
    def page(items: list[Any], page: int, size: int) -> dict[str, Any]:
        data = items[page * size : (page + 1) * size]
        paging = {"currentPage": page, "pageSize": len(data), "totalCount": len(items),
                  "totalPages": math.ceil(len(items) / size)}  # fmt: skip
        return {"metadata": {"datafiles": [], "status": [], "pagination": paging},
                "result": {"data": data}}  # fmt: skip


def _handler(server: FakeBrapi) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:
            pass

        def answer(self, status: int, body: Any) -> None:
            text = json.dumps(body).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(text)))
            self.end_headers()
            self.wfile.write(text)

        def kind(self) -> str | None:
            path = urlsplit(self.path).path
            kind = path.removeprefix("/brapi/v2/")
            if not path.startswith("/brapi/v2/") or kind not in KINDS:
                server.problems.append(f"{self.command} {path}: not a BrAPI endpoint")
                self.answer(404, f"ERROR - no endpoint {path}")
                return None
            if self.headers.get("Authorization") != f"Bearer {server.token}":
                self.answer(401, "ERROR - Missing or expired authorization token")
                return None
            return kind

        def do_POST(self) -> None:
            kind = self.kind()
            if kind is None:
                return
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            server.posts.append((kind, body))
            if self.headers.get("Content-Type") != "application/json":
                server.problems.append(f"{kind}: Content-Type {self.headers['Content-Type']}")
            if kind in server.fail:
                self.answer(*server.fail[kind])
                return
            self.answer(*server.create(kind, body))

        def do_GET(self) -> None:
            kind = self.kind()
            if kind is None:
                return
            query = parse_qs(urlsplit(self.path).query)
            page = int(query.get("page", ["0"])[0])
            size = int(query.get("pageSize", ["1000"])[0])
            self.answer(200, server.page(server.stored[kind], page, size))

    return Handler


@contextmanager
def fake_brapi(token: str = "brapi-secret", **kw: Any) -> Iterator[FakeBrapi]:
    """A :class:`FakeBrapi` serving on a free port of 127.0.0.1 (``.url`` its base)."""
    state = FakeBrapi(token=token, **kw)
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    state.url = f"http://127.0.0.1:{httpd.server_address[1]}/brapi/v2"
    # a short poll: shutdown() waits for it, and each test starts and stops a server
    thread = threading.Thread(
        target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, name="fake-brapi", daemon=True
    )
    thread.start()
    try:
        yield state
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=10)
