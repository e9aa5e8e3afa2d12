"""mgnet_hloc.training.night: the seeded night renderings, pinned on small exact cases."""

import cv2
import numpy as np
import pytest

from mgnet_hloc.training import night
from mgnet_hloc.training.data.augment import augment_image


def _texture(h=64, w=80, seed=0):
    rng = np.random.default_rng(seed)
    gray = cv2.resize(rng.uniform(30, 220, (h // 8, w // 8)).astype(np.float32), (w, h))
    return np.repeat(gray[..., None], 3, -1).astype(np.uint8)


def test_renderings_are_seeded():
    image = _texture()
    for name in night.confs:
        a, b = night.render(image, name, 3), night.render(image, name, np.random.default_rng(3))
        assert a.dtype == np.uint8 and a.shape == image.shape
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, night.render(image, name, 4))


def test_phone_auto_exposure_brings_the_mean_back():
    image = np.full((64, 64, 3), 128, np.uint8)
    conf = {**night.confs["phone"], "cast": (1.0, 1.0, 1.0)}
    dark = night.render(image, conf, 0)
    assert abs(dark.mean() - 128) < 4  # shot noise and rounding move it a little


def test_phone_noise_grows_as_the_light_falls():
    image = np.full((64, 64), 128, np.uint8)
    stds = [night.render(image, {**night.confs["phone"], "photons": p}, 0).std() for p in (4.0, 16.0, 64.0)]
    assert stds[0] > stds[1] > stds[2] > 0


def test_phone_output_has_only_the_sensor_levels():
    # No read noise, blur or cast: every pixel is the sensor's 8-bit level k at the dark
    # exposure, brought back by auto-exposure: round(255 (k mean / dark_level)^(1/2.2)).
    image = np.full((32, 32), 128, np.uint8)
    conf = {**night.confs["phone"], "read_noise": 0.0, "blur_sigma": 0.0, "cast": (1.0, 1.0, 1.0), "dark_level": 5.0}
    dark = night.render(image, conf, 0)
    mean = (128 / 255) ** 2.2
    levels = np.round(255 * np.clip(np.arange(40) * mean / 5.0, 0, 1) ** (1 / 2.2))
    assert set(np.unique(dark)) <= set(levels.astype(np.uint8))
    assert len(np.unique(dark)) <= 12


def test_aachen_like_on_a_flat_image():
    # 0.65 (100 / 255)^1.25 times the cast (1.25, 0.95, 0.6), in grey levels, no noise
    image = np.full((4, 4, 3), 100, np.uint8)
    dark = night.render(image, {**night.confs["aachen-like"], "noise": 0.0}, 0)
    np.testing.assert_array_equal(dark[0, 0], [64, 49, 31])


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="night model"):
        night.render(_texture(), {"model": "moon"}, 0)
    with pytest.raises(ValueError, match="uint8"):
        night.render(_texture().astype(np.float32), "phone", 0)


def test_training_confs_lie_in_their_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        conf = night.training_conf(rng)
        for key in ("photons", "read_noise", "dark_level", "blur_sigma"):
            low, high = night.TRAINING_RANGES[key]
            assert low <= conf[key] <= high
        night.render(_texture(), conf, rng)


def test_with_level_scales_the_light():
    assert night.with_level(night.confs["phone"], 0.5)["photons"] == night.confs["phone"]["photons"] / 2
    assert night.with_level(night.confs["aachen-like"], 2.0)["gain"] == 2 * night.confs["aachen-like"]["gain"]


def test_render_images_writes_each_image_once(tmp_path):
    (tmp_path / "images" / "sub").mkdir(parents=True)
    for name in ("a.png", "sub/b.png"):
        cv2.imwrite(str(tmp_path / "images" / name), _texture())
    out = night.render_images(tmp_path / "images", ["a.png", "sub/b.png"], tmp_path / "out", "phone", 1)
    assert out.parent == tmp_path / "out" and out.name.startswith("night-phone-seed1-")
    first = cv2.imread(str(out / "sub" / "b.png"))
    assert first.shape == (64, 80, 3)
    stamp = (out / "a.png").stat().st_mtime_ns
    assert night.render_images(tmp_path / "images", ["a.png"], tmp_path / "out", "phone", 1) == out
    assert (out / "a.png").stat().st_mtime_ns == stamp  # kept, not rendered again
    other = night.render_images(tmp_path / "images", ["a.png"], tmp_path / "out", "phone", 2)
    assert other != out
    with pytest.raises(FileNotFoundError, match="missing.png"):
        night.render_images(tmp_path / "images", ["missing.png"], tmp_path / "out", "phone", 1)
    with pytest.raises(ValueError, match="unknown night conf"):
        night.render_images(tmp_path / "images", ["a.png"], tmp_path / "out", "dusk", 1)


def test_augmented_nights_are_the_night_model():
    # An augmentation that neither moves nor blurs the image, always night: exactly
    # night.render of the image with the generator where the augmentation leaves it.
    gray = _texture()[..., 0]
    conf = {"max_rotation_deg": 0.0, "scale": (1.0, 1.0), "blur_probability": 0.0, "night_probability": 1.0}
    augmented, A = augment_image(gray, np.random.default_rng(5), {**conf, "night": "phone"})
    rng = np.random.default_rng(5)
    rng.uniform(), rng.uniform(), rng.random(), rng.random()  # scale, rotation, blur, night draws
    np.testing.assert_array_equal(augmented, night.render(gray, "phone", rng))
    np.testing.assert_allclose(A, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
