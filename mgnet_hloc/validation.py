"""Checks of user input at the public entry points; each error names what is wrong.

`BadInputError` marks input that makes one pair (or image) unusable: a long run
(match_features) skips that pair with a warning and counts it, direct callers get the error.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

# A normalized keypoint farther than this from the principal point (in focal lengths, i.e.
# more than 89.9 degrees off the optical axis) cannot come from a pinhole image.
MAX_NORMALIZED = 1e3


class BadInputError(ValueError):
    """Input that cannot give a correct result (non-finite, out of range, wrong shape)."""


def _array(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if x.dtype == object or x.dtype.kind not in "biuf":
        raise BadInputError(f"{name} must be a numeric array, got dtype {x.dtype}.")
    return x


def _count_not_finite(x: np.ndarray, name: str, what: str = "value") -> None:
    """BadInputError if x has NaN / inf: the number of values (or of rows, what="keypoint")."""
    bad = ~np.isfinite(x)
    if what != "value":
        bad = bad.any(-1)
    if bad.any():
        first = np.argwhere(bad)[0]
        raise BadInputError(
            f"{name} holds {int(bad.sum())} NaN or inf {what}(s), the first at index "
            f"{tuple(int(i) for i in first)}: fix or drop those entries."
        )


def all_finite(x: torch.Tensor) -> bool:
    """Whether every entry of x is finite. A NaN or inf makes the sum NaN or inf, so a finite
    sum settles it in one pass without a mask (a sum of finite values that overflows is
    checked entry by entry)."""
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())


def keypoints(x, name: str) -> np.ndarray:
    """(N, 2) finite float64 keypoints, else BadInputError naming `name`."""
    x = _array(x, name)
    if x.ndim != 2 or x.shape[1] != 2:
        raise BadInputError(f"{name} must have shape (N, 2) (x, y), got {x.shape}.")
    x = x.astype(np.float64)
    _count_not_finite(x, name, "keypoint")
    return x


def index_pairs(matches, name: str, n0: int, n1: int) -> np.ndarray:
    """(M, 2) int64 index pairs into n0 and n1 keypoints, else BadInputError."""
    x = _array(matches, name)
    if x.size == 0:
        return np.zeros((0, 2), np.int64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise BadInputError(f"{name} must have shape (M, 2) (index in image 0, index in image 1), got {x.shape}.")
    if x.dtype.kind not in "iu":
        raise BadInputError(f"{name} must hold integer indices, got dtype {x.dtype}.")
    x = x.astype(np.int64)
    if x.min() < 0 or x[:, 0].max() >= n0 or x[:, 1].max() >= n1:
        raise BadInputError(f"{name} index outside the keypoints ({n0} and {n1} keypoints).")
    return x


def finite_number(value, name: str) -> float:
    """A finite float, else BadInputError naming `name`."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise BadInputError(f"{name} must be a number, got {value!r}.") from None
    if not math.isfinite(value):
        raise BadInputError(f"{name} must be finite, got {value}.")
    return value


def intrinsics(K, name: str) -> np.ndarray:
    """(3, 3) finite, invertible float64 K, else BadInputError naming `name`."""
    K = _array(K, name)
    if K.shape != (3, 3):
        raise BadInputError(f"Intrinsics {name} must be 3x3, got shape {K.shape}.")
    K = K.astype(np.float64)
    _count_not_finite(K, f"Intrinsics {name}")
    if np.linalg.matrix_rank(K) < 3:
        raise BadInputError(
            f"Intrinsics {name} are singular ({K.tolist()}): a camera K has focal lengths > 0 and last row (0, 0, 1)."
        )
    return K


def keypoints_in_image(kpts: np.ndarray, image_size, name: str) -> None:
    """BadInputError if a keypoint lies more than one image size outside the image (w, h)."""
    if len(kpts) == 0 or image_size is None:
        return
    size = _array(image_size, f"image size of {name}").reshape(-1)[:2].astype(np.float64)
    far = np.any((kpts < -size) | (kpts > 2 * size), axis=1)
    if far.any():
        i = int(np.argmax(far))
        raise BadInputError(
            f"{name}: {int(far.sum())} keypoint(s) far outside the {size[0]:g}x{size[1]:g} image, "
            f"e.g. #{i} at ({kpts[i, 0]:.6g}, {kpts[i, 1]:.6g}): wrong units or image size?"
        )


