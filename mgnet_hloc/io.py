"""Features and matches in HLoc's exact file layout (pairs files: mgnet_hloc.pairs).

features.h5: one group per image name ("/" in a name gives nested groups) holding
`keypoints` (N, 2) pixels (centers at integer coordinates), `descriptors` (D, N),
`scores` (N,), `image_size` (2,) = (w, h), plus the keypoint `uncertainty` attribute
HLoc's triangulation reads. With as_half (HLoc's default) descriptors, scores, scales and
orientations are float16; keypoints stay float32 (float16 is 1 px coarse above 1024 px,
2 px above 2048; HLoc's readers take any float dtype).
matches.h5: one group per pair, key `names_to_pair(name0, name1)`, holding `matches0`
(N0,) int16 (index into image 1 or -1) and `matching_scores0` (N0,) float16. Readers
also accept the reversed pair (matches flipped) and the old "_"-joined key.

Writes are atomic per item and never leave a broken file behind: an HDF5 file held
open for writing is unreadable after a kill, so new items go first to small part files
(`<file>.parts/part-*.h5`, each written by mgnet_hloc.atomic.atomic_path) and are
merged into a copy of the main file that replaces it (atomic_path again). A killed run
leaves the main file intact plus the parts written so far; the next write merges them.
Several processes may write one file: part names are unique per process, and writing a
part, merging and listing keys hold an exclusive lock on `<file>.lock` (fcntl.flock, released
by the system when a process dies; the file exists only while the lock is held), so no
process merges into or deletes what another is writing.
"""

from __future__ import annotations

import fcntl
import os
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import h5py
import numpy as np

from . import logger
from .atomic import atomic_path
from .pairs import unique_pairs

MAX_INT16 = np.iinfo(np.int16).max


class MissingItemError(KeyError):
    """An image or a pair is not in an HDF5 file (the message names both)."""

    def __str__(self) -> str:
        return str(self.args[0])


class CorruptFileError(OSError, ValueError):
    """An HDF5 file that cannot be read (truncated or corrupted); the message names it."""


H5_ERRORS = (OSError, RuntimeError, KeyError)  # what h5py raises on a corrupted file


def _corrupted(filename, what: str, error: BaseException) -> CorruptFileError:
    return CorruptFileError(
        f"Cannot read {what} from HDF5 file {filename} ({error}); it is truncated or corrupted "
        "(e.g. a process was killed while writing it, or a bad copy): delete it and recompute."
    )


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """HLoc's key of a pair in matches.h5 ("/" in names replaced by "-")."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """HLoc's older pair key, joined by "_"."""
    return names_to_pair(name0, name1, separator="_")


def check_pair_keys(pairs: Iterable[tuple[str, str]], source: Path | str = "the pairs") -> None:
    """ValueError naming both pairs if two different pairs would get the same matches.h5
    key, in either orientation (names that differ only by "/" against "-")."""
    seen: dict[tuple[str, str], tuple[str, str]] = {}
    for a, b in unique_pairs(pairs):
        key = tuple(sorted((a.replace("/", "-"), b.replace("/", "-"))))
        other = seen.setdefault(key, (a, b))
        if other != (a, b):
            raise ValueError(
                f"Pairs {other} and {(a, b)} of {source} would be stored under the same "
                f"matches.h5 key {names_to_pair(*other)!r} (HLoc's names_to_pair replaces '/' by "
                "'-'), so one would overwrite the other: rename one of the images."
            )


