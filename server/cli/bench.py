"""``stalkbot bench ...``: each benchmark's options and printout. The benchmarks themselves sit
beside what they measure (``pipeline/<stage>/bench.py``, :mod:`pipeline.twin.bench`,
:mod:`hardware.bench`), and every option's default comes from their parameter models."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.cloud import atomic_write
from pipeline.cylinder.bench import CylinderBenchParams
from pipeline.frontend.bench import FrontendBenchParams
from pipeline.grasp.bench import GraspBenchParams
from pipeline.grasp.params import DEFAULT_PRESET
from pipeline.stalks.bench import StalkBenchParams
from pipeline.twin.bench import TwinBenchParams
from server.bench.records import RECORDS_DIR
from server.cli.bench_records import RecordOption, RecordsDir, record_run
from server.cli.common import build_model, default, fail
from server.cli.cylinder import ParamsOption, load_params
from server.cli.grasp import GraspParamsOption, PresetOption

REPO_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
"""The real data folder beside the repository, where ``bench frontend`` looks for the Aloe
pair."""

JsonOut = Annotated[Path | None, typer.Option("--json", help="also write the figures as JSON")]
VariantOption = Annotated[
    list[str] | None,
    typer.Option(help="twin variant (repeat for several; default baseline and mixed)"),
]


def _write_json(path: Path | None, figures: object) -> None:
    if path is not None:
        with atomic_write(path, "w") as f:
            f.write(json.dumps(figures, indent=2))  # type: ignore[arg-type]


def bench_frontend(
    runs: Annotated[int, typer.Option(min=1, help="runs per stage (median reported)")] = default(
        FrontendBenchParams, "runs"
    ),
    seed: Annotated[int, typer.Option(help="twin seed")] = default(FrontendBenchParams, "seed"),
    level_frames: Annotated[
        int, typer.Option(min=0, help="also level this many twin flash frames, one per seed")
    ] = default(FrontendBenchParams, "level_frames"),
    level_seed: Annotated[
        int, typer.Option(help="seed of the first of them (levelling was tuned on 0-23)")
    ] = default(FrontendBenchParams, "level_seed"),
    noisy_scenes: Annotated[
        int, typer.Option(min=0, help="also stitch this many S7 scenes with real-stereo noise")
    ] = default(FrontendBenchParams, "noisy_scenes"),
    noisy_seed: Annotated[
        int, typer.Option(min=0, help="seed of the first of them (the tests use 4)")
    ] = default(FrontendBenchParams, "noisy_seed"),
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time each front-end stage on twin data (and the real aloe pair); print medians."""
    from pipeline.frontend.bench import frontend_bench

    params = build_model(FrontendBenchParams, "benchmark settings", runs=runs, seed=seed,
                         level_frames=level_frames, level_seed=level_seed,
                         noisy_scenes=noisy_scenes, noisy_seed=noisy_seed)  # fmt: skip
    rows = frontend_bench(params, REPO_DATA / "stereo_aloe")
    width = max(len(r.stage) for r in rows)
    print(f"{'stage':<{width}}  wall s   CPU s  notes   (medians of {runs} runs)")
    for r in rows:
        print(f"{r.stage:<{width}}  {r.wall_s:6.3f}  {r.cpu_s:6.3f}  {r.note}")
    figures = {r.stage: {"wall_s": r.wall_s, "cpu_s": r.cpu_s, "note": r.note} for r in rows}
    shown = [rows[0], *[r for r in rows if "SGBM" not in r.stage][:3]]  # stereo, then the rest
    record_run("frontend", params.model_dump(mode="json"), figures,
               [f"{r.stage}.wall_s" for r in shown], record=record,
               records_dir=records_dir)  # fmt: skip


