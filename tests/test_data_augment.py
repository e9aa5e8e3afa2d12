"""Build-time augmentation: the similarity maps pixels exactly, SIFT found in an augmented
image lands back on the original image's keypoints, and the photometric part stays in range."""

import numpy as np
import pytest

from mgnet_hloc import extract_features
from mgnet_hloc.training.data.augment import (
    augment_image,
    invert_affine,
    map_points,
    map_scales_and_orientations,
    photometric,
    resize_and_rotation,
    similarity_angle_and_scale,
)


# the similarity alone: every photometric change switched off
GEOMETRY_ONLY = {
    "blur_probability": 0,
    "night_probability": 0,
    "brightness": (0, 0),
    "contrast": (1, 1),
    "gamma": (1, 1),
    "noise_sigma": (0, 0),
}


def similarity(width, height, angle_deg, scale):
    """The (2, 3) map of original pixels to augmented ones, and the augmented (w, h)."""
    resize, rotate, _, size = resize_and_rotation(width, height, angle_deg, scale)
    return (rotate @ resize)[:2], size


def test_similarity_maps_pixel_centers():
    # scale 0.5 of a 4 x 2 image, no rotation: pixel centers 0..3 -> (x + 0.5) / 2 - 0.5
    A, size = similarity(4, 2, 0.0, 0.5)
    assert size == (2, 1)
    np.testing.assert_allclose(map_points(A, [[0, 0], [3, 1]]), [[-0.25, -0.25], [1.25, 0.25]])
    # 90 degrees: the image center stays the center, the size swaps
    A, size = similarity(4, 2, 90.0, 1.0)
    assert size == (2, 4)
    np.testing.assert_allclose(map_points(A, [[1.5, 0.5]]), [[0.5, 1.5]], atol=1e-12)
    np.testing.assert_allclose(map_points(invert_affine(A), map_points(A, [[3, 0]])), [[3, 0]], atol=1e-12)


def test_augmented_image_content_follows_the_map():
    image = np.zeros((60, 80), np.uint8)
    image[20, 50] = 255  # one bright pixel
    augmented, A = augment_image(image, np.random.default_rng(3), {**GEOMETRY_ONLY, "scale": (1, 1)})
    y, x = np.unravel_index(np.argmax(augmented), augmented.shape)
    np.testing.assert_allclose(map_points(A, [[50, 20]])[0], [x, y], atol=0.75)


def test_photometric_stays_in_range_and_night_is_a_noisy_auto_exposed_shot():
    rng = np.random.default_rng(0)
    gray = np.full((32, 32), 0.6, np.float32)
    night = photometric(gray, rng, {**_defaults(), "night_probability": 1.0, "blur_probability": 0.0})
    assert night.min() >= 0 and night.max() <= 1
    assert abs(night.mean() - 0.6) < 0.1 and night.std() > 0.03  # mgnet_hloc.training.night's phone


def _defaults():
    from mgnet_hloc.training.data.augment import default_conf

    return dict(default_conf)


@pytest.mark.slow
def test_sift_of_a_rotated_scaled_image_maps_back_to_the_original_keypoints():
    rng = np.random.default_rng(0)
    texture = (rng.uniform(0, 255, (48, 64))).astype(np.float32)
    import cv2

    image = cv2.resize(cv2.GaussianBlur(texture, (0, 0), 1.0), (320, 240), interpolation=cv2.INTER_CUBIC)
    image = np.clip(image, 0, 255).astype(np.uint8)
    conf = extract_features.confs["sift-4096"]
    original = extract_features.extract_sift(image, conf)
    augmented, A = augment_image(image, np.random.default_rng(1), {**GEOMETRY_ONLY, "scale": (0.7, 0.7)})
    feats = extract_features.extract_sift(augmented, conf)
    found = map_points(invert_affine(A), feats["keypoints"])
    # most keypoints of the augmented image sit within a pixel of one of the original's
    distance = np.sqrt(((found[:, None] - original["keypoints"][None]) ** 2).sum(-1))
    nearest = distance.min(1)
    assert len(found) > 50
    assert np.median(nearest) < 1.0
    # mapped back, their scales and orientations are those of the original keypoints there
    scales, oris = map_scales_and_orientations(invert_affine(A), feats["scales"], feats["oris"])
    same = nearest < 0.5
    k = distance.argmin(1)[same]
    log_ratio = np.log(scales[same] / original["scales"][k])
    angle = (oris[same] - original["oris"][k] + 180) % 360 - 180
    assert same.sum() > 30
    assert abs(np.median(log_ratio)) < 0.05 and abs(np.median(angle)) < 2.0
    # without the mapping they would differ by the augmentation's similarity
    rotation, scale = similarity_angle_and_scale(A)
    assert abs(np.median(np.log(feats["scales"][same] / original["scales"][k])) - np.log(scale)) < 0.05
    assert abs(rotation) > 5


def test_similarity_angle_and_scale_of_the_augmentations_map_and_its_inverse():
    # 400 x 300 at scale 0.5: exact factors 0.5; the rotation is +30 degrees in R(a)'s sense
    A, _ = similarity(400, 300, 30.0, 0.5)
    angle, scale = similarity_angle_and_scale(A)
    assert angle == pytest.approx(30.0) and scale == pytest.approx(0.5)
    angle, scale = similarity_angle_and_scale(invert_affine(A))
    assert angle == pytest.approx(-30.0) and scale == pytest.approx(2.0)
    # anisotropic rounding (sx != sy) leaves the angle exact: R(a) diag(sx, sy)
    a = np.deg2rad(-20.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    angle, scale = similarity_angle_and_scale(np.c_[R @ np.diag([0.5, 0.52]), [3.0, 4.0]])
    assert angle == pytest.approx(-20.0) and scale == pytest.approx(np.sqrt(0.5 * 0.52))


def test_scales_and_orientations_follow_the_map():
    A, _ = similarity(400, 300, 30.0, 0.5)
    scales, oris = map_scales_and_orientations(A, [2.0, 4.0, 1.0], [0.0, 170.0, -179.0])
    np.testing.assert_allclose(scales, [1.0, 2.0, 0.5])
    np.testing.assert_allclose(oris, [30.0, -160.0, -149.0])  # wrapped to [-180, 180)
    back_scales, back_oris = map_scales_and_orientations(invert_affine(A), scales, oris)
    np.testing.assert_allclose(back_scales, [2.0, 4.0, 1.0])
    np.testing.assert_allclose(back_oris, [0.0, 170.0, -179.0], atol=1e-9)
