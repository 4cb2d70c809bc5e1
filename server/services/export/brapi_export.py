"""The store's penetrometer readings and stalk counts as BrAPI v2.1 objects
(:mod:`server.services.export.brapi`), and the folder they are written to.

What becomes what:

- **observationVariables**: three, always the same (:mod:`brapi_variables`): rind penetration
  resistance (N), stalk diameter (mm), and stalk count (stalks per plot), each with its trait,
  method and scale.
- **observationUnits**: a *plant* unit for each label (a stalk marked in a cloud) that has a
  reading, positioned at the label's base point: ``positionCoordinateX`` / ``Y`` are its x / y
  in metres as ``MEASURED_COL`` / ``MEASURED_ROW`` (the specification's "distance in meters
  from a defined 0-th column / row"), in the world frame when the cloud's pose is known, else
  in the cloud's own frame (``additionalInfo.positionFrame`` says which). A *plot* unit for
  each plot a plant unit belongs to, a reading was taken in without a label, or that has
  accepted labels; it relates to nothing above it, and a plant relates to its plot through
  ``observationLevelRelationships`` (the specification's example hierarchy: plot 2, plant 4).
- **observations**: a reading's ``force_n`` and ``diameter_m * 1000`` (two observations, or
  one when a value is missing) on the label's plant unit, or on the plot's unit for a reading
  of a plot; ``observationTimeStamp`` is when it was taken, ``collector`` who took it,
  ``uploadedBy`` the stalkbot user who stored it. A plot's stalk count is the number of its
  accepted labels, timed at the last of their reviews; a plot without accepted labels has no
  count (unlabelled is not zero stalks).

Every DbId is derived from the store's ids (``stalkbot-reading-12-force``), so exporting twice
gives the same ids, and every object carries it as an external reference (source
``stalkbot``), by which a BrAPI server's own ids are matched back (:mod:`brapi_push`).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy.orm import defer
from sqlmodel import Session, select

from pipeline.cloud import atomic_directory
from pipeline.errors import StalkbotError
from server.services.export.brapi import (
    ListResponse,
    Observation,
    ObservationUnit,
    ObservationUnitLevel,
    ObservationUnitLevelRelationship,
    ObservationUnitPosition,
    ObservationVariable,
    Status,
    dump,
    envelope,
)
from server.services.export.brapi_variables import (
    COUNT,
    DECIMALS,
    DIAMETER,
    NAMES,
    RESISTANCE,
    VARIABLES,
    refs,
)
from server.store.models import Cloud, Label, LabelStatus, Plot, Reading, User

PLOT_ORDER, PLANT_ORDER = 2, 4
"""``levelOrder`` of plots and plants: the specification's example hierarchy (field 0, block 1,
plot 2, sub-plot 3, plant 4; ObservationUnits/ObservationLevels_GET.yaml)."""
RESOURCES = ("observationvariables", "observationunits", "observations")
"""The export's three lists: its files' names (``NAME.json``) and the API's ``?resource=``."""
DOCUMENT_KEYS = {
    "observationvariables": "observationVariables",
    "observationunits": "observationUnits",
    "observations": "observations",
}
"""Each list's key in the whole export as one JSON object (``GET /api/export/brapi``)."""


@dataclass(frozen=True)
class StoreRows:
    """What the export reads from the store (readings without their force traces)."""

    plots: Sequence[Plot]
    labels: Sequence[Label]
    readings: Sequence[Reading]
    cloud_poses: dict[int, list[list[float]] | None]
    user_names: dict[int, str]


@dataclass
class BrapiExport:
    """The three lists, and what could not be exported (a warning each)."""

    variables: list[ObservationVariable]
    units: list[ObservationUnit]
    observations: list[Observation]
    warnings: list[str] = field(default_factory=list)

    def envelope(
        self, resource: str, page: int = 0, page_size: int | None = None
    ) -> ListResponse[Any]:
        """One list as a BrAPI list response (the warnings in the observations' status)."""
        if resource == "observationvariables":
            return envelope(ObservationVariable, self.variables, page=page, page_size=page_size)
        if resource == "observationunits":
            return envelope(ObservationUnit, self.units, page=page, page_size=page_size)
        if resource == "observations":
            status = [Status(message=w, messageType="WARNING") for w in self.warnings]
            return envelope(
                Observation, self.observations, page=page, page_size=page_size, status=status
            )
        raise StalkbotError(f"unknown BrAPI resource {resource!r}; one of {', '.join(RESOURCES)}")

    def document(self, page: int = 0, page_size: int | None = None) -> dict[str, Any]:
        """The three list responses as one JSON object, each list paged alike."""
        return {DOCUMENT_KEYS[r]: dump(self.envelope(r, page, page_size)) for r in RESOURCES}


