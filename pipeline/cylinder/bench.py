"""Benchmark of pipeline A on twin DUO3D (arm camera) scenes, optionally beside a PCL peer.

Each scene is one twin duo3d frame (truth-depth cloud with the twin's stereo noise): pipeline A
picks its target, which is scored by the matching rule against the truth (a hit), and the
target's crossing of the manipulation plane by the grasp-point rule (a grasp hit); the radius
error is against the matched true stalk. The peer is the PCL program of ``../shared/peers/pcl``
(``pcl_cylinder CLOUD OUT REPEATS ITERATIONS RMIN RMAX UPX UPY UPZ PLANE_HEIGHT``, writing the
result JSON), run on the same cloud written as PLY, with the same parameters and plane.
Times: pipeline A's stage times and the CPU seconds of the whole detection; the peer's own
stage times, its wall time and its CPU seconds.
"""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from pipeline.cloud import PointCloud, write_cloud
from pipeline.cylinder.detect import detect_cylinders
from pipeline.cylinder.params import CylinderParams
from pipeline.errors import StalkbotError
from pipeline.evaluate import Truth, match_stalks, score_grasp_points
from pipeline.results import GraspPoint, Stalk


class CylinderBenchParams(BaseModel):
    """``scenes`` twin duo3d scenes from seed ``seed`` on; the peer's time limit per scene."""

    model_config = ConfigDict(extra="forbid")

    scenes: int = Field(20, ge=1)
    seed: int = Field(0, ge=0)
    peer_timeout_s: float = Field(600.0, gt=0.0)


def _to_world(stalk: Stalk, pose: NDArray[np.float64]) -> Stalk:
    r, t = pose[:3, :3], pose[:3, 3]
    base = r @ np.asarray(stalk.base) + t
    top = r @ np.asarray(stalk.top) + t
    return Stalk(base=tuple(base.tolist()), top=tuple(top.tolist()), radius=stalk.radius)  # type: ignore[arg-type]


def score_target(
    target: Stalk | None, crossing: Any, pose: NDArray[np.float64], truth: Truth
) -> dict[str, Any]:
    """Is the chosen stalk a true one (matching rule), and is its plane crossing graspable?"""
    if target is None:
        return {"hit": False, "grasp_hit": False, "radius_error_m": None}
    world = _to_world(target, pose)
    ev = match_stalks([world], truth)
    truth_by_id = {s.id: s for s in truth.stalks}
    hit = bool(ev.matches)
    err = abs(world.radius - truth_by_id[ev.matches[0].truth_id].radius) if hit else None
    point = pose[:3, :3] @ np.asarray(crossing) + pose[:3, 3]
    grasp = score_grasp_points([GraspPoint(position=tuple(point.tolist()))], truth)  # type: ignore[arg-type]
    return {"hit": hit, "grasp_hit": grasp.correct == 1, "radius_error_m": err}


def write_peer_ply(cloud: PointCloud, path: Path) -> None:
    """The cloud as the PCL peer reads it: float x/y/z with colour (white if it has none)."""
    rgb = cloud.rgb if cloud.rgb is not None else np.full((len(cloud), 3), 255, np.uint8)
    write_cloud(PointCloud(cloud.xyz, rgb), path)


