"""MGNet as a plain function on numpy matches, for users outside HLoc."""

from __future__ import annotations

import numpy as np
import torch

from . import logger, validation
from .checkpoint import load_model
from .matcher import intrinsics_or_guess, mgnet_input, mgnet_outputs

_default_models: dict = {}


def filter_matches(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: np.ndarray,
    K0: np.ndarray | None,
    K1: np.ndarray | None,
    model: torch.nn.Module | None = None,
    threshold: float | None = None,
    image_size0=None,
    image_size1=None,
    ratio: np.ndarray | None = None,
    mutual: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Score matches with MGNet and say which to keep.

    kpts0 (N0, 2), kpts1 (N1, 2): keypoints in pixels (HLoc's convention, pixel centers at
    integers); matches (M, 2): index pairs into them; K0, K1: 3x3 intrinsics, or None to
    use the pinhole guessed from image_size0/1 (w, h). model: an MGNet (default: the
    package's weights, loaded once); threshold: keep score > threshold (default: the
    weights' keep_threshold, as MGNetMatcher). ratio, mutual (M,): the side information
    of each match, for weights that take it (model.conf["side_information"];
    mgnet_hloc.nearest_neighbor.nearest_neighbors_with_side_information computes both).
    The matches should be of the kind the weights were trained on
    (model.conf["input_matches"]: mutual or all nearest neighbours). Returns keep (M,) bool
    and scores (M,) float32 in [0, 1].
    Wrong shapes, non-integer indices, NaN / inf values, keypoints far outside the image or
    the intrinsics' field of view, a singular K and a non-finite threshold raise
    mgnet_hloc.validation.BadInputError (a ValueError) naming the argument.
    """
    kpts0, kpts1 = validation.keypoints(kpts0, "kpts0"), validation.keypoints(kpts1, "kpts1")
    matches = validation.index_pairs(matches, "matches", len(kpts0), len(kpts1))
    validation.keypoints_in_image(kpts0, image_size0, "kpts0")
    validation.keypoints_in_image(kpts1, image_size1, "kpts1")
    if threshold is not None:
        threshold = validation.finite_number(threshold, "threshold")
    K0, K1 = intrinsics_or_guess(K0, image_size0, "K0"), intrinsics_or_guess(K1, image_size1, "K1")
    if model is None:
        if "default" not in _default_models:
            _default_models["default"] = load_model("default")
        model = _default_models["default"]
    if threshold is None:
        threshold = model.conf["keep_threshold"]
    if len(matches) == 0:
        return np.zeros(0, bool), np.zeros(0, np.float32)
    if model.conf["input_matches"] == "mutual":
        repeated = len(matches) - min(len(np.unique(matches[:, 0])), len(np.unique(matches[:, 1])))
        if repeated:
            logger.warning(
                f"filter_matches: {repeated} of {len(matches)} matches share a keypoint with another match, but "
                "these MGNet weights were trained on mutual nearest neighbours (one-to-one); their scores "
                "are reliable only for such input (mgnet_hloc.nearest_neighbor.match_nearest_neighbor, "
                "mutual_check=True)."
            )
    side = {}
    for name, values in (("ratio", ratio), ("mutual", mutual)):
        if values is not None:
            values = np.asarray(values, np.float32).reshape(-1)
            if len(values) != len(matches):
                raise ValueError(f"{name} has {len(values)} values for {len(matches)} matches.")
            side[name] = torch.from_numpy(values)
    device = next(model.parameters()).device
    inputs = mgnet_input(
        model.conf,
        torch.from_numpy(kpts0).to(device),
        torch.from_numpy(kpts1).to(device),
        torch.from_numpy(matches).to(device),
        K0,
        K1,
        {k: v.to(device) for k, v in side.items()},
    )
    scores = mgnet_outputs(model, [inputs])[0]["scores"].float().cpu().numpy()
    return scores > threshold, scores
