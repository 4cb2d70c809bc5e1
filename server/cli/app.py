"""The ``stalkbot`` command: its groups and commands, loaded lazily, and the error boundary.

Every command lives in a module of :mod:`server.cli` as a plain function with Typer-annotated
parameters; :data:`COMMANDS` names where each one is and its one-line help. A group imports a
command's module only to run it or to show its own ``--help``, so ``stalkbot --help`` and
``stalkbot detect --help`` import neither Open3D nor SciPy and answer at once, and a command
pays only for what it runs.

:func:`main` turns user errors (:class:`pipeline.errors.StalkbotError`) into one line on stderr
and exit code 1, and prints library warnings as one line each, so a user never sees a traceback
for their own mistake.
"""

import sys
import warnings
from importlib import import_module
from typing import Any, ClassVar

import typer
from typer.core import TyperCommand, TyperGroup

from pipeline.errors import StalkbotError
from pipeline.registry import PIPELINES

EXIT_USER_ERROR = 1

DETECT_COMMANDS = {
    "cylinder": "cylinder:detect_cylinder",
    "stalks": "stalks:detect_stalks",
    "grasp": "grasp:detect_grasp",
}
"""Where each pipeline's ``stalkbot detect`` command is (each has its own options)."""

Entry = tuple[str, str]
"""Where a command is (``"module:function"`` under :mod:`server.cli`) and its one-line help,
which must be the first line of the function's docstring (a test checks it)."""

COMMANDS: dict[str, dict[str, Entry]] = {
    "": {
        "calibrate": (
            "frontend:calibrate",
            "Calibrate a stereo pair from chessboard images; print RMS and rejected pairs.",
        ),
        "stitch": (
            "frontend:stitch",
            "Stitch clouds by chained point-to-plane ICP (from odometry or from identity).",
        ),
        "level": (
            "frontend:level",
            "Find the ground by RANSAC on brown points and rotate it to z = 0.",
        ),
        "evaluate": (
            "evaluate:evaluate",
            "Print precision, recall, F1 (and grasp-point correctness) as JSON.",
        ),
        "serve": (
            "serve:serve",
            "Start the stalkbot server: the operator console at / and the REST API under /api.",
        ),
        "demo": (
            "demo:demo",
            "Generate a twin field, run every pipeline and a simulated reading, print a summary.",
        ),
        "ingest": (
            "ingest:ingest",
            "Ingest a ROS 1 bag, ROS 2 bag or MCAP into a dataset (or --list its topics).",
        ),
        "map": (
            "map:map_row",
            "Map a row's stalks from its datasets: positions, diameters, counts per metre, gaps.",
        ),
        "batch": (
            "batch:batch",
            "Run a pipeline over many datasets; store and score each run, resume where it stopped.",
        ),
        "tune": (
            "tune:tune",
            "Tune a pipeline's parameters on the labelled clouds (Optuna); write the best set.",
        ),
    },
    "twin": {
        "generate": (
            "twin:generate",
            "Render a twin row: stereo pairs, truth depth and labels, clouds, poses, odometry, "
            "truth.",
        ),
        "info": ("twin:info", "Print a dataset's manifest summary."),
    },
    "stereo": {
        "disparity": (
            "frontend:disparity",
            "Disparity map of a rectified pair (StereoSGBM), saved as float32 .npy.",
        ),
        "cloud": (
            "frontend:cloud",
            "Rectify (unless the camera is already rectified), match and reproject to a cloud.",
        ),
    },
    # one command per pipeline, its help the pipeline's own (pipeline.registry)
    "detect": {name: (DETECT_COMMANDS[name], p.command_help) for name, p in PIPELINES.items()},
    "bench": {
        "frontend": (
            "bench:bench_frontend",
            "Time each front-end stage on twin data (and the real aloe pair); print medians.",
        ),
        "cylinder": (
            "bench:bench_cylinder",
            "Hit rate, radius error and stage times of pipeline A on twin duo3d scenes (and "
            "PCL's).",
        ),
        "stalks": (
            "bench:bench_stalks",
            "Discrete and continuous precision/recall/F1 of pipeline B on the twin, stage times.",
        ),
        "grasp": (
            "bench:bench_grasp",
            "Precision, coverage and per-stage median times of pipeline C on twin s7 scenes.",
        ),
        "arm": (
            "bench_arm:bench_arm",
            "Print IK solves/s, real-time loop period error, time to target and e-stop stopping.",
        ),
        "server": (
            "bench_server:bench_server",
            "Time a real stalkbot serve: start-up, state under load, WebSocket rate, inserts, a "
            "run.",
        ),
        "control": (
            "bench_control:bench_control",
            "Run routines idle and under load; print faults by kind, loop p50/p99/max, e-stop "
            "latency.",
        ),
        "console": (
            "bench_console:bench_console",
            "Time the console in headless Chromium: first paint, robot panel rate, e-stop, 3-D "
            "view.",
        ),
        "twin": (
            "bench:bench_twin",
            "Time twin generation (median of runs), dataset size, and stereo depth error on "
            "stalks.",
        ),
        "mcap": (
            "export:bench_mcap",
            "Time the MCAP export of a twin s7 dataset with its run: median, min, max s, size "
            "(< 2 s).",
        ),
        "ingest": (
            "ingest:bench_ingest",
            "Time ingest of synthetic lidar PointCloud2 bags (ROS 1, MCAP); print median MB/s.",
        ),
        "batch": (
            "batch:bench_batch",
            "Time batches on local Ray (1 and 2 workers) and the process pool; print throughput.",
        ),
        "tune": (
            "tune:bench_tune",
            "Time a tuning study of pipeline B on labelled twin clouds; print minutes and s/trial.",
        ),
        "report": (
            "bench_records:bench_report",
            "Write BENCHMARKS.md from the benchmark records (benchmarks/*.json).",
        ),
    },
    "user": {
        "add": (
            "serve:user_add",
            "Add a user with a role and print their token (shown once, stored hashed).",
        ),
    },
    "export": {
        "brapi": (
            "export:export_brapi",
            "Export penetrometer readings and stalk counts as BrAPI v2.1 JSON (a folder, a "
            "server).",
        ),
        "mcap": (
            "export:export_mcap",
            "Write a dataset or a stored run as MCAP for Foxglove: clouds, poses, stalks, "
            "readings.",
        ),
    },
    "robot": {
        "run": (
            "robot:run",
            "Run the robot's controller (its 250 Hz loop, supervisor and routines) on its own.",
        ),
    },
    "arm": {
        "simulate": (
            "arm:simulate",
            "Run one full gripping and penetrometer routine on the simulated robot.",
        ),
    },
}

