"""Training and evaluation data: synthetic pairs, OANet-layout HDF5 dumps, builders.

Every dataset yields items as dicts of numpy arrays:
  "correspondences" (N, 4) float32: intrinsics-normalized (x0, y0, x1, y1);
  "epipolar_distance" (N,) float32: squared symmetric epipolar distance under the GT
      essential matrix (normalized coordinates; inlier when < INLIER_THRESHOLD);
  "E" (3, 3) float32: GT essential matrix [t]_x R with unit t;
  "R" (3, 3), "t" (3,) float32: GT relative pose, x1 = R x0 + t;
  optionally "K0", "K1" (3, 3) float32 (the intrinsics that normalized the
      correspondences), "ratio", "mutual" (N,) float32 (descriptor distance ratio, mutual
      nearest-neighbour flag), "scales", "oris" (N, 2) float32 (both keypoints' SIFT scales
      and orientations, mgnet_hloc.side_information), "neighbor_consistency" (N,) float32
      (side_information.neighbor_consistency of the whole set), "adalam" (N, 2) float32
      (side_information.adalam_decision on all nearest neighbours), "pixels" (N, 4) (the
      keypoints in pixels), "image_size0", "image_size1" (2,) (w, h) and "name" (str).
`collate_pairs` turns a list of them into a batch with exactly N correspondences per pair.
`with_guessed_intrinsics` re-expresses an item as MGNet sees a pair inside HLoc, where
no intrinsics are passed and the matcher normalizes with geometry.guess_intrinsics.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ...geometry import guess_intrinsics, normalize_keypoints

# OANet / CLNet ground-truth label: squared symmetric epipolar distance in normalized coords.
INLIER_THRESHOLD = 1e-4
# Epipolar distance given to padding entries (pairs with no correspondence at all).
PAD_EPIPOLAR_DISTANCE = 1.0
# Fixed-size arrays that are stacked into batches when every item has them.
STACKED_KEYS = ("E", "R", "t", "K0", "K1")
# Per-correspondence side information, (N,) or (N, 2), that collates like the correspondences.
SIDE_KEYS = ("ratio", "mutual", "scales", "oris", "neighbor_consistency", "adalam")
# What padding entries hold of them where not 0 (a scale of 1: a finite log scale ratio).
SIDE_PADDING = {"scales": 1.0}


def with_guessed_intrinsics(item: dict, size0, size1) -> dict:
    """The item with its correspondences normalized by guess_intrinsics(w, h) of each
    image instead of the true K0, K1 (which it must hold): what mgnet_hloc's matcher
    feeds MGNet when it is not given intrinsics (HLoc's case). "epipolar_distance" (the
    labels) and "R", "t" stay those of the true geometry; "E" becomes the matrix with
    x1'^T E' x0' = 0 in the new coordinates (G1^T K1^-T E K0^-1 G0: a fundamental matrix
    of the guessed cameras, not an essential one); "K0", "K1" become the guesses and
    "intrinsics" is set to "guessed"."""
    K0, K1 = np.asarray(item["K0"], np.float64), np.asarray(item["K1"], np.float64)
    G0, G1 = guess_intrinsics(*size0), guess_intrinsics(*size1)
    if "pixels" in item:  # exact, whatever the camera model
        pixels = np.asarray(item["pixels"], np.float64)
    else:  # pinhole cameras: back through K
        corr = np.asarray(item["correspondences"], np.float64)
        pixels = np.concatenate([corr[:, :2] @ K0[:2, :2].T + K0[:2, 2], corr[:, 2:] @ K1[:2, :2].T + K1[:2, 2]], 1)
    out = dict(item)
    parts = []
    for x, G in ((pixels[:, :2], G0), (pixels[:, 2:], G1)):
        parts.append(normalize_keypoints(x, G))
    out["correspondences"] = np.concatenate(parts, 1).astype(np.float32)
    E = np.asarray(item["E"], np.float64)
    E_new = G1.T @ np.linalg.inv(K1).T @ E @ np.linalg.inv(K0) @ G0
    out["E"] = (E_new / np.linalg.norm(E_new) * np.linalg.norm(E)).astype(np.float32)
    out["K0"], out["K1"] = G0.astype(np.float32), G1.astype(np.float32)
    out["intrinsics"] = "guessed"
    return out


PADDINGS = ("repeat", "zeros")  # how collate_pairs fills pairs with fewer correspondences


def check_padding(padding: str) -> str:
    """padding, or ValueError when it is not one of PADDINGS."""
    if padding not in PADDINGS:
        raise ValueError(f"padding must be one of {PADDINGS}, got {padding!r}")
    return padding


def subsample_indices(
    num_available: int, num_wanted: int, generator: Optional[torch.Generator] = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of exactly `num_wanted` entries out of `num_available`: a random subset when
    there are enough, else all of them plus random repeats, shuffled (empty when none are
    available); and a bool flag per index, False for the repeats."""
    if num_available == 0:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.bool)
    if num_available >= num_wanted:
        return torch.randperm(num_available, generator=generator)[:num_wanted], torch.ones(num_wanted, dtype=torch.bool)
    extra = torch.randint(num_available, (num_wanted - num_available,), generator=generator)
    order = torch.randperm(num_wanted, generator=generator)
    first = torch.cat([torch.ones(num_available, dtype=torch.bool), torch.zeros(len(extra), dtype=torch.bool)])
    return torch.cat([torch.arange(num_available), extra])[order], first[order]


