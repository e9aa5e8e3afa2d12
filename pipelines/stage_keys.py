"""Stages keyed by content: a stage's output is reused only for the inputs it was made from.

Each stage records a key of its inputs beside its output, `<output>.key.json`, once the
output is complete: the images it read (`image_key`: each name with its size and
modification time), the keys of the stages it reads (their digests), and the options it
ran with. On a re-run, `StageKey.reason` compares the key with the record:
  - the same key and a complete output: the output is kept;
  - other inputs (images added, removed or changed, an upstream stage redone) or no record
    (an output of an older version, which recorded only the folder's path): the stage is
    redone, atomically (the old output stays until the new one replaces it), and the log says
    why, or extended where the stage can keep what it has (pipelines.aachen's features:
    HLoc's skip-existing, new images extracted, old ones kept);
  - other `options` (confs, weights, a mapper) than those recorded: refused, an error naming
    the output (`check_options`): what was computed with other options is never replaced
    without the user asking; delete it or use a new --export_dir.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from mgnet_hloc import logger
from mgnet_hloc.atomic import atomic_write_text

SHOWN_NAMES = 5  # a message names at most this many images


def _json(value):
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def digest(value) -> str:
    """12 hex digits of the SHA-1 of a JSON-able value (keys in any order give the same)."""
    return hashlib.sha1(json.dumps(_json(value), sort_keys=True).encode()).hexdigest()[:12]


def file_key(path: Path) -> list[int]:
    """What identifies a file's content without reading it: [size in bytes, mtime in ns]."""
    stat = Path(path).stat()
    return [stat.st_size, stat.st_mtime_ns]


def _names(names: list[str]) -> str:
    shown = ", ".join(sorted(names)[:SHOWN_NAMES])
    return shown + (", ..." if len(names) > SHOWN_NAMES else "")


@dataclass
class ImageSet:
    """The readable images of a folder: {name relative to it (/-separated): [size, mtime_ns]}."""

    folder: Path
    images: dict[str, list[int]]
    skipped: list[str] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return sorted(self.images)


def image_key(folder: Path, names: list[str] | None = None, option: str = "--image_dir") -> ImageSet:
    """The images of `folder` (every file below it, as COLMAP reads a folder; or the given
    `names`) that OpenCV can read by their header, each with its size and modification time.
    The files that are not readable images are skipped and counted in one log line; a folder
    with no readable image is an error naming it (and `option`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"Image folder {folder} does not exist or is not a folder ({option}).")
    if names is None:
        names = sorted(
            (Path(root) / f).relative_to(folder).as_posix() for root, _, files in os.walk(folder) for f in files
        )
    images, skipped = {}, []
    for name in names:
        path = folder / name
        if path.is_file() and cv2.haveImageReader(str(path)):
            images[name] = file_key(path)
        else:
            skipped.append(name)
    if skipped:
        shown = _names(skipped)
        logger.warning("Image folder %s: %d files skipped, not readable images: %s.", folder, len(skipped), shown)
    if not images:
        raise ValueError(f"Image folder {folder} holds no readable image ({len(skipped)} files skipped) ({option}).")
    return ImageSet(folder, images, skipped)


def describe_change(old: dict, new: dict) -> str:
    """What differs between two keys, for the log: images added, removed or changed (named),
    the other entries by name ("features changed")."""
    parts = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict) and k == "images":
            added = [n for n in b if n not in a]
            removed = [n for n in a if n not in b]
            changed = [n for n in b if n in a and a[n] != b[n]]
            for what, which in (("added", added), ("removed", removed), ("changed", changed)):
                if which:
                    parts.append(f"{len(which)} image{'s' if len(which) > 1 else ''} {what} ({_names(which)})")
        else:
            parts.append(f"{k} changed")
    return "; ".join(parts) or "inputs changed"


class StageKey:
    """The key of one stage's output (see the module's doc): `reason(complete)` says why the
    stage must run (None: keep the output), `done()` records the key once the output is
    complete, `digest` goes into the keys of the stages that read this output."""

    def __init__(self, output: Path, key: dict, options: dict | None = None):
        self.output = Path(output)
        self.key, self.options = _json(key), _json(options or {})
        self.path = self.output.with_name(self.output.name + ".key.json")
        self.digest = digest({"key": self.key, "options": self.options})

    def recorded(self) -> dict | None:
        """The record beside the output, or None."""
        return json.loads(self.path.read_text()) if self.path.exists() else None

    def check_options(self) -> None:
        """Refuse, naming the output, when it was recorded as made with other options."""
        record = self.recorded()
        if record is None or record.get("options", {}) == self.options:
            return
        old = record.get("options", {})
        diff = "; ".join(
            f"{k}: {old.get(k)!r}, now {self.options.get(k)!r}"
            for k in sorted(set(old) | set(self.options))
            if old.get(k) != self.options.get(k)
        )
        raise ValueError(
            f"{self.output} was made with other options ({diff}): delete it (and {self.path.name}) to "
            "recompute it, or use a new --export_dir."
        )

    def reason(self, complete: bool) -> str | None:
        """None when the output is complete and was made from this key; else why the stage
        runs: "missing", what changed (describe_change), or that no key was recorded."""
        if not complete:
            return "missing"
        record = self.recorded()
        if record is None:
            return "no record of its inputs (made by an older version)"
        if record.get("digest") == self.digest:
            return None
        return describe_change(record.get("key", {}), self.key)

    def done(self) -> None:
        """Record the key (atomically) once the output is complete."""
        record = {"digest": self.digest, "options": self.options, "key": self.key}
        atomic_write_text(self.path, json.dumps(record, indent=1, sort_keys=True) + "\n")


def log_stage(what: str, output: Path, reason: str | None, extended: bool = False) -> None:
    """One log line: `what` in `output` kept, made, redone (and why) or extended."""
    if reason is None:
        logger.info("%s in %s exist, kept.", what, output)
    elif reason != "missing":
        logger.info("%s in %s: %s; %s.", what, output, reason, "extended" if extended else "redone")