GROUP_HELP = {
    "twin": "Digital-twin sorghum fields with known truth.",
    "stereo": "Stereo matching: disparity maps and clouds.",
    "detect": "Run a detection pipeline on a cloud.",
    "bench": "Benchmarks that print measured figures.",
    "arm": "The arm, gripper and penetrometer.",
    "robot": "The robot's controller process.",
    "user": "Users of the server and their tokens.",
    "export": "Datasets, runs and readings in other tools' formats: MCAP (Foxglove), BrAPI.",
}


def load_command(name: str, entry: Entry) -> typer.core.TyperCommand:
    """The Click command of ``entry``: its module imported, its function made a command."""
    module, function = entry[0].split(":")
    callback = getattr(import_module(f"server.cli.{module}"), function)
    single = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    single.command(name)(callback)
    command = typer.main.get_command(single)
    command.name = name
    return command  # type: ignore[return-value]


class LazyGroup(TyperGroup):
    """A group whose commands (:data:`COMMANDS` under ``key``) are imported on first use.

    While the group prints its own help, a command not yet imported is listed from its entry
    (name and one-line help) without being imported. Groups print plain help (no rich
    formatting): importing rich's renderer would be most of a group's ``--help`` time; each
    command's own help is rich."""

    key: ClassVar[str] = ""
    _listing = False

    def list_commands(self, ctx: Any) -> list[str]:
        return [*super().list_commands(ctx), *COMMANDS[self.key]]

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        found = super().get_command(ctx, cmd_name)
        entry = COMMANDS[self.key].get(cmd_name)
        if found is not None or entry is None:
            return found
        if self._listing:
            return TyperCommand(cmd_name, help=entry[1], short_help=entry[1])
        command = load_command(cmd_name, entry)
        self.add_command(command, cmd_name)
        return command

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


def _group_class(key: str) -> type[LazyGroup]:
    return type(f"LazyGroup_{key or 'root'}", (LazyGroup,), {"key": key})


app = typer.Typer(
    name="stalkbot",
    help="Find stalks in stereo point clouds, grasp them and measure rind strength.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    cls=_group_class(""),
    rich_markup_mode=None,
)


@app.callback()
def _root() -> None:
    """Find stalks in stereo point clouds, grasp them and measure rind strength."""


for _key, _help in GROUP_HELP.items():
    app.add_typer(
        typer.Typer(
            help=_help, no_args_is_help=True, cls=_group_class(_key), rich_markup_mode=None
        ),
        name=_key,
    )


def _one_line_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: str | None = None,
) -> None:
    print(f"warning: {message}", file=sys.stderr)


def main() -> None:
    """Entry point of the ``stalkbot`` console script."""
    warnings.showwarning = _one_line_warning
    try:
        app()
    except StalkbotError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
