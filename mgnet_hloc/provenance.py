"""What an output was made from: a JSON record beside it, written once and compared on reuse."""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from .atomic import atomic_write_text


def record_or_compare(path: Path, made_from: dict) -> str | None:
    """Write `made_from` as the JSON file `path` where there is none; where there is one,
    return what differs from it ("key: old, now new; ...") and write nothing, or None when
    it is the same (_same: an option added since and left at None changes nothing)."""
    made_from = json.loads(json.dumps(made_from, sort_keys=True, default=str))
    if not path.exists():
        atomic_write_text(path, json.dumps(made_from, indent=1, sort_keys=True) + "\n")
        return None
    old = json.loads(path.read_text())
    if _same(old, made_from):
        return None
    return "; ".join(
        f"{k}: {old.get(k)!r}, now {made_from.get(k)!r}"
        for k in sorted(set(old) | set(made_from))
        if k not in made_from or not _same(old.get(k), made_from[k])
    )


def _same(old, new) -> bool:
    """Whether a recorded value is the new one; a key of a dict that the record lacks counts
    as the same where its new value is None (an option added since, at its default: off)."""
    if isinstance(old, dict) and isinstance(new, dict):
        return set(old) <= set(new) and all(_same(old[k], v) if k in old else v is None for k, v in new.items())
    return old == new


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, or what `platform` knows elsewhere."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit(path: Path | None = None) -> str | None:
    """The commit checked out where `path` (default: this package) lies, with "-dirty" when
    tracked files differ from it; None outside a git checkout or without git."""
    cwd = Path(path or Path(__file__).parent)
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("-dirty" if dirty else "")


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def command_line() -> list[str]:
    """This process's command line as typed (`python -m module args`: sys.orig_argv with the
    interpreter's path as "python"), or sys.argv where the original is not known."""
    argv = list(getattr(sys, "orig_argv", None) or sys.argv)
    if argv and Path(argv[0]).name.startswith("python"):
        argv[0] = "python"
    return argv


def run_record(weights=None) -> dict:
    """What a measurement ran on, for its results file: the machine (CPU model, cores,
    torch's threads, the 1-minute load average: other jobs beside it), torch's version, the
    git commit of this checkout, the SHA-256 of each weights file (`weights`: None,
    "default", a path or a list of them), the command line and the date."""
    import torch

    from .checkpoint import DEFAULT_WEIGHTS

    if weights is None:
        weights = []
    elif isinstance(weights, (str, Path)):
        weights = [weights]
    digests = {}
    for w in weights:
        path = DEFAULT_WEIGHTS if str(w) == "default" else Path(w)
        digests[str(w)] = file_digest(path) if path.is_file() else None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
        "cuda_device": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "commit": git_commit(),
        "weights_sha256": digests,
        "command": command_line(),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