def open_h5(path: Path, mode: str = "r") -> h5py.File:
    """h5py.File with errors that name the file (missing, truncated, corrupted)."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise FileNotFoundError(f"HDF5 file {path} does not exist.")
    try:
        return h5py.File(str(path), mode, libver="latest")
    except OSError as error:
        raise _corrupted(path, "anything", error) from error


def list_h5_names(path: Path) -> list[str]:
    """Names of the groups that hold datasets (image names of a features.h5), sorted."""
    with open_h5(path) as fd:
        return _item_keys(fd)


def _read_group(fd: h5py.File, key: str, what: str, keys=None) -> dict[str, np.ndarray]:
    try:
        if key not in fd or not isinstance(fd[key], h5py.Group):
            raise MissingItemError(f"{what} not found in {fd.filename}.")
        return {k: v[()] for k, v in fd[key].items() if isinstance(v, h5py.Dataset) and (keys is None or k in keys)}
    except MissingItemError:
        raise
    except H5_ERRORS as error:
        raise _corrupted(fd.filename, what, error) from error


def read_features(fd: h5py.File | Path, name: str, keys=None) -> dict[str, np.ndarray]:
    """The datasets of image `name` (all, or those in `keys`; keypoints, descriptors and
    image_size always), checked for consistent shapes; `fd` is an open file or a path."""
    if not isinstance(fd, h5py.File):
        with open_h5(fd) as f:
            return read_features(f, name, keys)
    if keys is not None:
        keys = set(keys) | {"keypoints", "descriptors", "image_size"}
    feats = _read_group(fd, name, f"Image {name!r}", keys)
    where = f"image {name!r} in {fd.filename}"
    for key in ("keypoints", "descriptors", "image_size"):
        if key not in feats:
            raise ValueError(f"No {key!r} for {where}.")
    kpts, desc = feats["keypoints"], feats["descriptors"]
    if kpts.ndim != 2 or kpts.shape[1] != 2:
        raise ValueError(f"keypoints of {where} have shape {kpts.shape}, not (N, 2).")
    if desc.ndim != 2 or desc.shape[1] != len(kpts):
        raise ValueError(f"descriptors of {where} have shape {desc.shape}, not (D, {len(kpts)}).")
    if feats["image_size"].shape != (2,):
        raise ValueError(f"image_size of {where} has shape {feats['image_size'].shape}.")
    return feats


def check_feature_keys(path: Path, names: Iterable[str], keys: Sequence[str], needed_by: str) -> None:
    """Refuse, naming the file, the datasets and a few images, a features file in which an
    image of `names` lacks one of the datasets `keys` (such as the scales and oris of SIFT
    that `needed_by` reads)."""
    lacking: dict[str, list[str]] = {}
    with open_h5(path) as fd:
        for name in names:
            group = fd[name] if name in fd else None
            missing = [k for k in keys if group is None or k not in group]
            for key in missing:
                lacking.setdefault(key, []).append(name)
    if lacking:
        images = sorted({n for v in lacking.values() for n in v})
        raise ValueError(
            f"Feature file {path} has no {', '.join(repr(k) for k in keys if k in lacking)} for "
            f"{len(images)} image(s) (e.g. {', '.join(repr(n) for n in images[:3])}), which {needed_by} needs: "
            "extract SIFT with mgnet_hloc.extract_features (or HLoc's sift / dog conf), which writes them."
        )


def features_for_writing(
    feats: Mapping[str, np.ndarray], as_half: bool = True, uncertainty: float = 1.0
) -> tuple[dict, dict]:
    """(datasets, attrs) of an image as HLoc stores them: float arrays -> float16 where
    as_half, except keypoints (float32) and image_size; keypoint `uncertainty` in pixels."""
    datasets = {}
    for key, value in feats.items():
        value = np.asarray(value)
        if key == "keypoints":
            value = value.astype(np.float32)
        elif as_half and value.dtype in (np.float32, np.float64) and key != "image_size":
            value = value.astype(np.float16)
        datasets[key] = value
    return datasets, {"keypoints": {"uncertainty": float(uncertainty)}}


def find_pair(fd: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    """Key of a pair in matches.h5 and whether it is stored reversed (HLoc's lookup:
    new key, reversed, old "_" key, old reversed)."""
    for key, reverse in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        try:
            if key in fd and isinstance(fd[key], h5py.Group) and "matches0" in fd[key]:
                return key, reverse
        except H5_ERRORS as error:
            raise _corrupted(fd.filename, f"pair ({name0!r}, {name1!r})", error) from error
    raise MissingItemError(
        f"Pair ({name0!r}, {name1!r}) not found in {fd.filename}: was it matched with another pairs file?"
    )


def read_matches(fd: h5py.File | Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) index pairs (image 0, image 1) and (M,) scores of a pair, like HLoc's
    get_matches; a reversed stored pair is flipped."""
    if not isinstance(fd, h5py.File):
        with open_h5(fd) as f:
            return read_matches(f, name0, name1)
    key, reverse = find_pair(fd, name0, name1)
    item = _read_group(fd, key, f"Pair ({name0!r}, {name1!r})")
    matches0 = item["matches0"].astype(np.int64)
    scores0 = item.get("matching_scores0", np.ones(len(matches0), np.float16))
    idx = np.where(matches0 != -1)[0]
    matches = np.stack([idx, matches0[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return np.ascontiguousarray(matches), scores0[idx].astype(np.float32)


def matches_for_writing(matches0, scores0, pair: str = "") -> dict[str, np.ndarray]:
    """matches0 (N0,) -> int16 and matching_scores0 (N0,) -> float16, as HLoc stores them
    (an index above int16's range is an error, not a silent wrap)."""
    matches0 = np.asarray(matches0).reshape(-1)
    scores0 = np.asarray(scores0, dtype=np.float32).reshape(-1)
    if matches0.shape != scores0.shape:
        raise ValueError(f"Pair {pair}: matches0 {matches0.shape} vs scores {scores0.shape}.")
    if len(matches0) and matches0.max() > MAX_INT16:
        raise ValueError(f"Pair {pair}: keypoint index {matches0.max()} does not fit HLoc's int16 matches.")
    return {"matches0": matches0.astype(np.int16), "matching_scores0": scores0.astype(np.float16)}


def _write_group(fd: h5py.File, key: str, datasets: Mapping[str, np.ndarray], attrs=None):
    if key in fd:
        del fd[key]
    grp = fd.create_group(key)
    for k, v in datasets.items():
        grp.create_dataset(k, data=v)
    for dset, dattrs in (attrs or {}).items():
        for k, v in dattrs.items():
            grp[dset].attrs[k] = v


@contextmanager
def exclusive_lock(path: Path):
    """Hold an exclusive fcntl.flock on the file `path`, created for the purpose and removed
    before the lock is released, so no lock file stays behind (one that a killed process
    left is removed by the next holder). A process that opened the file before its holder
    removed it finds, once it holds the lock, that `path` is no longer that file, and tries
    again on the new one."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
        except BaseException:
            os.close(fd)
            raise
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        os.close(fd)  # releases the lock


class H5Appender:
    """Adds items (groups of datasets) to an HLoc-layout HDF5 file, atomically per item.

    `add(key, datasets, attrs)` buffers; every `flush_items` items or `flush_seconds` the
    buffer is written to a part file next to the target; `commit()` (also on leaving the
    `with` block, even after an error) merges all parts into the target by
    atomic_path. Parts left by a killed run are merged on the next open.
    `keys()` are the keys in the target plus those already in parts. With merge=False
    (a worker of mgnet_hloc.distributed) it only writes parts: nothing is merged on opening
    or committing, the process that owns the run merges them.
    """

    def __init__(self, path: Path, flush_items: int = 256, flush_seconds: float = 30.0, merge: bool = True):
        self.path = Path(path)
        self.parts_dir = self.path.with_name(self.path.name + ".parts")
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.flush_items, self.flush_seconds, self.merge = flush_items, flush_seconds, merge
        self.buffer: list[tuple[str, dict, dict]] = []
        self.last_flush = time.monotonic()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if merge and self._parts():
            logger.info(f"Merging {len(self._parts())} part files left in {self.parts_dir}.")
            self.commit()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.commit()

    def _parts(self) -> list[Path]:
        return sorted(self.parts_dir.glob("part-*.h5")) if self.parts_dir.exists() else []

    @contextmanager
    def _locked(self):
        """Exclusive lock of the target among processes; the lock file exists only while
        the lock is held (see `exclusive_lock`)."""
        with exclusive_lock(self.lock_path):
            yield

    def add(self, key: str, datasets: Mapping[str, np.ndarray], attrs: Mapping | None = None):
        self.buffer.append((key, dict(datasets), dict(attrs or {})))
        self.flush_if_due()

    def flush_if_due(self):
        """Flush when flush_items are buffered or flush_seconds have passed since the last."""
        if len(self.buffer) >= self.flush_items or time.monotonic() - self.last_flush > self.flush_seconds:
            self.flush()

    def flush(self):
        """Write the buffered items to a new part file (atomic_path)."""
        self.last_flush = time.monotonic()
        if not self.buffer:
            return
        with self._locked():  # a merge neither removes the folder nor reads a half part
            self.parts_dir.mkdir(exist_ok=True)
            # unique among processes and machines sharing the folder
            part = self.parts_dir / f"part-{time.time_ns():020d}-{os.getpid()}-{uuid.uuid4().hex[:8]}.h5"
            with atomic_path(part) as tmp, h5py.File(str(tmp), "w", libver="latest") as fd:
                for key, datasets, attrs in self.buffer:
                    _write_group(fd, key, datasets, attrs)
        self.buffer = []

    def commit(self):
        """Flush, then merge all part files into the target file (unless merge=False)."""
        self.flush()
        if not self.merge:
            return
        with self._locked():
            self._merge_parts()

    def _merge_parts(self):
        parts = self._parts()
        if not parts:
            return
        if self.path.exists():
            open_h5(self.path).close()  # a broken target is reported, not copied
        with atomic_path(self.path, copy=True) as tmp, h5py.File(str(tmp), "a", libver="latest") as dst:
            for part in parts:
                with open_h5(part) as src:
                    for key in _item_keys(src):
                        if key in dst:
                            del dst[key]
                        parent = key.rpartition("/")[0]
                        src.copy(src[key], dst.require_group(parent) if parent else dst, name=key.rpartition("/")[2])
        for part in parts + list(self.parts_dir.glob("part-*.h5.tmp")):  # tmp: killed flushes
            part.unlink()
        try:
            self.parts_dir.rmdir()
        except OSError:
            pass

    def keys(self) -> set[str]:
        keys = set(key for key, _, _ in self.buffer)
        with self._locked():
            for path in ([self.path] if self.path.exists() else []) + self._parts():
                with open_h5(path) as fd:
                    keys.update(_item_keys(fd))
        return keys


def _item_keys(fd: h5py.File) -> list[str]:
    """Keys of the groups that directly hold datasets (the items)."""
    keys = set()

    def visit(_, obj):
        if isinstance(obj, h5py.Dataset):
            keys.add(obj.parent.name.strip("/"))

    try:
        fd.visititems(visit)
    except H5_ERRORS as error:
        raise _corrupted(fd.filename, "the list of items", error) from error
    return sorted(keys)


def write_features(path: Path, features: Mapping[str, Mapping[str, np.ndarray]], as_half: bool = True):
    """Write {image name: feature dict} into features.h5 (replacing those names)."""
    with H5Appender(path) as out:
        for name, feats in features.items():
            out.add(name, *features_for_writing(feats, as_half))


def write_matches(path: Path, matches: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]]):
    """Write {(name0, name1): (matches0 (N0,), matching_scores0 (N0,))} into matches.h5."""
    with H5Appender(path) as out:
        for (name0, name1), (matches0, scores0) in matches.items():
            pair = names_to_pair(name0, name1)
            out.add(pair, matches_for_writing(matches0, scores0, pair))
