"""Two-view geometry shared by the network, the filter, training and evaluation: intrinsics,
relative poses, essential matrices and epipolar distances (pose estimation and its accuracy
are mgnet_hloc.poses).

Conventions (HLoc / COLMAP): keypoints in pixels with pixel centers at integer
coordinates; poses are world-to-camera, x_cam = R @ X + t.
"""

from __future__ import annotations

import numpy as np
import torch

# COLMAP's guess for an unknown focal length: 1.2 * max(width, height).
DEFAULT_FOCAL_FACTOR = 1.2


def guess_intrinsics(width: float, height: float) -> np.ndarray:
    """Pinhole K for an image of unknown calibration (COLMAP's prior).

    Focal length 1.2 * max(w, h), principal point at the image center in HLoc's
    pixel convention (centers at integer coordinates, so the center is w/2 - 0.5).
    """
    f = DEFAULT_FOCAL_FACTOR * max(width, height)
    return np.array([[f, 0.0, width / 2 - 0.5], [0.0, f, height / 2 - 0.5], [0.0, 0.0, 1.0]])


def normalize_keypoints(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixel keypoints -> (N, 2) intrinsics-normalized coordinates K^-1 [u, v, 1]."""
    kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    homogeneous = np.concatenate([kpts, np.ones((len(kpts), 1))], 1)
    return (homogeneous @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T)[:, :2]


def skew(t: np.ndarray) -> np.ndarray:
    """Cross-product matrix [t]_x of a 3-vector."""
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)


def relative_pose(R0, t0, R1, t1) -> tuple[np.ndarray, np.ndarray]:
    """Pose of camera 1 relative to camera 0, both world-to-camera: x1 = R x0 + t."""
    R = np.asarray(R1) @ np.asarray(R0).T
    t = np.asarray(t1) - R @ np.asarray(t0)
    return R, t


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t]_x R, so that x1^T E x0 = 0 for normalized points; t scaled to unit norm."""
    t = np.asarray(t, dtype=np.float64)
    n = np.linalg.norm(t)
    return skew(t / n if n > 0 else t) @ np.asarray(R, dtype=np.float64)


def _epipolar_terms(x0: torch.Tensor, x1: torch.Tensor, E: torch.Tensor):
    """(x1^T E x0) (..., N) and the squared norms (..., N) of the first two coordinates of
    the epipolar lines E^T x1 (in image 0) and E x0 (in image 1)."""
    ones = torch.ones_like(x0[..., :1])
    x0h = torch.cat([x0, ones], -1)  # (..., N, 3)
    x1h = torch.cat([x1, ones], -1)
    Ex0 = x0h @ E.transpose(-1, -2)  # (..., N, 3) rows are E x0
    Etx1 = x1h @ E  # (..., N, 3) rows are E^T x1
    residual = (x1h * Ex0).sum(-1)
    return residual, Etx1[..., 0] ** 2 + Etx1[..., 1] ** 2, Ex0[..., 0] ** 2 + Ex0[..., 1] ** 2


def symmetric_epipolar_distance(x0: torch.Tensor, x1: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """Squared symmetric epipolar distance of correspondences to E.

    x0, x1: (..., N, 2) normalized coordinates; E: (..., 3, 3) with x1^T E x0 = 0.
    Returns (..., N): (x1^T E x0)^2 * (1 / |(E x0)_{1,2}|^2 + 1 / |(E^T x1)_{1,2}|^2),
    the quantity OANet / CLNet threshold at 1e-4 for ground-truth labels.
    """
    residual, line0, line1 = _epipolar_terms(x0, x1, E)
    eps = torch.finfo(x0.dtype).tiny
    return residual**2 * (1.0 / (line1 + eps) + 1.0 / (line0 + eps))


def epipolar_line_distances(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distances (float64, in the units of x0 and x1) of x0 to its epipolar line
    E^T x1 in image 0 and of x1 to E x0 in image 1; (N, 2) coordinates, x1^T E x0 = 0."""
    residual, line0, line1 = _epipolar_terms(*(torch.from_numpy(np.asarray(v, np.float64)) for v in (x0, x1, E)))
    residual = residual.abs()
    return (residual / line0.sqrt().clamp(min=1e-12)).numpy(), (residual / line1.sqrt().clamp(min=1e-12)).numpy()


def symmetric_epipolar_distance_np(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """numpy front of `symmetric_epipolar_distance` (float64)."""
    return symmetric_epipolar_distance(
        torch.from_numpy(np.asarray(x0, np.float64)),
        torch.from_numpy(np.asarray(x1, np.float64)),
        torch.from_numpy(np.asarray(E, np.float64)),
    ).numpy()


def pixel_epipolar_distance(kpts0, kpts1, K0, K1, R, t) -> np.ndarray:
    """sqrt(d0^2 + d1^2): the symmetric epipolar distance in pixels of (N, 2) pixel pairs
    under the pose x1 = R x0 + t of pinhole cameras K0, K1."""
    F = np.linalg.inv(K1).T @ essential_from_pose(R, t) @ np.linalg.inv(K0)
    return np.sqrt(symmetric_epipolar_distance_np(kpts0, kpts1, F))
