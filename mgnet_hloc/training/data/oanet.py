"""Correspondence sets in OANet's HDF5 layout (zjhthu/OANet dump_match; the YFCC100M and
SUN3D dumps that OANet, CLNet and U-Match train on), read and written.

Layout: one group per quantity, one float32 dataset per pair named "0", "1", ...:
  xs (1, N, 4)   normalized (x0, y0, x1, y1): (pixel - c) / f, pixel centers at integers;
  ys (N, 1)      squared symmetric epipolar distance under E = [t]_x R with unit t, in
                 normalized coordinates: exactly our "epipolar_distance" (OANet's
                 get_episym; inlier label ys < 1e-4);
  Rs (3, 3), ts (3, 1)   relative pose x1 = R x0 + t, t unit-norm;
  ratios (N,)    nearest / second-nearest descriptor distance (Lowe's ratio);
  mutuals (N,)   1 where the match is a mutual nearest neighbour;
  cx1s, cy1s, cx2s, cy2s (1,), f1s, f2s (1, 2) = (fx, fy)   intrinsics of both images.
OANet's xs hold one match per keypoint of image 0 (plain nearest neighbour), with the
ratio and mutual flags beside it. Files written here add groups that OANet's reader
ignores: "names" (one string per pair), "size1s", "size2s" ((1, 2) image width, height),
"pixels" ((N, 4) the matched keypoints in pixels, which re-normalize exactly with other
intrinsics even for cameras with distortion) and "scales", "oris" ((N, 2) the matched
keypoints' SIFT scales in pixels and orientations in degrees, image 0's then image 1's:
the side inputs log_scale_ratio and orientation_difference, mgnet_hloc.side_information).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import time

import h5py
import numpy as np
import torch

from ...atomic import atomic_path
from ...geometry import essential_from_pose
from ...model import SUPERSET_RATIO
from ...io import open_h5
from ...side_information import adalam_decision, neighbor_consistency
from . import with_guessed_intrinsics

REQUIRED_GROUPS = ("xs", "ys", "Rs", "ts")
INTRINSICS_GROUPS = ("cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")
SIDE_GROUPS = ("ratios", "mutuals")
SIZE_GROUPS = ("size1s", "size2s")
KEYPOINT_GROUPS = ("scales", "oris")  # (N, 2) per pair, read as items' "scales", "oris"
WRITE_ORDER = ("ys", "Rs", "ts") + SIDE_GROUPS + INTRINSICS_GROUPS + SIZE_GROUPS + ("pixels",) + KEYPOINT_GROUPS
WRITE_ORDER += ("names", "xs")
# The groups that each item key (mgnet_hloc.training.data's per-correspondence inputs) is read or computed from.
ITEM_GROUPS = {
    "ratio": ("ratios",),
    "mutual": ("mutuals",),
    "scales": ("scales",),
    "oris": ("oris",),
    "neighbor_consistency": ("pixels", "scales", "oris"),
    "adalam": ("pixels", "ratios", "mutuals", "scales", "oris", *SIZE_GROUPS),
}

confs = {
    # The paper's / OANet's training input: every nearest-neighbour match.
    "all": {
        "mutual_only": False,
        "adalam_accepted": False,
        "ratio_superset": None,
        "ratio_threshold": None,
        "guessed_intrinsics_probability": 0.0,
        "neighbor_consistency": False,
        "adalam": False,
    },
    # What mgnet_hloc's matcher feeds MGNet at inference (mutual nearest neighbours).
    "mutual": {
        "mutual_only": True,
        "adalam_accepted": False,
        "ratio_superset": None,
        "ratio_threshold": None,
        "guessed_intrinsics_probability": 0.0,
        "neighbor_consistency": False,
        "adalam": False,
    },
    # Mutual nearest neighbours and the other nearest neighbours that AdaLAM accepts (the
    # matcher's input for weights with input_matches "mutual+adalam").
    "mutual+adalam": {
        "mutual_only": True,
        "adalam_accepted": True,
        "ratio_superset": None,
        "ratio_threshold": None,
        "guessed_intrinsics_probability": 0.0,
        "neighbor_consistency": False,
        "adalam": False,
    },
    # Mutual nearest neighbours and the other nearest neighbours whose ratio is at most
    # model.SUPERSET_RATIO (the matcher's input for weights with input_matches "mutual+ratio").
    "mutual+ratio": {
        "mutual_only": True,
        "adalam_accepted": False,
        "ratio_superset": SUPERSET_RATIO,
        "ratio_threshold": None,
        "guessed_intrinsics_probability": 0.0,
        "neighbor_consistency": False,
        "adalam": False,
    },
}
# guessed_intrinsics_probability: the share of items re-normalized with
# geometry.guess_intrinsics instead of the file's intrinsics (drawn with torch's RNG, which
# DataLoader seeds per worker; see mgnet_hloc.training.data.with_guessed_intrinsics). Image sizes
# come from size1s / size2s, else are estimated as 2 c + 1 from the principal point.
# neighbor_consistency: items also hold side_information.neighbor_consistency of the whole
# set (for networks that read it; it costs a kNN over the set's keypoints per item).
# adalam: items also hold side_information.adalam_decision, run on all the file's nearest
# neighbours before any is dropped, as the matcher runs it on all keypoints of image 0 (it
# costs AdaLAM's filter per item, about 0.3 s on one core for 4,096 matches).
# ratio_superset: mutual_only also keeps the nearest neighbours whose ratio is at most this.
# adalam_accepted: mutual_only also keeps the nearest neighbours that AdaLAM accepts (its
# decision computed as for adalam, whether or not the items hold it).


def _intrinsics(f: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    f = np.asarray(f, np.float64).reshape(-1)
    fx, fy = (f[0], f[1]) if len(f) > 1 else (f[0], f[0])
    return np.array([[fx, 0, float(np.ravel(cx)[0])], [0, fy, float(np.ravel(cy)[0])], [0, 0, 1]])


class OANetDataset(torch.utils.data.Dataset):
    """Items (see mgnet_hloc.training.data) from an OANet-layout HDF5 file: our own builders'
    output or the community's YFCC100M / SUN3D dumps. The file is opened lazily in each
    DataLoader worker."""

    def __init__(self, path: Path, conf: Optional[dict] = None):
        self.path = Path(path)
        self.conf = {**confs["all"], **(conf or {})}
        if not self.path.exists():
            raise FileNotFoundError(f"OANet-layout correspondence file not found: {self.path}")
        with open_h5(self.path) as f:
            missing = [g for g in REQUIRED_GROUPS if g not in f]
            if missing:
                raise ValueError(f"{self.path} is not in OANet's layout: no group(s) {missing}")
            self.length = len(f["xs"])
            if self.conf["mutual_only"] and "mutuals" not in f:
                raise ValueError(f"{self.path} has no 'mutuals' group, needed by mutual_only")
            missing = [g for g in ITEM_GROUPS["adalam"] if g not in f]
            if self.conf["adalam_accepted"] and missing:
                raise ValueError(
                    f"{self.path} has no group(s) {missing}, needed for AdaLAM's decision (adalam_accepted)"
                )
            for option in ("ratio_threshold", "ratio_superset"):
                if self.conf[option] is not None and "ratios" not in f:
                    raise ValueError(f"{self.path} has no 'ratios' group, needed by {option}")
            if not 0.0 <= self.conf["guessed_intrinsics_probability"] <= 1.0:
                raise ValueError(
                    "guessed_intrinsics_probability must be in [0, 1], got "
                    f"{self.conf['guessed_intrinsics_probability']}"
                )
            if self.conf["guessed_intrinsics_probability"] > 0 and not all(g in f for g in INTRINSICS_GROUPS):
                raise ValueError(f"{self.path} has no intrinsics ({INTRINSICS_GROUPS}), needed to guess them")
            # the per-correspondence inputs that every item holds (mgnet_hloc.training.data.SIDE_KEYS)
            self.side_keys = {
                key for key, groups in ITEM_GROUPS.items() if all(g in f and len(f[g]) == self.length for g in groups)
            }
        self._file, self._pid = None, None

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.length:
            raise IndexError(f"pair {index} out of range for {self.path} ({self.length} pairs)")
        if self._file is None or self._pid != os.getpid():  # one handle per (forked) worker
            self._file, self._pid = open_h5(self.path), os.getpid()
        f, key = self._file, str(index)
        try:
            xs = np.asarray(f["xs"][key], np.float32).reshape(-1, 4)
            ys = np.asarray(f["ys"][key], np.float32)
            ys = ys.reshape(len(xs), -1)[:, 0] if ys.size else ys.reshape(0)
            R = np.asarray(f["Rs"][key], np.float64).reshape(3, 3)
            t = np.asarray(f["ts"][key], np.float64).reshape(3)
            # the per-match groups of the whole set, before any match is dropped
            full = {side: np.asarray(f[side][key]).reshape(-1) for side in SIDE_GROUPS if side in f}
            if "pixels" in f:
                full["pixels"] = np.asarray(f["pixels"][key], np.float32).reshape(-1, 4)
            for group in KEYPOINT_GROUPS:  # pairs written without them have none
                if group in f and key in f[group]:
                    full[group] = np.asarray(f[group][key], np.float32).reshape(-1, 2)
            needs_adalam = self.conf["adalam"] or self.conf["adalam_accepted"]
            adalam = self._adalam(full, f, key) if needs_adalam else None
            if self.conf["adalam_accepted"] and adalam is None:
                raise KeyError("its pixels, ratios, mutuals, scales, oris or image sizes, for AdaLAM's decision")
            keep = np.ones(len(xs), bool)
            if self.conf["mutual_only"]:
                keep &= full["mutuals"].astype(bool)
                if self.conf["adalam_accepted"]:
                    keep |= adalam[:, 0] > 0
                if self.conf["ratio_superset"] is not None:
                    keep |= full["ratios"] <= self.conf["ratio_superset"]
            if self.conf["ratio_threshold"] is not None:
                keep &= full["ratios"] < self.conf["ratio_threshold"]
            item = {
                "correspondences": xs[keep],
                "epipolar_distance": ys[keep],
                "E": essential_from_pose(R, t).astype(np.float32),
                "R": R.astype(np.float32),
                "t": (t / max(np.linalg.norm(t), 1e-12)).astype(np.float32),
            }
            if all(g in f for g in INTRINSICS_GROUPS):
                item["K0"] = _intrinsics(f["f1s"][key], f["cx1s"][key], f["cy1s"][key]).astype(np.float32)
                item["K1"] = _intrinsics(f["f2s"][key], f["cx2s"][key], f["cy2s"][key]).astype(np.float32)
            for group, values in full.items():  # ratios -> "ratio", mutuals -> "mutual"
                item[group[:-1] if group in SIDE_GROUPS else group] = values.astype(np.float32)[keep]
            if self.conf["neighbor_consistency"] and all(k in item for k in ITEM_GROUPS["neighbor_consistency"]):
                # on the whole set, as at inference
                item["neighbor_consistency"] = neighbor_consistency(
                    *(torch.from_numpy(item[k]) for k in ITEM_GROUPS["neighbor_consistency"])
                ).numpy()
            if self.conf["adalam"] and adalam is not None:
                item["adalam"] = adalam[keep]
            item["name"] = f["names"][key].asstr()[()] if "names" in f else f"{self.path.stem}/{index}"
            item["intrinsics"] = "true"
            if "K0" in item:  # (w, h) of both images: stored, else estimated as 2 c + 1
                for i, (group, K) in enumerate(zip(SIZE_GROUPS, (item["K0"], item["K1"]))):
                    stored = group in f and key in f[group]
                    size = f[group][key] if stored else 2 * np.asarray(K, np.float64)[:2, 2] + 1
                    item[f"image_size{i}"] = np.asarray(size, np.float64).reshape(2)
            if torch.rand(()).item() < self.conf["guessed_intrinsics_probability"]:
                item = with_guessed_intrinsics(item, item["image_size0"], item["image_size1"])
        except KeyError as error:
            raise KeyError(f"{self.path}: pair {index} is incomplete ({error})") from None
        return item

    def _adalam(self, full: dict, f, key: str) -> np.ndarray | None:
        """(N, 2) adalam_decision of all of pair `key`'s nearest-neighbour matches, from their
        per-match groups `full` (pixels, ratios, mutuals, scales, oris) and the image sizes
        (None where the file lacks any of them)."""
        sizes_stored = all(g in f and key in f[g] for g in SIZE_GROUPS)
        if not sizes_stored or not all(g in full for g in ITEM_GROUPS["adalam"] if g not in SIZE_GROUPS):
            return None
        pixels, scales, oris = (torch.from_numpy(full[g]) for g in ("pixels", "scales", "oris"))
        sizes = [np.asarray(f[g][key], np.float64).reshape(-1)[:2].tolist() for g in SIZE_GROUPS]
        # the matches are one per keypoint of image 0: image 1's keypoints are given per match
        decision = adalam_decision(
            pixels[:, :2],
            pixels[:, 2:],
            torch.arange(len(pixels)),
            torch.from_numpy(full["ratios"].astype(np.float32)),
            torch.from_numpy(full["mutuals"] > 0),
            scales[:, 0],
            scales[:, 1],
            oris[:, 0],
            oris[:, 1],
            *sizes,
        )
        return decision.numpy()

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_file"] = None  # h5py handles do not cross process boundaries
        return state

    def __del__(self):
        if getattr(self, "_file", None) is not None and self._pid == os.getpid():
            self._file.close()


class OANetWriter:
    """Appends pairs to an OANet-layout HDF5 file without ever leaving it broken.

    `write` buffers a pair; every `flush_items` pairs or `flush_seconds` (and on close,
    even after an error) the buffer is committed: the file is copied to a temporary name,
    the pairs appended, and the copy os.replace'd over the file. A pair is thus in the
    file fully or not at all, and a killed build loses at most the uncommitted buffer;
    it resumes by skipping the `names` already written.

    with OANetWriter(path) as w:
        if name not in w.names: w.write(name, corr, dist, R, t, K0, K1, ratios, mutuals)
    """

    def __init__(self, path: Path, flush_items: int = 32, flush_seconds: float = 60.0):
        self.path = Path(path)
        self.flush_items, self.flush_seconds = flush_items, flush_seconds
        self.buffer: list[tuple[str, dict]] = []
        self.last_commit = time.monotonic()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.names: set[str] = set()
        self.length = 0
        if self.path.exists():
            with open_h5(self.path) as f:
                if "xs" not in f:
                    raise ValueError(f"{self.path} exists but is not in OANet's layout (no 'xs')")
                self.length = len(f["xs"])
                if set(f["xs"].keys()) != {str(i) for i in range(self.length)}:
                    raise ValueError(f"{self.path}: pair indices in 'xs' are not 0..{self.length - 1}")
                if "names" in f:
                    self.names = {f["names"][k].asstr()[()] for k in f["names"].keys()}

    def write(
        self,
        name: str,
        correspondences: np.ndarray,
        epipolar_distance: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        K0: np.ndarray,
        K1: np.ndarray,
        ratios: Optional[np.ndarray] = None,
        mutuals: Optional[np.ndarray] = None,
        size0=None,
        size1=None,
        pixels: Optional[np.ndarray] = None,
        scales: Optional[np.ndarray] = None,
        oris: Optional[np.ndarray] = None,
    ):
        """Add one pair (t of any norm; stored unit-norm; image sizes (w, h), the keypoints
        in pixels (N, 4) and their scales and orientations (N, 2) optional)."""
        if name in self.names:
            raise ValueError(f"{self.path}: pair {name!r} is already written")
        corr = np.asarray(correspondences, np.float32).reshape(-1, 4)
        n = len(corr)
        dist = np.asarray(epipolar_distance, np.float32).reshape(-1)
        ratios = np.zeros(n) if ratios is None else np.asarray(ratios).reshape(-1)
        mutuals = np.ones(n) if mutuals is None else np.asarray(mutuals).reshape(-1)
        for what, array in (("epipolar distances", dist), ("ratios", ratios), ("mutual flags", mutuals)):
            if len(array) != n:
                raise ValueError(f"pair {name!r}: {n} correspondences but {len(array)} {what}")
        t = np.asarray(t, np.float64).reshape(3)
        if np.linalg.norm(t) < 1e-12:
            raise ValueError(f"pair {name!r}: zero baseline, no essential matrix")
        K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
        values = {
            "ys": dist.reshape(n, 1),
            "Rs": np.asarray(R, np.float64).reshape(3, 3),
            "ts": (t / np.linalg.norm(t)).reshape(3, 1),
            "ratios": ratios,
            "mutuals": mutuals,
            "cx1s": K0[0, 2:3],
            "cy1s": K0[1, 2:3],
            "f1s": np.array([[K0[0, 0], K0[1, 1]]]),
            "cx2s": K1[0, 2:3],
            "cy2s": K1[1, 2:3],
            "f2s": np.array([[K1[0, 0], K1[1, 1]]]),
            "xs": corr.reshape(1, n, 4),
        }
        for group, array, width in (("pixels", pixels, 4), ("scales", scales, 2), ("oris", oris, 2)):
            if array is not None:
                values[group] = np.asarray(array, np.float32).reshape(-1, width)
                if len(values[group]) != n:
                    raise ValueError(f"pair {name!r}: {n} correspondences but {len(values[group])} {group} rows")
        for group, size in zip(SIZE_GROUPS, (size0, size1)):
            if size is not None:
                values[group] = np.asarray(size, np.float64).reshape(1, 2)
        self.buffer.append((name, {k: np.asarray(v, np.float32) for k, v in values.items()}))
        self.names.add(name)
        if len(self.buffer) >= self.flush_items or time.monotonic() - self.last_commit > self.flush_seconds:
            self.commit()

    def commit(self):
        """Append the buffered pairs to the file (atomic_path: copy, append, replace)."""
        self.last_commit = time.monotonic()
        if not self.buffer:
            return
        with atomic_path(self.path, copy=True) as tmp, h5py.File(tmp, "a") as f:
            for offset, (name, values) in enumerate(self.buffer):
                key = str(self.length + offset)
                for group in WRITE_ORDER:
                    if group == "names":
                        f.require_group(group).create_dataset(key, data=name, dtype=h5py.string_dtype())
                    elif group in values:
                        f.require_group(group).create_dataset(key, data=values[group])
        self.length += len(self.buffer)
        self.buffer = []

    def close(self):
        self.commit()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
