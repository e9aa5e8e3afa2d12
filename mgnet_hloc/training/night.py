"""Night renderings of day images, seeded: the day-night benchmark of `eval_pose`, the
night augmentations of the training data and the night queries of the Aachen-like sets.

Two models (conf["model"]):

"phone", a low-light phone shot of the scene:
  1. the sRGB image is linearized (gamma 2.2) and scaled so that the image's mean is
     `photons` photo-electrons per pixel;
  2. shot noise (Poisson counts) and read noise (Gaussian, `read_noise` electrons);
  3. the sensor's 8-bit output at that exposure: the mean lands on `dark_level` of 255,
     rounded and clipped (few grey levels remain in the shadows);
  4. auto-exposure: the mean back to the day image's mean;
  5. slight blur (Gaussian, `blur_sigma` px: the phone's denoising and hand shake);
  6. a warm cast (`cast`, RGB gains; a grey image takes its luminance, which the
     auto-exposure cancels), back to sRGB, 8 bits.
"aachen-like", the darker night of the Aachen-like builder: contrast around the mean,
  gamma, exposure `gain` (the image stays dark), a colour cast, Gaussian sensor noise of
  `noise` grey levels (JPEG compression is the writer's).

`training_conf(rng)` draws phone renderings for training from wider ranges than the
benchmark's levels; the benchmark and the training data use other seeds.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from tqdm import tqdm

from ..extract_features import write_image

confs = {
    # A low-light phone shot (the benchmark's default level).
    "phone": {
        "model": "phone",
        "photons": 10.0,
        "read_noise": 2.0,
        "dark_level": 12.0,
        "blur_sigma": 0.7,
        "cast": (1.15, 1.0, 0.8),
    },
    # The same phone in less light.
    "phone-dark": {
        "model": "phone",
        "photons": 4.0,
        "read_noise": 2.0,
        "dark_level": 8.0,
        "blur_sigma": 0.9,
        "cast": (1.2, 1.0, 0.7),
    },
    # The Aachen-like builder's night (pipelines.make_aachen_like): contrast x0.75, gamma
    # 1.25 and exposure x0.65 (dark), sodium-light cast, noise of 4 grey levels.
    "aachen-like": {
        "model": "aachen-like",
        "gain": 0.65,
        "gamma": 1.25,
        "contrast": 0.75,
        "cast": (1.25, 0.95, 0.6),
        "noise": 4.0,
        "jpeg_quality": 80,
    },
}

# The ranges training renderings are drawn from (uniform; photons log-uniform).
TRAINING_RANGES = {
    "photons": (4.0, 80.0),
    "read_noise": (1.0, 4.0),
    "dark_level": (6.0, 40.0),
    "blur_sigma": (0.3, 1.2),
    "warmth": (0.0, 0.3),  # cast (1 + w / 2, 1, 1 - w)
}

# The conf key that sets each model's level of light, and the factors of it that several
# night versions of one image spread evenly over (`versions`).
LEVEL_KEYS = {"phone": "photons", "aachen-like": "gain"}
VERSION_LEVELS = {"phone": (0.5, 2.0), "aachen-like": (1 - 0.015 / 0.65, 1 + 0.015 / 0.65)}

SRGB_GAMMA = 2.2
JPEG_QUALITY = 95  # of a written rendering whose conf sets no "jpeg_quality"


def named_conf(name: str) -> dict:
    """confs[name]; ValueError naming the known confs for another name."""
    if name not in confs:
        raise ValueError(f"unknown night conf {name!r}; known: {sorted(confs)}")
    return confs[name]


def training_conf(rng: np.random.Generator) -> dict:
    """A phone conf drawn from TRAINING_RANGES."""
    r = TRAINING_RANGES
    warmth = rng.uniform(*r["warmth"])
    return {
        "model": "phone",
        "photons": float(np.exp(rng.uniform(*np.log(r["photons"])))),
        "read_noise": rng.uniform(*r["read_noise"]),
        "dark_level": rng.uniform(*r["dark_level"]),
        "blur_sigma": rng.uniform(*r["blur_sigma"]),
        "cast": (1 + warmth / 2, 1.0, 1 - warmth),
    }


def with_level(conf: dict, factor: float) -> dict:
    """The conf with its level of light (LEVEL_KEYS) times `factor`."""
    key = LEVEL_KEYS[conf["model"]]
    return {**conf, key: conf[key] * factor}


def versions(conf: dict, n: int) -> list[dict]:
    """n night confs of one image: the conf itself (n = 1), or its level of light times
    factors spread geometrically over VERSION_LEVELS of its model, darkest first."""
    if n < 1:
        raise ValueError(f"night_versions must be at least 1, got {n}")
    if n == 1:
        return [conf]
    return [with_level(conf, float(f)) for f in np.geomspace(*VERSION_LEVELS[conf["model"]], n)]


def _cast(x: np.ndarray, cast) -> np.ndarray:
    gains = np.asarray(cast, np.float32)
    if x.ndim == 2:  # a grey image: the luminance of the cast (Rec. 601 weights)
        gains = np.float32(gains @ np.array([0.299, 0.587, 0.114], np.float32))
    return x * gains


def render_phone(image: np.ndarray, conf: dict, rng: np.random.Generator) -> np.ndarray:
    linear = (image.astype(np.float32) / 255.0) ** SRGB_GAMMA
    mean = max(float(linear.mean()), 1e-4)
    electrons = linear * (conf["photons"] / mean)
    counts = rng.poisson(electrons).astype(np.float32)
    counts += rng.normal(0.0, conf["read_noise"], counts.shape).astype(np.float32)
    levels = np.clip(np.round(counts * (conf["dark_level"] / conf["photons"])), 0, 255)
    x = levels * np.float32(mean / conf["dark_level"])
    if conf["blur_sigma"] > 0:
        x = cv2.GaussianBlur(x, (0, 0), conf["blur_sigma"])
    x = np.clip(_cast(x, conf["cast"]), 0, 1) ** (1 / SRGB_GAMMA)
    return np.round(x * 255).astype(np.uint8)


def render_aachen_like(image: np.ndarray, conf: dict, rng: np.random.Generator) -> np.ndarray:
    x = image.astype(np.float32) / 255.0
    mean = x.mean()
    x = mean + conf["contrast"] * (x - mean)
    x = conf["gain"] * np.clip(x, 0, 1) ** conf["gamma"]
    x = _cast(x, conf["cast"])
    x = x * 255.0 + rng.normal(0.0, conf["noise"], x.shape)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


RENDERERS = {"phone": render_phone, "aachen-like": render_aachen_like}


def render(image: np.ndarray, conf: dict | str, rng: np.random.Generator | int) -> np.ndarray:
    """The night rendering of a uint8 image, RGB (H, W, 3) or grey (H, W), by conf (a dict
    or a name in `confs`) with rng (a Generator or a seed): uint8 of the same shape."""
    conf = named_conf(conf) if isinstance(conf, str) else conf
    if conf.get("model") not in RENDERERS:
        raise ValueError(f"night model must be one of {sorted(RENDERERS)}, not {conf.get('model')!r}")
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"night.render takes a uint8 (H, W) or (H, W, 3) image, not {image.dtype} {image.shape}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    return RENDERERS[conf["model"]](image, conf, rng)


def render_images(image_dir: Path, names: Sequence[str], export_root: Path, conf_name: str, seed: int = 0) -> Path:
    """Night renderings (confs[conf_name]) of the images `names` of image_dir, each seeded by
    (seed, its name), written under export_root in a folder named by the conf, its content
    and the seed (returned); images already there are kept."""
    conf = named_conf(conf_name)
    digest = hashlib.sha256(json.dumps([conf, seed], sort_keys=True).encode()).hexdigest()[:8]
    out_dir = Path(export_root) / f"night-{conf_name}-seed{seed}-{digest}"
    for name in tqdm([n for n in names if not (out_dir / n).exists()], desc=f"night ({conf_name})"):
        path = Path(image_dir) / name
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read image {path}")
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        dark = render(rgb, conf, np.random.default_rng([seed, zlib.crc32(name.encode())]))
        write_image(out_dir / name, dark, conf.get("jpeg_quality", JPEG_QUALITY))
    return out_dir
