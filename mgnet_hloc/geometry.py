"""Two-view geometry shared by the network, the filter, training and evaluation.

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


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle in degrees of the rotation R_a R_b^T."""
    cos = (np.trace(np.asarray(R_a) @ np.asarray(R_b).T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two translation directions, sign-agnostic
    (an essential matrix fixes t only up to sign)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 180.0
    cos = abs(float(np.dot(a, b) / (na * nb)))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def pose_auc(errors, thresholds=(5, 10, 20)) -> list[float]:
    """Area under the cumulative error curve up to each threshold, normalized to [0, 1]
    (SuperGlue's definition; failures count as infinite error)."""
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    recall = (np.arange(len(errors)) + 1) / max(len(errors), 1)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for thr in thresholds:
        last = np.searchsorted(errors, thr)
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [thr]])
        aucs.append(float(np.trapezoid(r, x=e) / thr))
    return aucs


def pose_map(errors, thresholds=(5, 10, 20)) -> list[float]:
    """OANet's mAP: the mean over 1-degree bins of the fraction of pairs whose error is
    below each bin edge, up to each threshold."""
    errors = np.asarray(errors, dtype=np.float64)
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    hist, _ = np.histogram(errors, bins=np.arange(0, max(thresholds) + 1))
    cum = np.cumsum(hist) / len(errors)
    return [float(np.mean(cum[:thr])) for thr in thresholds]


BOOTSTRAP_RESAMPLES = 1000


def paired_auc_difference(
    scenes, threshold: float = 5, num_resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> dict:
    """How sure a difference of pose AUC between two methods on the same pairs is.

    scenes: per scene, its pairs' (errors_a, errors_b), each a list of pose errors (one
    per RANSAC run). Returns "difference", the mean over the scenes of AUC_a - AUC_b at
    `threshold` (pose_auc over every run of every pair), and "ci95", the 2.5 and 97.5
    percentiles of that mean when each scene's pairs are drawn again with replacement
    (a paired bootstrap: a drawn pair brings both methods' errors)."""
    scenes = [list(s) for s in scenes]
    if not scenes or any(not s for s in scenes):
        raise ValueError("paired_auc_difference needs at least one pair in every scene.")

    def mean_difference(draws) -> float:
        return float(
            np.mean(
                [
                    pose_auc([e for i in idx for e in s[i][0]], (threshold,))[0]
                    - pose_auc([e for i in idx for e in s[i][1]], (threshold,))[0]
                    for s, idx in zip(scenes, draws)
                ]
            )
        )

    rng = np.random.default_rng(seed)
    resampled = [mean_difference([rng.integers(0, len(s), len(s)) for s in scenes]) for _ in range(num_resamples)]
    low, high = np.percentile(resampled, [2.5, 97.5])
    return {"difference": mean_difference([range(len(s)) for s in scenes]), "ci95": [float(low), float(high)]}


def recover_pose(E: np.ndarray, x0: np.ndarray, x1: np.ndarray):
    """(R, t) of camera 1 relative to camera 0 from an essential matrix and the normalized
    correspondences that support it (cheirality check); None with fewer than 5."""
    import cv2

    x0 = np.ascontiguousarray(x0, np.float64).reshape(-1, 2)
    x1 = np.ascontiguousarray(x1, np.float64).reshape(-1, 2)
    if len(x0) < 5 or not np.isfinite(E).all() or np.abs(E).sum() == 0:
        return None
    _, R, t, _ = cv2.recoverPose(np.asarray(E, np.float64), x0, x1, np.eye(3))
    return R, t[:, 0]


def estimate_pose_ransac(x0: np.ndarray, x1: np.ndarray, threshold: float, confidence: float = 0.99999):
    """RANSAC on the essential matrix (OpenCV's five-point) on normalized correspondences;
    threshold in normalized units (pixels / focal). Returns (R, t, inlier mask) or None
    (also where OpenCV's solver fails on degenerate samples, as on points that do not move)."""
    import cv2

    x0 = np.ascontiguousarray(x0, np.float64).reshape(-1, 2)
    x1 = np.ascontiguousarray(x1, np.float64).reshape(-1, 2)
    if len(x0) < 5:
        return None
    try:
        E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=confidence, threshold=threshold)
    except cv2.error:  # its five-point polynomial degenerates (solvePoly's assertion)
        return None
    if E is None:
        return None
    best = None
    for E_i in E.reshape(-1, 3, 3):  # several solutions: keep the best supported
        n, R, t, m = cv2.recoverPose(E_i, x0, x1, np.eye(3), mask=mask.copy())
        if best is None or n > best[0]:
            best = (n, R, t[:, 0], mask.ravel() > 0)
    return best[1:]


