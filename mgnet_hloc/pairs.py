"""Pairs files in HLoc's layout: one `name0 name1` line per pair."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable


def parse_pairs(path: Path) -> list[tuple[str, str]]:
    """Pairs file (one `name0 name1` per line; blank lines and # comments skipped)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Pairs file {path} does not exist.")
    pairs = []
    with open(path, "r") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 2:
                raise ValueError(f"{path}:{lineno}: expected 'name0 name1', got {line!r}.")
            pairs.append((fields[0], fields[1]))
    return pairs


def unique_pairs(pairs: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """Pairs in their first order, each unordered pair once ((a, b) and (b, a) once)."""
    seen = set()
    out = []
    for name0, name1 in pairs:
        if (name0, name1) in seen or (name1, name0) in seen:
            continue
        seen.add((name0, name1))
        out.append((name0, name1))
    return out
