"""``stalkbot detect cylinder`` (pipeline A on one cloud) and ``stalkbot bench cylinder``."""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Annotated, Any

import numpy as np
import typer
from numpy.typing import NDArray

from pipeline.cloud import PointCloud, atomic_write, parse_vector, read_cloud, write_cloud
from pipeline.cylinder.detect import CylinderParams, detect_cylinders
from pipeline.evaluate import Truth, match_stalks, score_grasp_points
from pipeline.results import GraspPoint, Stalk
from server.cli.app import bench_app, detect_app, fail, read_model


def load_params(path: Path | None) -> CylinderParams:
    """A :class:`CylinderParams` from a JSON file (missing keys take the defaults); the word
    ``thesis`` instead of a file gives :meth:`CylinderParams.thesis` (Table 5.1 as printed)."""
    if path is None:
        return CylinderParams()
    if str(path) == "thesis" and not path.exists():
        return CylinderParams.thesis()
    return read_model(path, CylinderParams, "valid cylinder parameters")


@detect_app.command("cylinder")
def detect_cylinder(
    cloud: Annotated[Path, typer.Argument(help="point cloud (PLY, PCD or NPZ), metres")],
    json_out: Annotated[Path, typer.Option("--json", help="where to write the result JSON")],
    up: Annotated[str, typer.Option(help="the vertical in the cloud's frame, x,y,z")] = "0,0,1",
    plane_height: Annotated[
        float | None,
        typer.Option(help="manipulation plane height along up, m (default: median of cloud)"),
    ] = None,
    params: Annotated[
        Path | None,
        typer.Option(help="CylinderParams JSON (missing keys: defaults), or 'thesis' (Table 5.1)"),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="random seed, for repeatable runs")] = None,
) -> None:
    """Pipeline A (thesis ch. 5): find stalks as cylinders and pick the one to grasp."""
    up_vec = parse_vector(up, "--up")
    p = load_params(params)
    t = time.perf_counter()
    pc = read_cloud(cloud)
    load_s = time.perf_counter() - t
    det = detect_cylinders(pc, up=up_vec, plane_height_m=plane_height, params=p, seed=seed)
    res = det.result
    res.timings_s = {"load": load_s, **res.timings_s}
    res.write(json_out)
    if res.target is None:
        print(f"{res.reason}; wrote {json_out}")
    else:
        s = res.stalks[res.target]
        print(
            f"{len(res.stalks)} stalk(s); target {res.target}: radius {s.radius:.4f} m, "
            f"{s.score:.0f} votes of {p.repeats}; wrote {json_out}"
        )


# ---------------------------------------------------------------------------------------------
# Benchmark


def _to_world(stalk: Stalk, pose: NDArray[np.float64]) -> Stalk:
    r, t = pose[:3, :3], pose[:3, 3]
    base = r @ np.asarray(stalk.base) + t
    top = r @ np.asarray(stalk.top) + t
    return Stalk(base=tuple(base.tolist()), top=tuple(top.tolist()), radius=stalk.radius)  # type: ignore[arg-type]