def bench_cylinder(
    scenes: Annotated[int, typer.Option(min=1, help="twin duo3d scenes (seeds seed..)")] = default(
        CylinderBenchParams, "scenes"
    ),
    seed: Annotated[int, typer.Option(min=0, help="first twin seed")] = default(
        CylinderBenchParams, "seed"
    ),
    peer: Annotated[
        tuple[str, Path] | None,
        typer.Option(help="also run a peer program: 'pcl PATH' (the built pcl_cylinder)"),
    ] = None,
    params: ParamsOption = None,
    peer_timeout: Annotated[float, typer.Option(help="seconds per peer run")] = default(
        CylinderBenchParams, "peer_timeout_s"
    ),
    json_out: JsonOut = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Hit rate, radius error and stage times of pipeline A on twin duo3d scenes (and PCL's)."""
    from pipeline.cylinder.bench import scene_rows, summary

    p = load_params(params)
    binary = None
    if peer is not None:
        kind, binary = peer
        if kind != "pcl":
            fail(f"--peer: unknown peer {kind!r}; the only one is 'pcl PATH'")
    bench = build_model(CylinderBenchParams, "benchmark settings", scenes=scenes, seed=seed,
                        peer_timeout_s=peer_timeout)  # fmt: skip
    rows = []
    for row in scene_rows(bench, p, binary):
        rows.append(row)
        print(_cylinder_row(row), flush=True)
    figures = summary(rows)
    for line in _cylinder_summary(figures, binary is not None):
        print(line)
    _write_json(json_out, {"summary": figures, "scenes": rows})
    parameters = {**bench.model_dump(mode="json"), "peer": None if binary is None else "pcl",
                  "params": None if params is None else str(params)}  # fmt: skip
    record_run("cylinder", parameters, figures,
               ["stalkbot.hit_rate", "stalkbot.median_radius_error_m",
                "stalkbot.median_times_s.ransac"], record=record,
               records_dir=records_dir)  # fmt: skip


def _cylinder_row(row: dict[str, Any]) -> str:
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


def _cylinder_summary(summary: dict[str, Any], with_peer: bool) -> list[str]:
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


def bench_stalks(
    scenes: Annotated[
        int, typer.Option(help="twin flash scenes (5-frame stitched clouds)")
    ] = default(StalkBenchParams, "scenes"),
    first_seed: Annotated[
        int, typer.Option(help="seed of the first scene (tuning used 0-19; 100+ is held out)")
    ] = default(StalkBenchParams, "first_seed"),
    train_scenes: Annotated[int, typer.Option(help="training scenes per variant", min=0)] = (
        default(StalkBenchParams, "train_scenes")
    ),
    train_seed: Annotated[int, typer.Option(help="seed of the first training scene")] = default(
        StalkBenchParams, "train_seed"
    ),
    variant: VariantOption = None,
    scale: Annotated[
        float, typer.Option(help="image scale of the scenes' frames (0.5: ~550k points a frame)")
    ] = default(StalkBenchParams, "scale"),
    row_length: Annotated[
        float, typer.Option(help="length of the twin row for continuous scoring, m (0: skip)")
    ] = default(StalkBenchParams, "row_length_m"),
    row_seed: Annotated[int, typer.Option(help="seed of the twin row")] = default(
        StalkBenchParams, "row_seed"
    ),
    row_scale: Annotated[
        float, typer.Option(help="image scale of the row's frames (smaller: faster to make)")
    ] = default(StalkBenchParams, "row_scale"),
    sets: Annotated[str, typer.Option(help="comma-separated parameter sets")] = ",".join(
        default(StalkBenchParams, "sets")
    ),
    stitch: Annotated[str, typer.Option(help="icp (from odometry) or poses (true)")] = default(
        StalkBenchParams, "stitch"
    ),
    rows: Annotated[str, typer.Option(help="imaged: far-row stalks optional; all")] = default(
        StalkBenchParams, "rows"
    ),
    window: Annotated[int, typer.Option(help="frames per stitched cloud along the row")] = default(
        StalkBenchParams, "window"
    ),
    stride: Annotated[int, typer.Option(help="frames between row clouds")] = default(
        StalkBenchParams, "stride"
    ),
    cache: Annotated[
        Path | None, typer.Option(help="keep generated twin datasets here and reuse them")
    ] = None,
    thin_points: Annotated[
        int,
        typer.Option(
            help="also score and time the scenes' clouds thinned to this many points "
            "at random (the issue's ~800k-point clouds; 0: skip)"
        ),
    ] = default(StalkBenchParams, "thin_points"),
    json_out: JsonOut = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Discrete and continuous precision/recall/F1 of pipeline B on the twin, stage times."""
    import tempfile

    from pipeline.stalks.bench import stalk_bench

    chosen = {} if variant is None else {"variants": variant}
    params = build_model(
        StalkBenchParams, "benchmark settings", scenes=scenes, first_seed=first_seed,
        train_scenes=train_scenes, train_seed=train_seed, **chosen,
        scale=scale, row_length_m=row_length, row_seed=row_seed, row_scale=row_scale,
        sets=[s.strip() for s in sets.split(",") if s.strip()], stitch=stitch, rows=rows,
        window=window, stride=stride, thin_points=thin_points,
    )  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-") as tmp:
        root = cache if cache is not None else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        figures = stalk_bench(params, root)
    for name, out in figures.items():
        for key, d in out.items():
            if key == "continuous":
                m, t = d["stalk_map"], d["truth_map"]
                diam = (
                    "n/a"
                    if m["mean_diameter_m"] is None
                    else f"{1000 * m['mean_diameter_m']:.1f} mm"
                )
                print(f"{name:9s} continuous {_scores(d)}  {d['clouds']} clouds over "
                      f"{d['row_length_m']:g} m; map: {m['count']} stalks, {m['per_metre']:.1f}/m, "
                      f"mean diameter {diam} (truth: {t['count']:.0f}, {t['per_metre']:.1f}/m, "
                      f"{1000 * t['mean_diameter_m']:.1f} mm)")  # fmt: skip
                continue
            label = key if d["thin_points"] is None else f"thin {d['thin_points'] // 1000}k"
            print(f"{name:9s} {label:28s} {_scores(d)}  scenes {d['scenes']}, median "
                  f"{d['median_points']:,.0f} points")  # fmt: skip
            times = ", ".join(f"{k} {v:.2f}" for k, v in d["median_times_s"].items())
            print(f"{'':9s} times (median s): {times}")
    _write_json(json_out, figures)
    keys = [f"{name}.{key}.f1" for name, out in figures.items() for key in out]
    record_run("stalks", params.model_dump(mode="json"), figures, keys[:6], record=record,
               records_dir=records_dir)  # fmt: skip


def _scores(d: dict[str, Any]) -> str:
    return (f"P {d['precision']:.3f} R {d['recall']:.3f} F1 {d['f1']:.3f} "
            f"(tp {d['tp']}, fp {d['fp']}, fn {d['fn']})")  # fmt: skip


def bench_grasp(
    scenes: Annotated[int, typer.Option(help="held-out twin s7 scenes per variant", min=0)] = (
        default(GraspBenchParams, "scenes")
    ),
    seed: Annotated[int, typer.Option(help="seed of the first held-out scene")] = default(
        GraspBenchParams, "seed"
    ),
    train_scenes: Annotated[int, typer.Option(help="training scenes per variant", min=0)] = (
        default(GraspBenchParams, "train_scenes")
    ),
    train_seed: Annotated[int, typer.Option(help="seed of the first training scene")] = default(
        GraspBenchParams, "train_seed"
    ),
    variant: VariantOption = None,
    frames: Annotated[int, typer.Option(help="frames per dataset", min=2)] = default(
        GraspBenchParams, "frames"
    ),
    scale: Annotated[
        float, typer.Option(help="twin image scale (1 = full S7 resolution)")
    ] = default(GraspBenchParams, "scale"),
    preset_name: PresetOption = DEFAULT_PRESET,
    params_file: GraspParamsOption = None,
    data_dir: Annotated[
        Path | None, typer.Option(help="keep/reuse the generated datasets here (default: temp)")
    ] = None,
    json_out: JsonOut = None,
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Precision, coverage and per-stage median times of pipeline C on twin s7 scenes.

    See :mod:`pipeline.grasp.bench`: each twin variant's training and held-out seeds are
    reported apart; the reach is the arm's IK with the robot at the last frame
    (:func:`hardware.reach.arm_reachability`).
    """
    import tempfile

    from hardware.reach import arm_reachability
    from pipeline.grasp.bench import scene_rows, summarize
    from server.cli.grasp import load_params as load_grasp_params

    params = load_grasp_params(preset_name, params_file, None, None, None)
    chosen = {} if variant is None else {"variants": variant}
    bench = build_model(GraspBenchParams, "benchmark settings", scenes=scenes, seed=seed,
                        train_scenes=train_scenes, train_seed=train_seed, frames=frames,
                        scale=scale, **chosen)  # fmt: skip
    groups: dict[str, dict[str, Any]] = {}
    reach = arm_reachability()
    with tempfile.TemporaryDirectory(prefix="stalkbot-bench-grasp-") as tmp:
        root = data_dir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for name, split, seeds in bench.runs():
            rows = []
            for row in scene_rows(bench, params, reach, root, variant=name, seeds=seeds):
                rows.append(row)
                odo = row["odometry_pairs"]
                typer.echo(
                    f"{name} {split} seed {row['seed']}: {row['grasp_points']} grasp points, "
                    f"{row['wrong']} wrong, {row['covered']}/{row['required']} reachable stalks "
                    f"covered, {row['timings_s']['total']:.2f} s wall, {row['cpu_s']:.2f} s CPU"
                    + (f", {odo} of {frames - 1} pairs by odometry only" if odo else "")
                )
            groups[f"{name}/{split}"] = {"seeds": [seeds[0], seeds[-1]], **summarize(rows)}
    figures = {"preset": preset_name if params_file is None else str(params_file),
               "groups": groups}  # fmt: skip
    typer.echo(json.dumps(figures, indent=2))
    for key, g in groups.items():
        typer.echo(f"{key:20s} precision {g['precision']:.3f} ({g['wrong']} wrong of "
                   f"{g['grasp_points']}), coverage {g['coverage']:.3f}, median "
                   f"{g['median_wall_s'].get('total', 0.0):.3f} s a scene")  # fmt: skip
    _write_json(json_out, figures)
    keys = [f"groups.{k}.{f}" for k in groups for f in ("precision", "coverage")]
    record_run("grasp", {**bench.model_dump(mode="json"), "preset": figures["preset"]}, figures,
               keys[:6], record=record, records_dir=records_dir)  # fmt: skip


def bench_twin(
    profile: Annotated[str, typer.Option(help="camera profile")] = default(
        TwinBenchParams, "profile"
    ),
    scale: Annotated[float, typer.Option(help="image resolution / the camera's full")] = default(
        TwinBenchParams, "scale"
    ),
    frames: Annotated[int, typer.Option(help="frames per dataset")] = default(
        TwinBenchParams, "frames"
    ),
    runs: Annotated[int, typer.Option(help="generations to take the median of")] = default(
        TwinBenchParams, "runs"
    ),
    seed: Annotated[int, typer.Option(help="seed of the first run (then +1, +2, ...)")] = default(
        TwinBenchParams, "seed"
    ),
    stereo: Annotated[bool, typer.Option(help="include OpenCV stereo clouds")] = default(
        TwinBenchParams, "stereo"
    ),
    record: RecordOption = False,
    records_dir: RecordsDir = RECORDS_DIR,
) -> None:
    """Time twin generation (median of runs), dataset size, and stereo depth error on stalks."""
    from pipeline.twin.bench import twin_bench

    params = build_model(TwinBenchParams, "benchmark settings", profile=profile, scale=scale,
                         frames=frames, runs=runs, seed=seed, stereo=stereo)  # fmt: skip
    figures = twin_bench(params)
    print(json.dumps(figures))
    record_run("twin", params.model_dump(mode="json"), figures,
               ["wall_s_median", "size_mb_median", "stereo_median_rel_depth_error_on_stalks"],
               record=record, records_dir=records_dir)  # fmt: skip