def collate_pairs(
    items: list[dict],
    num_correspondences: Optional[int] = None,
    generator: Optional[torch.Generator] = None,
    padding: str = "repeat",
) -> dict:
    """Batch items with exactly `num_correspondences` correspondences each (default: the
    largest count in the batch). Pairs with more are randomly subsampled. Pairs with fewer
    get random repeats of their own correspondences (padding "repeat"), or zeros (padding
    "zeros": the batch then has min(num_correspondences, largest count) entries per pair,
    and the network is to be given "mask" so that it ignores the padding); a pair with none
    is padded with zeros (epipolar distance PAD_EPIPOLAR_DISTANCE, i.e. outliers). "mask"
    is True once for each correspondence of a pair and False for repeats and padding, so
    that losses and metrics over the mask count every correspondence once.

    Returns torch tensors "correspondences" (B, N, 4), "epipolar_distance" (B, N),
    "mask" (B, N) bool, the SIDE_KEYS (B, N) or (B, N, 2), "true_correspondences" (B, N, 4) and
    STACKED_KEYS every item has, and "name" (list) when present.
    """
    if not items:
        raise ValueError("collate_pairs got an empty list of items")
    check_padding(padding)
    largest = max(len(item["correspondences"]) for item in items)
    n = largest if num_correspondences is None else num_correspondences
    if padding == "zeros":
        n = min(n, largest)
    corr = torch.zeros(len(items), n, 4)
    dist = torch.full((len(items), n), PAD_EPIPOLAR_DISTANCE)
    mask = torch.zeros(len(items), n, dtype=torch.bool)
    side_keys = [key for key in SIDE_KEYS if all(key in item for item in items)]
    if all("true_correspondences" in item for item in items):  # validation with guessed K
        side_keys.append("true_correspondences")
    # each key's values per correspondence: () or (c,), as in the first item
    widths = {key: np.asarray(items[0][key]).shape[1:] for key in side_keys}
    side = {key: torch.full((len(items), n, *widths[key]), SIDE_PADDING.get(key, 0.0)) for key in side_keys}
    for b, item in enumerate(items):
        c = torch.as_tensor(np.asarray(item["correspondences"], np.float32)).reshape(-1, 4)
        d = torch.as_tensor(np.asarray(item["epipolar_distance"], np.float32)).reshape(-1)
        if len(c) != len(d):
            raise ValueError(f"item {item.get('name', b)}: {len(c)} correspondences but {len(d)} distances")
        if padding == "zeros" and len(c) <= n:
            idx, first = torch.arange(len(c)), torch.ones(len(c), dtype=torch.bool)
        else:
            idx, first = subsample_indices(len(c), n, generator)
        corr[b, : len(idx)] = c[idx]
        dist[b, : len(idx)] = d[idx]
        mask[b, : len(idx)] = first
        for key in side_keys:
            values = torch.as_tensor(np.asarray(item[key], np.float32))
            side[key][b, : len(idx)] = values.reshape(len(c), *widths[key])[idx]
    batch = {"correspondences": corr, "epipolar_distance": dist, "mask": mask, **side}
    for key in STACKED_KEYS:
        if all(key in item for item in items):
            batch[key] = torch.stack([torch.as_tensor(np.asarray(item[key], np.float32)) for item in items])
    if any("name" in item for item in items):
        batch["name"] = [item.get("name", "") for item in items]
    return batch


class PairCollator:
    """A picklable collate_fn for DataLoader: `collate_pairs` with a fixed N
    (random subsampling uses torch's RNG, seeded per worker by the DataLoader)."""

    def __init__(self, num_correspondences: Optional[int] = 2000, padding: str = "repeat"):
        self.num_correspondences, self.padding = num_correspondences, padding

    def __call__(self, items: list[dict]) -> dict:
        return collate_pairs(items, self.num_correspondences, padding=self.padding)