def level_of(unit: ObservationUnit) -> str | None:
    """A unit's ``observationLevel.levelName`` ("plot", "plant")."""
    position = unit.observationUnitPosition
    level = position.observationLevel if position is not None else None
    return level.levelName if level is not None else None


def _number(value: float) -> str:
    return f"{value:.{DECIMALS}f}"


def _to_world(point: Sequence[float], pose: list[list[float]] | None) -> tuple[float, ...]:
    if pose is None:
        return tuple(point)
    return tuple(sum(pose[i][j] * point[j] for j in range(3)) + pose[i][3] for i in range(3))


def _plot_unit(plot: Plot, study: str | None) -> ObservationUnit:
    db_id = f"stalkbot-plot-{plot.id}"
    # a planted row's number is a row coordinate; a row named otherwise ("A") is none
    row_number = plot.row if plot.row.isdigit() else None
    return ObservationUnit(
        observationUnitDbId=db_id,
        observationUnitName=f"row {plot.row} plot {plot.plot}",
        germplasmName=plot.accession,
        studyDbId=study,
        observationUnitPosition=ObservationUnitPosition(
            observationLevel=ObservationUnitLevel(
                levelName="plot", levelOrder=PLOT_ORDER, levelCode=plot.plot
            ),
            positionCoordinateY=row_number,
            positionCoordinateYType="PLANTED_ROW" if row_number is not None else None,
        ),
        additionalInfo={"row": plot.row, "plot": plot.plot},
        externalReferences=refs(db_id),
    )


def _plant_unit(
    label: Label, plot: Plot | None, pose: list[list[float]] | None, study: str | None
) -> ObservationUnit:
    db_id = f"stalkbot-label-{label.id}"
    x, y, z = _to_world(label.base, pose)
    where = f"row {plot.row} plot {plot.plot} " if plot is not None else ""
    above = None
    if plot is not None:
        above = [
            ObservationUnitLevelRelationship(
                levelName="plot",
                levelOrder=PLOT_ORDER,
                levelCode=plot.plot,
                observationUnitDbId=f"stalkbot-plot-{plot.id}",
            )
        ]
    return ObservationUnit(
        observationUnitDbId=db_id,
        observationUnitName=f"{where}stalk {label.id}",
        germplasmName=plot.accession if plot is not None else None,
        studyDbId=study,
        observationUnitPosition=ObservationUnitPosition(
            observationLevel=ObservationUnitLevel(
                levelName="plant", levelOrder=PLANT_ORDER, levelCode=f"stalk-{label.id}"
            ),
            observationLevelRelationships=above,
            positionCoordinateX=f"{x:.3f}",
            positionCoordinateXType="MEASURED_COL",
            positionCoordinateY=f"{y:.3f}",
            positionCoordinateYType="MEASURED_ROW",
        ),
        additionalInfo={
            "positionFrame": "world" if pose is not None else f"cloud {label.cloud_id}",
            "positionCoordinateZ": f"{z:.3f}",
            "cloudId": str(label.cloud_id),
            "labelStatus": str(label.status),
        },
        externalReferences=refs(db_id),
    )


def _observation(
    db_id: str,
    unit: ObservationUnit,
    variable: str,
    value: str,
    taken_at: datetime,
    **more: Any,
) -> Observation:
    return Observation(
        observationDbId=db_id,
        observationUnitDbId=unit.observationUnitDbId,
        observationUnitName=unit.observationUnitName,
        observationVariableDbId=variable,
        observationVariableName=NAMES[variable],
        germplasmName=unit.germplasmName,
        studyDbId=unit.studyDbId,
        value=value,
        observationTimeStamp=taken_at,
        externalReferences=refs(db_id),
        **more,
    )