def normalized_in_range(corr: torch.Tensor) -> None:
    """BadInputError if intrinsics-normalized correspondences (M, 4) are not finite or lie
    beyond MAX_NORMALIZED focal lengths (a keypoint in the wrong units or a wrong K)."""
    bad = ~torch.isfinite(corr).all(-1) | (corr.abs() > MAX_NORMALIZED).any(-1)
    if bad.any():
        i = int(torch.nonzero(bad)[0, 0])
        raise BadInputError(
            f"{int(bad.sum())} correspondence(s) are NaN, inf or more than {MAX_NORMALIZED:g} focal "
            f"lengths off the optical axis after normalization, e.g. #{i}: {corr[i].tolist()}; "
            "check the keypoints' units and the intrinsics."
        )


def pair_features(data: dict) -> None:
    """HLoc matcher input of one pair (keypoints0/1 (1, N, 2), descriptors0/1 (1, D, N),
    optional image_size0/1 (1, 2), scales0/1 and oris0/1 (1, N)): BadInputError naming the
    key at fault."""
    for i in (0, 1):
        kpts = data[f"keypoints{i}"]
        desc = data[f"descriptors{i}"]
        if kpts.ndim != 3 or kpts.shape[0] != 1 or kpts.shape[-1] != 2:
            raise BadInputError(f"keypoints{i} must have shape (1, N, 2), got {tuple(kpts.shape)}.")
        if desc.ndim != 3 or desc.shape[0] != 1 or desc.shape[-1] != kpts.shape[1]:
            raise BadInputError(f"descriptors{i} must have shape (1, D, {kpts.shape[1]}), got {tuple(desc.shape)}.")
        for key, x, what in ((f"keypoints{i}", kpts[0], "keypoint"), (f"descriptors{i}", desc[0].T, "descriptor")):
            if not all_finite(x):
                _count_not_finite(x.cpu().numpy(), key, what)
        size = data.get(f"image_size{i}")
        if size is not None:
            keypoints_in_image(kpts[0].double().cpu().numpy(), size.cpu(), f"keypoints{i}")
        for key in (f"scales{i}", f"oris{i}"):
            if data.get(key) is not None and tuple(data[key].shape) != (1, kpts.shape[1]):
                raise BadInputError(f"{key} must have shape (1, {kpts.shape[1]}), got {tuple(data[key].shape)}.")


# MGNet configuration entries that must be integers >= 1 / finite numbers > 0.
POSITIVE_INTS = (
    "iterations",
    "channels",
    "clusters",
    "knn",
    "blocks_pre_pool",
    "oa_filters",
    "blocks_implicit",
    "blocks_explicit",
)
POSITIVE_NUMBERS = ("verification_threshold", "norm_eps")


def model_conf_problems(conf: dict) -> list[str]:
    """What is wrong with the numbers of an MGNet configuration (empty if nothing)."""
    problems = []
    for key in POSITIVE_INTS:
        value = conf.get(key)
        if key in conf and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            problems.append(f"{key} must be an integer >= 1, not {value!r}")
    for key in POSITIVE_NUMBERS:
        value = conf.get(key)
        if key in conf and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0
        ):
            problems.append(f"{key} must be a finite number > 0, not {value!r}")
    value = conf.get("keep_threshold", 0.5)  # scores are in [0, 1]: a match is kept above it
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
        problems.append(f"keep_threshold must be in [0, 1), not {value!r}")
    return problems


def with_defaults(conf: dict | None, default_conf: dict, what: str) -> dict:
    """default_conf updated by conf; ValueError naming `what` and the unknown options, where
    conf has keys that default_conf lacks."""
    conf = dict(conf or {})
    unknown = sorted(set(conf) - set(default_conf))
    if unknown:
        raise ValueError(f"Unknown {what} options {unknown}; known: {sorted(default_conf)}.")
    return {**default_conf, **conf}


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def check_positive_int(value, name: str) -> int:
    """`value` as an integer >= 1, else ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")
    return int(value)
