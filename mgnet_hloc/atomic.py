"""Atomic file writes: a file is either its old self or completely new, never half written."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: Path, copy: bool = False, keep_extension: bool = False) -> Iterator[Path]:
    """A temporary path beside `path` to write to; when the block succeeds it replaces
    `path` (os.replace), when it fails it is removed and `path` is untouched.

    The temporary name is fixed (`<name>.tmp`, or `<stem>.tmp<suffix>` with keep_extension,
    for writers that pick the format by extension), so one left by a killed process is
    overwritten by the next write. copy: start from a copy of `path` (when it exists), to
    append to it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}" if keep_extension else f"{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    if copy and path.exists():
        shutil.copyfile(path, tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file atomically (`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