def _score_target(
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


def _write_peer_ply(cloud: PointCloud, path: Path) -> None:
    """The cloud as the PCL peer reads it: float x/y/z with colour (white if it has none)."""
    rgb = cloud.rgb if cloud.rgb is not None else np.full((len(cloud), 3), 255, np.uint8)
    write_cloud(PointCloud(cloud.xyz, rgb), path)


def _run_peer(
    binary: Path,
    cloud: Path,
    out: Path,
    p: CylinderParams,
    up: NDArray[np.float64],
    plane_height: float,
    timeout_s: float,
) -> dict[str, Any] | None:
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
        fail(f"PCL peer {binary} failed on {cloud}: {exc}")
    data: dict[str, Any] = json.loads(out.read_text())
    return data


@bench_app.command("cylinder")
def bench_cylinder(
    scenes: Annotated[int, typer.Option(min=1, help="twin duo3d scenes (seeds seed..)")] = 20,
    seed: Annotated[int, typer.Option(min=0, help="first twin seed")] = 0,
    peer: Annotated[
        tuple[str, Path] | None,
        typer.Option(help="also run a peer program: 'pcl PATH' (the built pcl_cylinder)"),
    ] = None,
    params: Annotated[Path | None, typer.Option(help="CylinderParams JSON, or 'thesis'")] = None,
    peer_timeout: Annotated[float, typer.Option(help="seconds per peer run")] = 600.0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
) -> None:
    """Hit rate, radius error and stage times of pipeline A on twin duo3d scenes (and PCL's)."""
    from pipeline.twin import generate_dataset

    p = load_params(params)
    if peer is not None:
        kind, binary = peer
        if kind != "pcl":
            fail(f"--peer: unknown peer {kind!r}; the only one is 'pcl PATH'")
        if not binary.is_file():
            fail(f"--peer pcl {binary}: no such program; build ../shared/peers/pcl first")
    rows: list[dict[str, Any]] = []
    work = Path(tempfile.mkdtemp(prefix="stalkbot-bench-cylinder-"))
    try:
        for i in range(scenes):
            ds = generate_dataset(work / f"scene{i}", "duo3d", seed + i, frames=1, stereo=False)
            frame = ds.frames[0]
            cloud, pose = frame.cloud(), frame.pose
            up = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
            cpu = time.process_time()
            det = detect_cylinders(cloud, up=up, params=p, seed=i)
            cpu = time.process_time() - cpu
            res = det.result
            target = res.stalks[res.target] if res.target is not None else None
            crossing = getattr(target, "crossing", None)
            row: dict[str, Any] = {
                "seed": seed + i,
                "points": len(cloud),
                # CPU seconds of the whole detection (all threads): wall times on a shared
                # machine are pessimistic, CPU time is what an idle machine would take.
                "times_s": {**res.timings_s, "cpu_total": cpu},
                **_score_target(target, crossing, pose, ds.truth),
            }
            if peer is not None:
                ply = work / f"scene{i}.ply"
                _write_peer_ply(cloud, ply)
                height = getattr(res, "plane_height_m", float(np.median(cloud.xyz @ up)))
                t = time.perf_counter()
                child = resource.getrusage(resource.RUSAGE_CHILDREN)
                out = _run_peer(peer[1], ply, work / f"peer{i}.json", p, up, height, peer_timeout)
                wall = time.perf_counter() - t
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu = after.ru_utime + after.ru_stime - child.ru_utime - child.ru_stime
                row["peer"] = _peer_row(out, wall, pose, ds.truth, up, height)
                row["peer"]["times_s"]["cpu_total"] = cpu
            rows.append(row)
            print(_row_line(row), flush=True)
            shutil.rmtree(work / f"scene{i}", ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    summary = _summary(rows)
    for line in _summary_lines(summary, peer is not None):
        print(line)
    if json_out is not None:
        with atomic_write(json_out, "w") as f:
            f.write(json.dumps({"summary": summary, "scenes": rows}, indent=2))  # type: ignore[arg-type]


def _peer_row(
    out: dict[str, Any] | None,
    wall_s: float,
    pose: NDArray[np.float64],
    truth: Truth,
    up: NDArray[np.float64],
    height: float,
) -> dict[str, Any]:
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
    row = _score_target(target, crossing, pose, truth)
    row["times_s"] = {**out.get("timings_s", {}), "wall": wall_s}
    return row


def _row_line(row: dict[str, Any]) -> str:
    t = row["times_s"]
    err = row["radius_error_m"]
    line = (
        f"seed {row['seed']:3d}: {row['points']:6d} pts  hit {int(row['hit'])} "
        f"grasp {int(row['grasp_hit'])}  r err "
        f"{'  -   ' if err is None else f'{err * 1000:5.2f}'} mm  "
        f"ransac+refine {t.get('ransac', 0) + t.get('refine', 0):.3f} s"
    )
    if "peer" in row:
        pt = row["peer"]["times_s"]
        line += (
            f"  | pcl hit {int(row['peer']['hit'])} ransac {pt.get('ransac', float('nan')):.2f} s"
        )
    return line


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


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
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


def _summary_lines(summary: dict[str, Any], with_peer: bool) -> list[str]:
    lines = []
    for name in ("stalkbot", "pcl") if with_peer else ("stalkbot",):
        s = summary[name]
        err = s["median_radius_error_m"]
        times = ", ".join(f"{k} {v:.3f}" for k, v in s["median_times_s"].items())
        lines.append(
            f"{name:8s}: hit rate {s['hit_rate']:.2f} ({s['scenes']} scenes), grasp-point hit "
            f"rate {s['grasp_hit_rate']:.2f}, median radius error "
            f"{'n/a' if err is None else f'{err * 1000:.2f} mm'}; median times (s): {times}"
        )
    if with_peer:
        lines.append(
            f"RANSAC stage time ratio PCL / stalkbot (medians, stalkbot incl. refine and vote): "
            f"{summary['ransac_time_ratio_pcl_over_stalkbot']:.1f}x; whole-run CPU time ratio "
            f"{summary['cpu_time_ratio_pcl_over_stalkbot']:.1f}x; PCL timeouts "
            f"{summary['pcl_timeouts']}"
        )
    return lines
