"""A file uploaded to the API, kept under the data directory whole or not at all."""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from fastapi import UploadFile

T = TypeVar("T")


def save_upload(
    file: UploadFile, folder: Path, suffix: str, check: Callable[[Path], T]
) -> tuple[Path, T]:
    """``file`` streamed to a temporary name in ``folder``, ``check``ed whole (what it answers
    is returned; what it raises leaves nothing behind), then renamed to a fresh
    ``<uuid><suffix>`` there: the stored file and the check's answer."""
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".upload-", suffix=suffix, dir=folder)
    try:
        with os.fdopen(fd, "wb") as out:
            shutil.copyfileobj(file.file, out, 1 << 20)
        checked = check(Path(tmp))
        path = folder / f"{uuid.uuid4().hex}{suffix}"
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path, checked
