"""What a batch worker runs on one dataset, wherever it is: the dataset's files (a folder on a
shared disk, or shipped as the files' bytes and written into a temporary folder), the pipeline
on them (:func:`server.services.tasks.detect_on_dataset`), and everything the store keeps of the run
returned as plain data: the result, the dataset's facts, the stitched cloud's bytes. Nothing
is left on the worker's disk and no path of the worker's is returned, so the caller needs no
disk in common with it.
"""

from __future__ import annotations

import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from pipeline.errors import StalkbotError
from pipeline.progress import CancelToken


def pack_dataset(folder: Path) -> dict[str, Any]:
    """The files of the dataset ``folder``: its relative paths to their bytes, each a uint8
    array (Ray hands arrays to a worker without copying them out of its object store; a tar's
    bytes would be copied twice more, in building it and in unpickling it)."""
    import numpy as np

    if not (folder / "manifest.json").is_file():
        raise StalkbotError(f"{folder}: not a dataset (no manifest.json)")
    return {
        path.relative_to(folder).as_posix(): np.fromfile(path, dtype=np.uint8)
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def unpack_dataset(files: dict[str, Any], into: Path) -> Path:
    """Files from :func:`pack_dataset` written under ``into``; refuses paths that leave it."""
    into.mkdir(parents=True, exist_ok=True)
    root = into.resolve()
    for rel, data in files.items():
        target = (root / rel).resolve()
        if not target.is_relative_to(root) or target == root:
            raise StalkbotError(f"a shipped dataset names a file outside it: {rel!r}")
        target.parent.mkdir(parents=True, exist_ok=True)
        data.tofile(target)
    return into


def _noop(fraction: float, message: str) -> None:
    pass


def run_dataset(
    pipeline: str,
    params: BaseModel,
    folder: str | None,
    archive: dict[str, Any] | None,
    with_facts: bool,
    stitched_to: str | None = None,
) -> dict[str, Any]:
    """The pipeline with its validated ``params`` on one dataset: ``folder`` (a path this
    worker can read) or ``archive`` (its files, :func:`pack_dataset`). Returns the detection
    output of ``detect_on_dataset`` (without its worker-side path), ``stitched_bytes`` (the
    stitched cloud's file as a uint8 array, or None), ``facts`` (what the store records of a
    new dataset, when ``with_facts``), the pipeline's ``seconds`` and the ``worker`` that ran
    it. With ``stitched_to`` (a worker that sees the caller's disk) the stitched cloud is
    written there instead of sent back."""
    from server.services.tasks import detect_on_dataset

    _one_core()
    with tempfile.TemporaryDirectory(prefix="stalkbot-batch-", dir=_scratch()) as tmp:
        work = Path(tmp)
        if archive is not None:
            root = unpack_dataset(archive, work / "dataset")
        elif folder is not None:
            root = Path(folder)
        else:
            raise ValueError("run_dataset needs a folder or an archive")
        stitched_path = Path(stitched_to) if stitched_to else work / "stitched.ply"
        t0 = time.perf_counter()
        out = detect_on_dataset(
            pipeline,
            params,
            str(root),
            str(stitched_path),
            None,
            progress=_noop,
            cancel=CancelToken(),
            with_facts=with_facts,
        )
        # The facts are the runner's work (a new dataset's record), not the pipeline's.
        seconds = time.perf_counter() - t0 - out.pop("facts_s", 0.0)
        stitched_bytes = None
        if "stitched" in out:
            out["stitched"].pop("path")
            if stitched_to is None:
                import numpy as np

                stitched_bytes = np.fromfile(stitched_path, dtype=np.uint8)
    return {
        "facts": None,
        **out,
        "stitched_bytes": stitched_bytes,
        "stitched_path": stitched_to if stitched_bytes is None and "stitched" in out else None,
        "seconds": seconds,
        "worker": f"{socket.gethostname()}:{os.getpid()}",
    }


def _one_core() -> None:
    """Open3D's own thread pool down to one thread: a batch worker is one core (OpenMP and
    BLAS are one thread already, engines.py), or two workers on two cores would each run a
    second thread in the other's way (each slower, and two well short of twice one's
    throughput: ``stalkbot bench batch`` shows it)."""
    from pipeline.o3d import open3d

    utility = open3d().utility
    if hasattr(utility, "set_max_threads"):
        utility.set_max_threads(1)


def _scratch() -> str | None:
    """Where a shipped dataset is unpacked: memory (``/dev/shm``) where the machine has it, so
    the files a worker reads once are not written to its disk first."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None