def build_export(rows: StoreRows, *, study_db_id: str | None = None) -> BrapiExport:
    """The BrAPI objects of ``rows`` (pure: no I/O), each validated as it is made; units plots
    first, so a plant's plot exists before it on a server that is posted them in order."""
    plots = {int(p.id or 0): p for p in rows.plots}
    labels = {int(lb.id or 0): lb for lb in rows.labels}
    plot_units: dict[int, ObservationUnit] = {}
    plant_units: dict[int, ObservationUnit] = {}
    observations: list[Observation] = []
    warnings: list[str] = []

    def plot_unit(plot_id: int) -> ObservationUnit:
        if plot_id not in plot_units:
            plot_units[plot_id] = _plot_unit(plots[plot_id], study_db_id)
        return plot_units[plot_id]

    unplaced, empty = [], []
    for r in sorted(rows.readings, key=lambda r: int(r.id or 0)):
        values = [
            (RESISTANCE, "force", r.force_n),
            (DIAMETER, "diameter", None if r.diameter_m is None else 1000.0 * r.diameter_m),
        ]
        if all(v is None for _, _, v in values):
            empty.append(r.id)
            continue
        if r.label_id is not None:
            label = labels[r.label_id]
            if label.id not in plant_units:
                plot_id = label.plot_id if label.plot_id is not None else r.plot_id
                plot = None if plot_id is None else plots[plot_id]
                if plot_id is not None:
                    plot_unit(plot_id)
                pose = rows.cloud_poses.get(label.cloud_id)
                plant_units[int(label.id or 0)] = _plant_unit(label, plot, pose, study_db_id)
            unit = plant_units[int(label.id or 0)]
        elif r.plot_id is not None:
            unit = plot_unit(r.plot_id)
        else:
            unplaced.append(r.id)
            continue
        info = {"source": str(r.source), "readingId": str(r.id)}
        if r.outcome:
            info["outcome"] = r.outcome
        if r.notes:
            info["notes"] = r.notes
        for variable, suffix, value in values:
            if value is not None:
                observations.append(
                    _observation(
                        f"stalkbot-reading-{r.id}-{suffix}",
                        unit,
                        variable,
                        _number(value),
                        r.taken_at,
                        collector=r.taken_by,
                        uploadedBy=rows.user_names.get(r.user_id or 0),
                        additionalInfo=info,
                    )
                )
    if unplaced:
        warnings.append(
            f"{len(unplaced)} reading(s) belong to neither a label nor a plot, so to no "
            f"observation unit, and are not exported (ids {_ids(unplaced)})"
        )
    if empty:
        warnings.append(
            f"{len(empty)} reading(s) have neither a force nor a diameter (a missed or faulted "
            f"routine) and are not exported (ids {_ids(empty)})"
        )

    accepted: dict[int, list[Label]] = defaultdict(list)
    for label in rows.labels:
        if label.status == LabelStatus.accepted and label.plot_id is not None:
            accepted[label.plot_id].append(label)
    for plot_id in sorted(accepted):
        counted = accepted[plot_id]
        authors = sorted({rows.user_names.get(lb.author_id or 0, "") for lb in counted} - {""})
        observations.append(
            _observation(
                f"stalkbot-plot-{plot_id}-stalk-count",
                plot_unit(plot_id),
                COUNT,
                str(len(counted)),
                max(lb.updated_at for lb in counted),
                collector=", ".join(authors) or None,
                additionalInfo={"labelIds": ",".join(str(lb.id) for lb in counted)},
            )
        )
    units = [plot_units[k] for k in sorted(plot_units)] + [
        plant_units[k] for k in sorted(plant_units)
    ]
    return BrapiExport(list(VARIABLES), units, observations, warnings)


def _ids(ids: Iterable[int | None]) -> str:
    shown = [str(i) for i in ids]
    return ", ".join(shown[:10]) + (", ..." if len(shown) > 10 else "")


def load_rows(session: Session) -> StoreRows:
    """Every plot, label and reading of the store (readings without their force traces, which
    the export does not use and which can be long), the labels' clouds' poses, users' names."""
    readings = session.exec(
        select(Reading).options(
            defer(Reading.force_trace_n),  # type: ignore[arg-type]
            defer(Reading.trace_t_s),  # type: ignore[arg-type]
        )
    ).all()
    labels = session.exec(select(Label)).all()
    cloud_ids = {lb.cloud_id for lb in labels}
    poses = {
        int(cid): pose
        for cid, pose in session.exec(select(Cloud.id, Cloud.pose)).all()
        if cid in cloud_ids
    }
    users = {int(uid): name for uid, name in session.exec(select(User.id, User.name)).all()}
    return StoreRows(session.exec(select(Plot)).all(), labels, readings, poses, users)


def export_store(session: Session, *, study_db_id: str | None = None) -> BrapiExport:
    """The store's readings and stalk counts as BrAPI objects."""
    return build_export(load_rows(session), study_db_id=study_db_id)


def write_folder(export: BrapiExport, out: Path) -> list[Path]:
    """Write ``OUT/NAME.json`` for each list (a whole BrAPI list response, all on one page).

    ``out`` must not exist or be an empty folder. The files are written into a temporary
    folder beside it, which is renamed onto ``out`` once all are written, so the folder
    appears whole or not at all (:func:`pipeline.cloud.atomic_directory`)."""
    with atomic_directory(out, "export") as tmp:
        for resource in RESOURCES:
            text = json.dumps(dump(export.envelope(resource)), indent=1, ensure_ascii=False)
            (tmp / f"{resource}.json").write_text(text + "\n", encoding="utf-8")
    return [out / f"{r}.json" for r in RESOURCES]
