"""Relative pose estimation and its accuracy: OpenCV RANSAC and COLMAP's LO-RANSAC on
normalized correspondences, pose errors, AUC, mAP and paired bootstrap differences. What
training's validation, the evaluation and the pipelines measure; the plugin (HLoc's "mgnet",
filter_matches, colmap_db) never imports it. Conventions as in mgnet_hloc.geometry.
"""

from __future__ import annotations

import numpy as np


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
