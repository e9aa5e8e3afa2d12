"""Unlimited synthetic training pairs: random scenes, camera pairs, noisy keypoints and
outliers that look like nearest-neighbour mistakes.

A scene is a few planes plus points spread in a box, seen by camera 0 (the world frame)
and camera 1 (rotated by up to `max_rotation_deg`, looking at the scene). Inliers are
projections of scene points seen by both cameras, with Gaussian keypoint noise. Outliers
mimic what SIFT + nearest neighbours get wrong:
  - "uniform": a keypoint of image 0 matched to a random location / keypoint of image 1;
  - "nearby": matched to another scene point close by in image 1 (a similar-looking
    region next to the true one);
  - "repeated": matched to the projection of a point shifted by a period vector of its
    plane (windows, tiles: a coherent group of wrong matches, one period per plane);
  - "offset": its true location shifted by a few to tens of pixels.
Labels come from the geometry (epipolar distance under the GT essential matrix), so an
outlier that happens to fall on its epipolar line is labelled an inlier, as in real data.
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import numpy as np
import torch

from . import INLIER_THRESHOLD, with_guessed_intrinsics
from ...geometry import essential_from_pose, normalize_keypoints, symmetric_epipolar_distance_np
from ...poses import rotation_angle_deg

OUTLIER_KINDS = ("uniform", "nearby", "repeated", "offset")

confs = {
    "default": {
        "image_long_side": (1000, 1600),  # pixels, uniform
        "aspect_ratios": (4 / 3, 3 / 2, 16 / 9, 1.0),
        "portrait_probability": 0.2,
        "focal_factor": (0.7, 1.5),  # focal = factor * long side
        "principal_point_jitter": 0.03,  # fraction of the image size
        "max_rotation_deg": 60.0,
        "baseline": (0.05, 0.8),  # fraction of the scene depth
        "num_planes": (0, 4),  # inclusive range
        "box_fraction": (0.1, 0.6),  # share of points off the planes
        "keypoint_noise_px": (0.5, 1.5),  # Gaussian sigma per pair, uniform
        "inlier_ratio": (0.05, 0.6),  # share of true matches, uniform
        "outlier_mix_concentration": 1.0,  # Dirichlet over OUTLIER_KINDS
        "nearby_offset_px": (20.0, 250.0),  # log-uniform
        "offset_px": (10.0, 80.0),  # log-uniform
        "repeated_period": (0.03, 0.25),  # fraction of the scene depth
        # Share of pairs normalized with geometry.guess_intrinsics instead of the true K
        # (MGNet's input inside HLoc, which passes no intrinsics); see with_guessed_intrinsics.
        "guessed_intrinsics_probability": 0.0,
    },
}


def _uniform(rng: np.random.Generator, bounds) -> float:
    return float(rng.uniform(*bounds))


def _log_uniform(rng: np.random.Generator, bounds, size=None):
    return np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]), size))


def _random_camera(rng: np.random.Generator, conf: dict) -> tuple[np.ndarray, tuple[int, int]]:
    """A pinhole K and image size (w, h) with a random aspect, size and focal length."""
    long_side = int(rng.integers(conf["image_long_side"][0], conf["image_long_side"][1] + 1))
    short_side = int(round(long_side / conf["aspect_ratios"][rng.integers(len(conf["aspect_ratios"]))]))
    w, h = long_side, short_side
    if rng.random() < conf["portrait_probability"]:
        w, h = h, w
    f = _uniform(rng, conf["focal_factor"]) * long_side
    jitter = conf["principal_point_jitter"]
    cx = w / 2 - 0.5 + rng.uniform(-jitter, jitter) * w
    cy = h / 2 - 0.5 + rng.uniform(-jitter, jitter) * h
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]), (w, h)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _look_at(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation of a camera at `center` looking at `target`, with image
    'down' close to the world +y axis (camera 0's) and then rolled by `roll` radians."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return _axis_angle(np.array([0.0, 0.0, 1.0]), roll) @ R


def _project(X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """Pixel projections (N, 2) and depths (N,) of world points X (N, 3)."""
    Xc = X @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    return uv, z


def _inside(uv: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)


def _scene_points(rng, K0, size0, depth, center, num_points, conf):
    """World points (N, 3) seen by camera 0, their plane index (-1: box) and, per plane,
    an in-plane period vector for repeated structure (last row: the box's)."""
    num_planes = int(rng.integers(conf["num_planes"][0], conf["num_planes"][1] + 1))
    box_fraction = 1.0 if num_planes == 0 else _uniform(rng, conf["box_fraction"])
    view = center / np.linalg.norm(center)
    points, plane_ids = [], []
    periods = []
    # Box: rays through random pixels, log-uniform depth around the scene depth.
    n_box = int(round(num_points * box_fraction))
    pix = rng.uniform([0, 0], [size0[0] - 1, size0[1] - 1], (n_box, 2))
    rays = np.concatenate([normalize_keypoints(pix, K0), np.ones((n_box, 1))], 1)
    points.append(rays * _log_uniform(rng, (0.5 * depth, 2.0 * depth), n_box)[:, None])
    plane_ids.append(np.full(n_box, -1))
    n_left = num_points - n_box
    for j in range(num_planes):
        normal = -view + 0.7 * rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        anchor = center + 0.3 * depth * rng.normal(size=3)
        direction = np.cross(normal, rng.normal(size=3))
        periods.append(direction / np.linalg.norm(direction) * _uniform(rng, conf["repeated_period"]) * depth)
        n_plane = n_left // (num_planes - j)
        n_left -= n_plane
        pix = rng.uniform([0, 0], [size0[0] - 1, size0[1] - 1], (4 * n_plane + 16, 2))
        rays = np.concatenate([normalize_keypoints(pix, K0), np.ones((len(pix), 1))], 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (normal @ anchor) / (rays @ normal)
        ok = np.isfinite(lam) & (lam > 0.2 * depth) & (lam < 5.0 * depth)
        X = (rays[ok] * lam[ok, None])[:n_plane]
        points.append(X)
        plane_ids.append(np.full(len(X), j))
    direction = rng.normal(size=3)
    periods.append(direction / np.linalg.norm(direction) * _uniform(rng, conf["repeated_period"]) * depth)
    return np.concatenate(points), np.concatenate(plane_ids), np.stack(periods)


def _relative_camera(rng, K0, size0, conf):
    """Scene depth, scene center and camera 1's world-to-camera pose (R, t)."""
    depth = float(_log_uniform(rng, (2.0, 20.0)))
    pix = np.array([size0[0] / 2, size0[1] / 2]) * (1 + rng.uniform(-0.2, 0.2, 2))
    center = np.append(normalize_keypoints(pix, K0)[0], 1.0) * depth
    for _ in range(100):
        direction = rng.normal(size=3) * np.array([1.0, 0.6, 0.5])
        C1 = direction / np.linalg.norm(direction) * _uniform(rng, conf["baseline"]) * depth
        target = center + 0.15 * depth * rng.normal(size=3)
        roll = np.radians(rng.normal(0, 15))
        R1 = _look_at(C1, target, roll)
        if rotation_angle_deg(R1, np.eye(3)) <= conf["max_rotation_deg"]:
            return depth, center, R1, -R1 @ C1
    raise RuntimeError("could not draw a camera pair within max_rotation_deg")


def _outlier_targets(rng, kind, X, plane_ids, periods, uv1_true, size1, vis_uv1, R1, t1, K1, conf):
    """Pixel locations in image 1 of wrong matches of the given kind for points X."""
    n = len(X)
    if kind == "uniform":
        uv = rng.uniform([0, 0], [size1[0] - 1, size1[1] - 1], (n, 2))
        use_keypoint = rng.random(n) < 0.5
        uv[use_keypoint] = vis_uv1[rng.integers(len(vis_uv1), size=int(use_keypoint.sum()))]
        return uv
    if kind == "nearby":
        angle = rng.uniform(0, 2 * np.pi, n)
        radius = _log_uniform(rng, conf["nearby_offset_px"], n)
        guess = uv1_true + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
        pool = vis_uv1[rng.choice(len(vis_uv1), min(len(vis_uv1), 2000), replace=False)]
        d2 = ((guess[:, None, :] - pool[None]) ** 2).sum(-1)
        d2[d2 < 1.0] = np.inf  # not the true point itself
        return pool[np.argmin(d2, 1)]
    if kind == "repeated":
        shift = rng.choice([-2, -1, 1, 2], n)[:, None] * periods[plane_ids]
        uv, _ = _project(X + shift, R1, t1, K1)
        return uv
    if kind == "offset":
        angle = rng.uniform(0, 2 * np.pi, n)
        radius = _log_uniform(rng, conf["offset_px"], n)
        return uv1_true + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    raise ValueError(f"unknown outlier kind {kind!r}; expected one of {OUTLIER_KINDS}")


def _noisy_correspondences(rng, sigma: float, K0, K1, size0, size1, kp0: np.ndarray, kp1: np.ndarray) -> np.ndarray:
    """(M, 4) normalized correspondences of keypoints moved by Gaussian noise of `sigma`
    pixels (kept inside the images)."""
    kp0 = np.clip(kp0 + rng.normal(0, sigma, kp0.shape), 0, np.array(size0) - 1)
    kp1 = np.clip(kp1 + rng.normal(0, sigma, kp1.shape), 0, np.array(size1) - 1)
    corr = np.concatenate([normalize_keypoints(kp0, K0), normalize_keypoints(kp1, K1)], 1)
    return corr.astype(np.float32)


def _true_match_count(rng, conf: dict, wrong: np.ndarray, E: np.ndarray, most: int) -> int:
    """How many true matches (at most `most`) beside the N wrong ones make the labelled
    inlier ratio hit a draw from conf["inlier_ratio"]: some wrong matches fall on their
    epipolar line (labelled inliers, as in real data)."""
    N = len(wrong)
    target_ratio = _uniform(rng, conf["inlier_ratio"])
    accidental = float(np.mean(symmetric_epipolar_distance_np(wrong[:, :2], wrong[:, 2:], E) < INLIER_THRESHOLD))
    n_in = int(round(N * max(target_ratio - accidental, 0.0) / max(1.0 - accidental, 1e-6)))
    return min(n_in, most)


def sample_pair(rng: np.random.Generator, num_correspondences: int = 2000, conf: Optional[dict] = None) -> dict:
    """One random pair with exactly `num_correspondences` correspondences (see
    mgnet_hloc.training.data for the item layout; extra keys: "K0", "K1", "image_size0/1",
    "intrinsics" ("true", or "guessed" for the share conf["guessed_intrinsics_probability"]
    normalized as mgnet_hloc.training.data.with_guessed_intrinsics does) and "outlier_kind" (N,) int8:
    -1 for true matches, else the index in OUTLIER_KINDS of the kind of wrong match, which
    the label may still call an inlier when it falls on its epipolar line). t is unit-norm.
    The labelled inlier ratio is drawn from conf["inlier_ratio"] (it ends higher only when
    the accidental inliers among the wrong matches already exceed the draw)."""
    conf = {**confs["default"], **(conf or {})}
    N = int(num_correspondences)
    if N < 1:
        raise ValueError(f"num_correspondences must be at least 1, got {num_correspondences}")
    for _ in range(20):
        K0, size0 = _random_camera(rng, conf)
        K1, size1 = _random_camera(rng, conf)
        depth, center, R1, t1 = _relative_camera(rng, K0, size0, conf)
        X, plane_ids, periods = _scene_points(rng, K0, size0, depth, center, max(4 * N, 2000), conf)
        uv0, _ = _project(X, np.eye(3), np.zeros(3), K0)
        uv1, z1 = _project(X, R1, t1, K1)
        visible = (z1 > 0.05 * depth) & _inside(uv1, size1)
        if visible.sum() >= max(0.15 * len(X), 50):
            break
    else:
        raise RuntimeError("could not draw a pair whose views overlap enough")

    t_unit = t1 / np.linalg.norm(t1)
    E = essential_from_pose(R1, t_unit)
    noisy_correspondences = partial(
        _noisy_correspondences, rng, _uniform(rng, conf["keypoint_noise_px"]), K0, K1, size0, size1
    )

    # A pool of N wrong matches, mixed over the kinds by a random Dirichlet draw.
    vis_idx = np.flatnonzero(visible)
    vis_uv1 = uv1[vis_idx]
    mix = rng.dirichlet(np.full(len(OUTLIER_KINDS), conf["outlier_mix_concentration"]))
    out_corr, out_kind = [], []
    for k, (kind, count) in enumerate(zip(OUTLIER_KINDS, rng.multinomial(N, mix))):
        if count == 0:
            continue
        # Wrong matches of points not seen in image 1 exist only for the "uniform" kind.
        src = rng.choice(np.arange(len(X)) if kind == "uniform" else vis_idx, count)
        target = _outlier_targets(
            rng, kind, X[src], plane_ids[src], periods, uv1[src], size1, vis_uv1, R1, t1, K1, conf
        )
        lost = ~(np.isfinite(target).all(1) & _inside(target, size1))
        target[lost] = rng.uniform([0, 0], [size1[0] - 1, size1[1] - 1], (int(lost.sum()), 2))
        out_corr.append(noisy_correspondences(uv0[src], target))
        out_kind.append(np.full(count, k, np.int8))
    out_order = rng.permutation(N)
    out_corr = np.concatenate(out_corr)[out_order]
    out_kind = np.concatenate(out_kind)[out_order]

    n_in = _true_match_count(rng, conf, out_corr, E, min(len(vis_idx), N))
    in_idx = rng.choice(vis_idx, n_in, replace=False)
    corr = np.concatenate([noisy_correspondences(uv0[in_idx], uv1[in_idx]), out_corr[: N - n_in]])
    kinds = np.concatenate([np.full(n_in, -1, np.int8), out_kind[: N - n_in]])
    order = rng.permutation(N)
    corr, kinds = corr[order], kinds[order]
    dist = symmetric_epipolar_distance_np(corr[:, :2], corr[:, 2:], E)
    item = {
        "correspondences": corr,
        "epipolar_distance": dist.astype(np.float32),
        "E": E.astype(np.float32),
        "R": R1.astype(np.float32),
        "t": t_unit.astype(np.float32),
        "K0": K0.astype(np.float32),
        "K1": K1.astype(np.float32),
        "image_size0": np.array(size0, np.int32),
        "image_size1": np.array(size1, np.int32),
        "outlier_kind": kinds,
        "intrinsics": "true",
    }
    if rng.random() < conf["guessed_intrinsics_probability"]:
        item = with_guessed_intrinsics(item, size0, size1)
    return item


def pair_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of pair `index` of the stream with `seed` (independent streams)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


class SyntheticPairs(torch.utils.data.IterableDataset):
    """An endless (or `length`-long) stream of synthetic pairs. Pair i is drawn from
    pair_rng(seed, i), so the stream is the same for any number of DataLoader workers
    (worker w yields pairs w, w + W, w + 2W, ...)."""

    def __init__(
        self,
        seed: int = 0,
        num_correspondences: int = 2000,
        length: Optional[int] = None,
        conf: Optional[dict] = None,
    ):
        super().__init__()
        self.seed, self.num_correspondences, self.length = seed, num_correspondences, length
        self.conf = conf

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        index = worker
        while self.length is None or index < self.length:
            yield sample_pair(pair_rng(self.seed, index), self.num_correspondences, self.conf)
            index += num_workers


class SyntheticValidationSet(torch.utils.data.Dataset):
    """A fixed set of `size` synthetic pairs (pair i from pair_rng(seed, i)), drawn once
    and kept in memory so that validation numbers are comparable from run to run."""

    def __init__(
        self,
        size: int = 200,
        seed: int = 12345,
        num_correspondences: int = 2000,
        conf: Optional[dict] = None,
    ):
        self.items = [sample_pair(pair_rng(seed, i), num_correspondences, conf) for i in range(size)]
        for i, item in enumerate(self.items):
            item["name"] = f"synthetic-{seed}-{i}"

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        return self.items[index]