def estimate_pose_lo_ransac(
    x0: np.ndarray, x1: np.ndarray, threshold: float, confidence: float = 0.99999, seed: int = 0
):
    """LO-RANSAC on the relative pose (pycolmap.estimate_relative_pose: five-point samples,
    local optimization of the tangent Sampson error), then pycolmap.refine_relative_pose on
    its inliers, from normalized correspondences; threshold in normalized units, `seed` of
    the sampler. Returns (R, t, inlier mask) or None."""
    import pycolmap

    x0 = np.ascontiguousarray(x0, np.float64).reshape(-1, 2)
    x1 = np.ascontiguousarray(x1, np.float64).reshape(-1, 2)
    if len(x0) < 5:
        return None
    # pycolmap's errors are in the pixels of its cameras: a pinhole whose pixel is the threshold
    focal = 1.0 / threshold
    camera = pycolmap.Camera(model="PINHOLE", width=1, height=1, params=[focal, focal, 0.0, 0.0])
    p0, p1 = x0 * focal, x1 * focal
    options = pycolmap.RANSACOptions(max_error=1.0, confidence=confidence, random_seed=int(seed))
    estimate = pycolmap.estimate_relative_pose(camera, p0, camera, p1, options)
    if estimate is None:
        return None
    inliers = np.asarray(estimate["inlier_mask"], bool).ravel()
    refined = pycolmap.refine_relative_pose(estimate["cam2_from_cam1"], camera, p0, camera, p1, inliers)
    pose = (refined or estimate)["cam2_from_cam1"]
    return pose.rotation.matrix(), np.asarray(pose.translation), inliers


POSE_ESTIMATORS = ("opencv", "lo-ransac")  # estimate_pose_ransac, estimate_pose_lo_ransac


def relative_pose_error(R, t, R_gt, t_gt) -> tuple[float, float]:
    """Rotation and translation-direction errors in degrees."""
    return rotation_angle_deg(R, R_gt), vector_angle_deg(t, t_gt)


def mean_focal(K0: np.ndarray, K1: np.ndarray) -> float:
    """The mean of both cameras' fx and fy: pixels per normalized unit for RANSAC thresholds."""
    return float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))


def ransac_pose_errors(
    x0: np.ndarray,
    x1: np.ndarray,
    R_gt,
    t_gt,
    threshold: float,
    confidence: float = 0.99999,
    runs: int = 1,
    seed: int = 0,
    estimator: str = "opencv",
) -> list[tuple[float, float]]:
    """(rotation, translation-direction) errors in degrees of `runs` poses from normalized
    correspondences (threshold in normalized units) by one of POSE_ESTIMATORS; inf
    where it finds no pose. Each run is a new random sample. "opencv" (estimate_pose_ransac):
    OpenCV's RANSAC seeds its sampler identically on every call, so run 0 takes the
    correspondences as given and every further run a random permutation of them (numpy,
    from `seed`). "lo-ransac" (estimate_pose_lo_ransac): run k seeds pycolmap's sampler with
    the k-th number of numpy's SeedSequence(seed)."""
    if estimator not in POSE_ESTIMATORS:
        raise ValueError(f"Unknown pose estimator {estimator!r}; known: {sorted(POSE_ESTIMATORS)}.")
    if estimator == "lo-ransac":
        seeds = np.random.SeedSequence(seed).generate_state(runs) % 2**31
        estimates = [estimate_pose_lo_ransac(x0, x1, threshold, confidence, s) for s in seeds]
    else:
        rng = np.random.default_rng(seed)
        estimates = []
        for run in range(runs):
            order = np.arange(len(x0)) if run == 0 else rng.permutation(len(x0))
            estimates.append(estimate_pose_ransac(np.asarray(x0)[order], np.asarray(x1)[order], threshold, confidence))
    return [(np.inf, np.inf) if e is None else relative_pose_error(*e[:2], R_gt, t_gt) for e in estimates]
