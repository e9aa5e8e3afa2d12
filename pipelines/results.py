"""Results files in the visuallocalization.net format and the localization log beside them.

One line per query: `name qw qx qy qz tx ty tz`, world-to-camera (COLMAP convention), the
image's file name without folders for Aachen.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap

from .models import atomic_write_text


def format_pose(name: str, pose: pycolmap.Rigid3d) -> str:
    x, y, z, w = pose.rotation.quat
    tx, ty, tz = pose.translation
    return f"{name} {w:.17g} {x:.17g} {y:.17g} {z:.17g} {tx:.17g} {ty:.17g} {tz:.17g}"


def write_poses(poses: dict[str, pycolmap.Rigid3d], path: Path, strip_folders: bool = True) -> None:
    """Write {name: cam_from_world}; names lose their folders when `strip_folders`."""
    lines = []
    seen = {}
    for name, pose in poses.items():
        out = name.split("/")[-1] if strip_folders else name
        if out in seen:
            raise ValueError(f"{path}: queries {seen[out]} and {name} share the file name {out}")
        seen[out] = name
        lines.append(format_pose(out, pose))
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def read_poses(path: Path) -> dict[str, pycolmap.Rigid3d]:
    """Read a results (or ground-truth) file -> {name: cam_from_world}."""
    poses = {}
    for line_no, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            raise ValueError(f"{path}:{line_no}: expected `name qw qx qy qz tx ty tz`")
        try:
            q = np.array(fields[1:5], np.float64)
            t = np.array(fields[5:8], np.float64)
        except ValueError:
            raise ValueError(f"{path}:{line_no}: non-numeric pose values") from None
        norm = np.linalg.norm(q)
        if not np.isfinite(norm) or norm == 0 or not np.all(np.isfinite(t)):
            raise ValueError(f"{path}:{line_no}: invalid pose for {fields[0]}")
        if fields[0] in poses:
            raise ValueError(f"{path}:{line_no}: {fields[0]} appears twice")
        poses[fields[0]] = pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q[1:], q[0]] / norm), t)
    return poses


def log_path(results: Path) -> Path:
    """Where the per-query localization log of a results file lives."""
    results = Path(results)
    return results.with_name(results.stem + "_log.json")


def read_log(results: Path) -> dict[str, dict] | None:
    """The per-query log written with a results file, keyed by file name; None if absent."""
    path = log_path(results)
    if not path.exists():
        return None
    return {name.split("/")[-1]: entry for name, entry in json.loads(path.read_text()).items()}
