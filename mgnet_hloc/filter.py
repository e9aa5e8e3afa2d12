"""MGNet as a plain function on numpy matches, for users outside HLoc."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from . import logger, validation
from .checkpoint import load_model
from .matcher import MGNetMatcher, intrinsics_or_guess
from .side_information import KEYPOINT_FEATURES, SIDE_INFORMATION

_default_models: dict = {}
# What filter_matches takes from a features dict (HLoc's features.h5 group of an image) beside
# the keypoints: each fills the argument <key>0 / <key>1 when that is not given.
FEATURE_KEYS = ("descriptors", *KEYPOINT_FEATURES, "image_size")


def _per_keypoint(values, n: int, name: str, descriptors: bool = False) -> np.ndarray:
    """float32 (N,) values of each keypoint, or (D, N) descriptors; BadInputError naming them."""
    values = np.asarray(values, np.float32)
    if descriptors:
        if values.ndim != 2 or values.shape[1] != n:
            raise validation.BadInputError(f"{name} must have shape (D, {n}), got {values.shape}.")
        return values
    if values.size != n:
        raise validation.BadInputError(f"{name} must hold one value per keypoint ({n}), got shape {values.shape}.")
    return values.reshape(n)


def filter_matches(
    kpts0: np.ndarray | Mapping,
    kpts1: np.ndarray | Mapping,
    matches: np.ndarray,
    K0: np.ndarray | None,
    K1: np.ndarray | None,
    model: torch.nn.Module | None = None,
    threshold: float | None = None,
    image_size0=None,
    image_size1=None,
    ratio: np.ndarray | None = None,
    mutual: np.ndarray | None = None,
    log_scale_ratio: np.ndarray | None = None,
    orientation_difference: np.ndarray | None = None,
    descriptors0: np.ndarray | None = None,
    descriptors1: np.ndarray | None = None,
    scales0: np.ndarray | None = None,
    scales1: np.ndarray | None = None,
    oris0: np.ndarray | None = None,
    oris1: np.ndarray | None = None,
    precision: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """Score matches with MGNet and say which to keep.

    kpts0 (N0, 2), kpts1 (N1, 2): keypoints in pixels (HLoc's convention, pixel centers at
    integers), or each image's features as HLoc's features.h5 holds them (a dict with
    "keypoints" and any of "descriptors" (D, N), "scales", "oris" (N,), "image_size"), which
    fill the arguments below that are not given; matches (M, 2): index pairs into them;
    K0, K1: 3x3 intrinsics, or None to use the pinhole guessed from image_size0/1 (w, h).
    model: an MGNet (default: the package's weights, loaded once); threshold: keep score >
    threshold (default: the weights' keep_threshold, as MGNetMatcher); precision: MGNetMatcher's
    option (auto: fp32). The matches are scored by
    MGNetMatcher's own steps (mgnet_hloc.matcher.prepare_pair), as inside HLoc.
    The side information the weights take (model.conf["side_information"]) is built from
    the features: ratio and mutual from descriptors0/1 (the matches must then be nearest
    neighbours of their keypoint of image 0), log_scale_ratio and orientation_difference
    from scales0/1 and oris0/1 (degrees; mgnet_hloc.side_information); or it is passed by
    hand per match: ratio, mutual, log_scale_ratio (M,), orientation_difference (M, 2)
    (cos, sin), which take precedence. An input the weights take that can be built from
    nothing given raises BadInputError naming it.
    The matches should be of the kind the weights were trained on
    (model.conf["input_matches"]: mutual or all nearest neighbours, or the mutual ones and the
    other ones AdaLAM accepts). Returns keep (M,) bool
    and scores (M,) float32 in [0, 1].
    Wrong shapes, non-integer indices, NaN / inf values, keypoints far outside the image or
    the intrinsics' field of view, a singular K and a non-finite threshold raise
    mgnet_hloc.validation.BadInputError (a ValueError) naming the argument.
    """
    arguments = {"descriptors0": descriptors0, "descriptors1": descriptors1, "scales0": scales0, "scales1": scales1}
    arguments.update({"oris0": oris0, "oris1": oris1, "image_size0": image_size0, "image_size1": image_size1})
    given = _given_features(kpts0, kpts1, arguments)
    kpts0, kpts1 = (validation.keypoints(given[f"keypoints{i}"], f"kpts{i}") for i in (0, 1))
    matches = validation.index_pairs(matches, "matches", len(kpts0), len(kpts1))
    validation.keypoints_in_image(kpts0, given["image_size0"], "kpts0")
    validation.keypoints_in_image(kpts1, given["image_size1"], "kpts1")
    if threshold is not None:
        threshold = validation.finite_number(threshold, "threshold")
    K0, K1 = intrinsics_or_guess(K0, given["image_size0"], "K0"), intrinsics_or_guess(K1, given["image_size1"], "K1")
    weights = "default" if model is None else "given to filter_matches"
    if model is None:
        if "default" not in _default_models:
            _default_models["default"] = load_model("default")
        model = _default_models["default"]
    if len(matches) == 0:
        return np.zeros(0, bool), np.zeros(0, np.float32)
    _warn_if_not_one_to_one(matches, model.conf)
    data = {"keypoints0": torch.from_numpy(kpts0), "keypoints1": torch.from_numpy(kpts1), "intrinsics0": K0}
    data["intrinsics1"] = K1
    data.update(_per_keypoint_features(given, (len(kpts0), len(kpts1))))
    by_hand = {"ratio": ratio, "mutual": mutual, "log_scale_ratio": log_scale_ratio}
    data.update(_channels_by_hand({**by_hand, "orientation_difference": orientation_difference}, len(matches)))
    matcher = MGNetMatcher({"weights": weights, "threshold": threshold, "precision": precision}, model=model)
    decision = matcher.decide([matcher.correspondences(data, torch.from_numpy(matches))])[0]
    return decision.keep.cpu().numpy(), decision.scores.cpu().numpy()


def _given_features(kpts0, kpts1, arguments: Mapping) -> dict:
    """keypoints0/1 and each FEATURE_KEYS entry <key>0 / <key>1: the argument where given
    (arguments), else the features dict's value where kpts0 / kpts1 is one."""
    given = {f"{key}{i}": arguments[f"{key}{i}"] for key in FEATURE_KEYS for i in (0, 1)}
    for i, kpts in enumerate((kpts0, kpts1)):
        if isinstance(kpts, Mapping):
            if "keypoints" not in kpts:
                raise validation.BadInputError(f"kpts{i} is a features dict without 'keypoints'.")
            for key in FEATURE_KEYS:
                if given[f"{key}{i}"] is None and kpts.get(key) is not None:
                    given[f"{key}{i}"] = kpts[key]
            kpts = kpts["keypoints"]
        given[f"keypoints{i}"] = kpts
    return given


def _warn_if_not_one_to_one(matches: np.ndarray, model_conf: dict) -> None:
    """A warning where weights trained on mutual nearest neighbours get many-to-one matches."""
    if model_conf["input_matches"] != "mutual":
        return
    repeated = len(matches) - min(len(np.unique(matches[:, 0])), len(np.unique(matches[:, 1])))
    if repeated:
        logger.warning(
            f"filter_matches: {repeated} of {len(matches)} matches share a keypoint with another match, but "
            "these MGNet weights were trained on mutual nearest neighbours (one-to-one); their scores "
            "are reliable only for such input (mgnet_hloc.nearest_neighbor.match_nearest_neighbor, "
            "mutual_check=True)."
        )


def _per_keypoint_features(given: dict, counts: tuple[int, int]) -> dict[str, torch.Tensor]:
    """The given descriptors, scales, oris and image sizes of both images as tensors, checked."""
    out = {}
    for i, n in enumerate(counts):
        for key in ("descriptors", *KEYPOINT_FEATURES):
            if given[f"{key}{i}"] is not None:
                values = _per_keypoint(given[f"{key}{i}"], n, f"{key}{i}", descriptors=key == "descriptors")
                out[f"{key}{i}"] = torch.from_numpy(values)
        if given[f"image_size{i}"] is not None:
            out[f"image_size{i}"] = torch.as_tensor(np.asarray(given[f"image_size{i}"], np.float64)).reshape(-1)
    return out


def _channels_by_hand(channels: dict, num_matches: int) -> dict[str, torch.Tensor]:
    """The side channels given per match, (M,) or (M, width), checked against the match count."""
    out = {}
    for name, values in channels.items():
        if values is not None:
            values = np.asarray(values, np.float32)
            width = SIDE_INFORMATION[name]
            if values.size != num_matches * width:
                raise ValueError(f"{name} has {values.size // width} values for {num_matches} matches.")
            out[name] = torch.from_numpy(values.reshape((num_matches, width) if width > 1 else num_matches))
    return out