def run_peer(
    binary: Path,
    cloud: Path,
    out: Path,
    p: CylinderParams,
    up: NDArray[np.float64],
    plane_height: float,
    timeout_s: float,
) -> dict[str, Any] | None:
    """The peer's result JSON for ``cloud``, or None if it ran out of time."""
    args = [
        str(binary),
        str(cloud),
        str(out),
        str(p.repeats),
        str(p.max_iterations),
        str(p.radius_min_m),
        str(p.radius_max_m),
        *(f"{v:.9g}" for v in up),
        f"{plane_height:.9g}",
    ]
    try:
        subprocess.run(args, check=True, capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None
    except (OSError, subprocess.CalledProcessError) as exc:
        raise StalkbotError(f"PCL peer {binary} failed on {cloud}: {exc}") from exc
    data: dict[str, Any] = json.loads(out.read_text())
    return data


def peer_row(
    out: dict[str, Any] | None,
    wall_s: float,
    pose: NDArray[np.float64],
    truth: Truth,
    up: NDArray[np.float64],
    height: float,
) -> dict[str, Any]:
    """The peer's scene row, scored like pipeline A's (its target's plane crossing from its
    base-top line)."""
    if out is None:
        return {
            "hit": False,
            "grasp_hit": False,
            "radius_error_m": None,
            "timeout": True,
            "times_s": {"wall": wall_s},
        }
    target = None
    crossing = None
    if out.get("stalks"):
        s = out["stalks"][0]
        target = Stalk(base=s["base"], top=s["top"], radius=s["radius"])
        base, top = np.asarray(s["base"]), np.asarray(s["top"])
        d = top - base
        crossing = base + (height - base @ up) / (d @ up) * d
    row = score_target(target, crossing, pose, truth)
    row["times_s"] = {**out.get("timings_s", {}), "wall": wall_s}
    return row


def scene_rows(
    params: CylinderBenchParams, cylinder: CylinderParams, peer: Path | None = None
) -> Iterator[dict[str, Any]]:
    """One row per twin scene (seed, points, hit, grasp hit, radius error, times, and the
    peer's row under ``"peer"``), generated, run and removed one at a time."""
    from pipeline.twin import generate_dataset

    if peer is not None and not peer.is_file():
        raise StalkbotError(f"--peer pcl {peer}: no such program; build ../shared/peers/pcl first")
    work = Path(tempfile.mkdtemp(prefix="stalkbot-bench-cylinder-"))
    try:
        for i in range(params.scenes):
            seed = params.seed + i
            ds = generate_dataset(work / f"scene{i}", "duo3d", seed, frames=1, stereo=False)
            frame = ds.frames[0]
            cloud, pose = frame.cloud(), frame.pose
            up = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
            cpu = time.process_time()
            det = detect_cylinders(cloud, up=up, params=cylinder, seed=i)
            cpu = time.process_time() - cpu
            res = det.result
            target = res.stalks[res.target] if res.target is not None else None
            crossing = getattr(target, "crossing", None)
            row: dict[str, Any] = {
                "seed": seed,
                "points": len(cloud),
                # CPU seconds of the whole detection (all threads): wall times on a shared
                # machine are pessimistic, CPU time is what an idle machine would take.
                "times_s": {**res.timings_s, "cpu_total": cpu},
                **score_target(target, crossing, pose, ds.truth),
            }
            if peer is not None:
                ply = work / f"scene{i}.ply"
                write_peer_ply(cloud, ply)
                height = getattr(res, "plane_height_m", float(np.median(cloud.xyz @ up)))
                t = time.perf_counter()
                child = resource.getrusage(resource.RUSAGE_CHILDREN)
                out = run_peer(peer, ply, work / f"peer{i}.json", cylinder, up, height,
                               params.peer_timeout_s)  # fmt: skip
                wall = time.perf_counter() - t
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                row["peer"] = peer_row(out, wall, pose, ds.truth, up, height)
                row["peer"]["times_s"]["cpu_total"] = (
                    after.ru_utime + after.ru_stime - child.ru_utime - child.ru_stime
                )
            yield row
            shutil.rmtree(work / f"scene{i}", ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    errs = [r["radius_error_m"] for r in rows if r["radius_error_m"] is not None]
    stages = sorted({k for r in rows for k in r["times_s"]})
    return {
        "scenes": len(rows),
        "hit_rate": sum(r["hit"] for r in rows) / len(rows),
        "grasp_hit_rate": sum(r["grasp_hit"] for r in rows) / len(rows),
        "median_radius_error_m": median(errs) if errs else None,
        "median_times_s": {
            k: median(r["times_s"][k] for r in rows if k in r["times_s"]) for k in stages
        },
    }


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Hit rates, median radius error and stage times of pipeline A (and of the peer, with
    the time ratios PCL / stalkbot, when the rows have one)."""
    out = {"stalkbot": _stats(rows)}
    peers = [r["peer"] for r in rows if "peer" in r]
    if peers:
        out["pcl"] = _stats([{**pr, "points": 0} for pr in peers])
        ours = [
            r["times_s"]["ransac"] + r["times_s"]["refine"] + r["times_s"].get("vote", 0.0)
            for r in rows
        ]
        theirs = [pr["times_s"].get("ransac", pr["times_s"]["wall"]) for pr in peers]
        out["ransac_time_ratio_pcl_over_stalkbot"] = median(theirs) / median(ours)
        out["cpu_time_ratio_pcl_over_stalkbot"] = median(
            pr["times_s"]["cpu_total"] for pr in peers
        ) / median(r["times_s"]["cpu_total"] for r in rows)
        out["pcl_timeouts"] = sum(1 for pr in peers if pr.get("timeout"))
    return out
