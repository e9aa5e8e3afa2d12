"""Image augmentation for building training correspondences: one posed image gives many
different SIFT sets, each labelled from the same ground truth.

An augmented image is the original under a random similarity (in-plane rotation, scale
0.5 to 1) and random photometric changes (blur, brightness, contrast, gamma, noise; with
probability `night_probability` a night rendering instead, mgnet_hloc.training.night: `night` or, where
None, a phone drawn by night.training_conf). SIFT detected in it is mapped
back to the original image's pixels by the inverse similarity, so the camera of the
original image still normalizes it.

Coordinates follow HLoc's convention (pixel centers at integers), which is also OpenCV's
for warpAffine and for resize: resizing by s maps x to (x + 0.5) s - 0.5.
"""

from __future__ import annotations

import cv2
import numpy as np

from .. import night

default_conf = {
    "max_rotation_deg": 30.0,  # uniform in [-max, max]
    "scale": (0.5, 1.0),  # uniform
    "blur_probability": 0.3,
    "blur_sigma": (0.5, 1.5),  # px, Gaussian
    "brightness": (-0.15, 0.15),  # added, image in [0, 1]
    "contrast": (0.7, 1.3),  # multiplied around the mean
    "gamma": (0.7, 1.5),
    "noise_sigma": (0.0, 0.02),
    "night_probability": 0.25,
    "night": None,  # a night conf (mgnet_hloc.training.night) or its name; None: night.training_conf
}


def resize_and_rotation(
    width: int, height: int, angle_deg: float, scale: float
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], tuple[int, int]]:
    """The two steps of an augmentation's similarity, as 3x3 maps of pixels: resizing to
    the rounded size (w1, h1) (the exact factors of that size), then rotating about the
    center into (w2, h2), the bounding box of the rotated image."""
    w1, h1 = max(1, round(width * scale)), max(1, round(height * scale))
    sx, sy = w1 / width, h1 / height
    resize = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    w2 = int(np.ceil(abs(c) * w1 + abs(s) * h1 - 1e-9))
    h2 = int(np.ceil(abs(s) * w1 + abs(c) * h1 - 1e-9))
    center1 = np.array([(w1 - 1) / 2, (h1 - 1) / 2])
    center2 = np.array([(w2 - 1) / 2, (h2 - 1) / 2])
    rotate = np.eye(3)
    rotate[:2, :2] = [[c, -s], [s, c]]
    rotate[:2, 2] = center2 - rotate[:2, :2] @ center1
    return resize, rotate, (w1, h1), (w2, h2)


def map_points(A: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2) points through a (2, 3) affine map."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    return points @ A[:, :2].T + A[:, 2]


def invert_affine(A: np.ndarray) -> np.ndarray:
    M = np.vstack([A, [0, 0, 1]])
    return np.linalg.inv(M)[:2]


def similarity_angle_and_scale(A: np.ndarray) -> tuple[float, float]:
    """(a in degrees, s) of a (2, 3) pixel map A = R(a) diag(sx, sy) + t, R(a) = [[cos a,
    -sin a], [sin a, cos a]]: a exactly (the rotation, also for sx != sy) and s = sqrt(sx sy)."""
    A = np.asarray(A, np.float64)
    angle = np.degrees(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1]))
    return float(angle), float(np.sqrt(abs(np.linalg.det(A[:, :2]))))


def map_scales_and_orientations(A: np.ndarray, scales: np.ndarray, oris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SIFT scales (N,) and orientations (N,) in degrees through the (2, 3) pixel map A, in
    the feature files' convention (mgnet_hloc.side_information): scales times s, a added to
    the orientations (wrapped to [-180, 180)), with (a, s) = similarity_angle_and_scale(A)."""
    angle, scale = similarity_angle_and_scale(A)
    oris = np.asarray(oris, np.float64) + angle
    return np.asarray(scales, np.float64) * scale, (oris + 180.0) % 360.0 - 180.0


def photometric(gray: np.ndarray, rng: np.random.Generator, conf: dict) -> np.ndarray:
    """Random blur, brightness, contrast, gamma, noise (or a night rendering) of a [0, 1]
    float image."""
    x = gray.astype(np.float32)
    if rng.random() < conf["blur_probability"]:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(*conf["blur_sigma"]))
    if rng.random() < conf["night_probability"]:
        night_conf = conf["night"] or night.training_conf(rng)
        dark = night.render(np.round(np.clip(x, 0, 1) * 255).astype(np.uint8), night_conf, rng)
        return dark.astype(np.float32) / 255.0
    mean = float(x.mean())
    x = (x - mean) * rng.uniform(*conf["contrast"]) + mean + rng.uniform(*conf["brightness"])
    x = np.clip(x, 0, 1) ** rng.uniform(*conf["gamma"])
    x = x + rng.normal(0, rng.uniform(*conf["noise_sigma"]), x.shape).astype(np.float32)
    return np.clip(x, 0, 1)


def augment_image(
    image: np.ndarray, rng: np.random.Generator, conf: dict | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 grayscale (H, W) image -> (augmented uint8 image, A (2, 3) from original to
    augmented pixels). Pixels outside the original image are black."""
    conf = {**default_conf, **(conf or {})}
    if image.ndim != 2:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = image.shape
    scale = rng.uniform(*conf["scale"])
    resize, rotate, (w1, h1), (w2, h2) = resize_and_rotation(w, h, rng.uniform(-1, 1) * conf["max_rotation_deg"], scale)
    gray = image.astype(np.float32) / 255.0
    if (w1, h1) != (w, h):  # area interpolation against aliasing, then rotate the smaller image
        gray = cv2.resize(gray, (w1, h1), interpolation=cv2.INTER_AREA)
    warped = cv2.warpAffine(gray, rotate[:2], (w2, h2), flags=cv2.INTER_LINEAR, borderValue=0)
    out = photometric(warped, rng, conf)
    return np.round(out * 255).astype(np.uint8), (rotate @ resize)[:2]
