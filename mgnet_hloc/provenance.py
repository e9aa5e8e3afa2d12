"""What an output was made from: a JSON record beside it, written once and compared on reuse."""

from __future__ import annotations

import json
from pathlib import Path

from .atomic import atomic_write_text


def record_or_compare(path: Path, made_from: dict) -> str | None:
    """Write `made_from` as the JSON file `path` where there is none; where there is one,
    return what differs from it ("key: old, now new; ...") and write nothing, or None when
    it is the same."""
    made_from = json.loads(json.dumps(made_from, sort_keys=True, default=str))
    if not path.exists():
        atomic_write_text(path, json.dumps(made_from, indent=1, sort_keys=True) + "\n")
        return None
    old = json.loads(path.read_text())
    if old == made_from:
        return None
    return "; ".join(
        f"{k}: {old.get(k)!r}, now {made_from.get(k)!r}"
        for k in sorted(set(old) | set(made_from))
        if old.get(k) != made_from.get(k)
    )
