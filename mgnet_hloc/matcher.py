"""The matcher-filter: nearest-neighbour SIFT matches scored by MGNet, in HLoc's format.

Putative matches: mutual nearest neighbours without a ratio test by default. OANet,
CLNet and MGNet are trained and evaluated on plain nearest-neighbour SIFT matches (the
ratio test is at most a side input there): the network is the outlier filter, and a
ratio test would first throw away inliers it could have kept. The mutual check removes
many-to-one matches, which can never all be right, and HLoc applies it in all its NN
baselines. What the weights take is in their conf and the matcher builds exactly that:
"input_matches" (mutual or all nearest neighbours, or the mutual ones and the other nearest
neighbours AdaLAM accepts: with_adalam_accepted) and "side_information" (the descriptor
ratio, the mutual flag, the keypoints' scale ratio and orientation difference, from the
features' scales and oris: mgnet_hloc.side_information); HLoc's ratio and distance tests
can be added on top (conf).

Keypoints are normalized with the cameras' intrinsics K when known (the pipelines pass
them), else with the pinhole of `mgnet_hloc.geometry.guess_intrinsics` (focal 1.2 max(w, h),
principal point at the image center, COLMAP's prior). The data loaders apply the same guess
when training on guessed input (`guessed_intrinsics_probability`); `python -m
mgnet_hloc.evaluation.eval_pose --mgnet_intrinsics guessed` measures what the guess costs.

With "adalam_threshold" set (match_features' "mgnet+adalam"), AdaLAM (mgnet_hloc.adalam, HLoc's
settings) also runs on the pair, and a putative match that AdaLAM accepts is kept from the lower
MGNet score adalam_threshold up: the network's and AdaLAM's evidence together (see keep_mask).
With "adalam_non_mutual", the nearest neighbours AdaLAM accepts that are not putative matches
join the output (adalam_additions). AdaLAM runs once per pair, on the nearest neighbours of all
keypoints of image 0 that the putative matches come from, also for weights that read its
decision as the side input "adalam".

Precision ("precision" option): "auto" is the precision whose keep / reject decisions are
measured to stay those of fp32 (>= 99.9 %): fp32 on every device today, since bf16 changed
about 1 % of a real COLMAP scene's (docs/benchmarks.md, `python -m mgnet_hloc.evaluation.benchmark
--colmap_images`); "fp32", "bf16", "fp16" force one. The eight-point solve and the
verification are always fp64 (mgnet_hloc.model).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from . import validation
from .adalam import AdalamMatcher
from .checkpoint import load_model
from .geometry import guess_intrinsics
from .model import KEEP_SCORES, SUPERSET_RATIO, keep_score, model_input
from .side_information import (
    ADALAM_FEATURES,
    KEYPOINT_FEATURES,
    SIDE_INFORMATION,
    adalam_from_features,
    feature_keys,
    side_inputs,
)
from .nearest_neighbor import (
    is_binary,
    matches0_to_pairs,
    nearest_neighbor_matches0,
    nearest_neighbors_with_side_information,
)

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a "precision" option; None: fp32."""
    if precision == "auto":
        return None
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be 'auto' or one of {sorted(PRECISIONS)}, not {precision!r}.")
    return PRECISIONS[precision]


def intrinsics_or_guess(K, image_size, name: str = "K") -> torch.Tensor:
    """(3, 3) float64 K: the given one (checked: finite, invertible), or the guess from
    image_size (w, h)."""
    if K is not None:
        return torch.from_numpy(validation.intrinsics(K, name))
    if image_size is None:
        raise ValueError("Either the intrinsics K or the image size (w, h) is needed.")
    w, h = (float(v) for v in torch.as_tensor(image_size).reshape(-1)[:2])
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise validation.BadInputError(f"Image size of {name} must be positive, got ({w}, {h}).")
    return torch.from_numpy(guess_intrinsics(w, h))


def normalized_correspondences(kpts0, kpts1, matches, K0, K1) -> torch.Tensor:
    """(N0, 2), (N1, 2) pixel keypoints, (M, 2) index pairs, 3x3 K -> (M, 4) float32
    intrinsics-normalized (x0, y0, x1, y1), on the keypoints' device."""
    out = []
    for kpts, idx, K in ((kpts0, matches[:, 0], K0), (kpts1, matches[:, 1], K1)):
        x = kpts[idx].double()
        K_inv = torch.linalg.inv(K.double()).to(x.device)
        out.append(x @ K_inv[:2, :2].T + K_inv[:2, 2])
    return torch.cat(out, -1).float()


def mgnet_input(
    model_conf: dict, kpts0, kpts1, matches, K0, K1, have: dict | None = None, what: str = "these MGNet weights"
) -> torch.Tensor:
    """MGNet's input (M, 4 + s) of one pair: pixel keypoints (N0, 2), (N1, 2), matches
    (M, 2), 3x3 K0, K1 and the side information the weights take
    (model_conf["side_information"]), built by side_information.side_inputs from what the
    caller has (`have`: per-match channels and per-keypoint features), on the keypoints' device."""
    corr = normalized_correspondences(kpts0, kpts1, matches, K0, K1)
    validation.normalized_in_range(corr)
    names = model_conf["side_information"]
    have = {"keypoints0": kpts0, "keypoints1": kpts1, **(have or {})}
    return model_input(corr, names, **side_inputs(names, have, matches.to(corr.device), what))


def mutual_check_of(model_conf: dict) -> bool:
    """Whether the putative matches of weights of this conf are mutual nearest neighbours
    (before the ones AdaLAM accepts or the ratio passes are added, for input_matches
    "mutual+adalam" and "mutual+ratio")."""
    return model_conf["input_matches"] in ("mutual", "mutual+adalam", "mutual+ratio")


def putative_matches(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    model_conf: dict,
    ratio_threshold=None,
    distance_threshold=None,
    nearest_neighbors: bool = False,
) -> tuple[torch.Tensor, dict]:
    """Nearest-neighbour matches0 (N0,) of (D, N0) and (D, N1) descriptors as the weights
    expect them before AdaLAM (model_conf["input_matches"]: "mutual" or "all" nearest
    neighbours, "mutual+ratio" the mutual ones and those whose ratio is at most
    model.SUPERSET_RATIO; "mutual+adalam" gives the mutual ones, see with_adalam_accepted), after
    HLoc's optional ratio and distance tests, and their descriptor side information
    {"ratio", "mutual": (N0,)} when the weights take either (else {}); with
    nearest_neighbors, also "nearest_neighbors": (nn, ratio, mutual) of every keypoint of
    image 0 (nearest_neighbors_with_side_information, what AdaLAM filters)."""
    mutual_check = mutual_check_of(model_conf)
    superset = model_conf["input_matches"] == "mutual+ratio"
    if not nearest_neighbors and not superset and not {"ratio", "mutual"} & set(model_conf["side_information"]):
        matches0, _ = nearest_neighbor_matches0(desc0, desc1, ratio_threshold, mutual_check, distance_threshold)
        return matches0, {}
    if is_binary(desc0) and distance_threshold:  # uint8 (ORB, AKAZE): Hamming nearest neighbours
        raise ValueError("distance_threshold is for float descriptors; binary ones are matched by Hamming distance.")
    nn_index, ratio, mutual = nearest_neighbors_with_side_information(desc0, desc1)
    keep = mutual.clone() if mutual_check else torch.ones_like(mutual)
    if superset:
        keep |= ratio <= SUPERSET_RATIO
    if ratio_threshold:
        keep &= ratio <= ratio_threshold
    if distance_threshold and desc1.shape[-1]:
        sim = (desc0.float() * desc1.float().to(desc0.device)[:, nn_index]).sum(0)
        keep &= 2 * (1 - sim) <= distance_threshold**2
    matches0 = torch.where(keep, nn_index, nn_index.new_tensor(-1))
    side = {}
    if {"ratio", "mutual"} & set(model_conf["side_information"]):
        side = {"ratio": ratio, "mutual": mutual.float()}
    if nearest_neighbors:
        side["nearest_neighbors"] = (nn_index, ratio, mutual)
    return matches0, side


@torch.no_grad()
def mgnet_outputs(
    model: nn.Module, inputs: list[torch.Tensor], dtype: torch.dtype | None = None
) -> list[dict[str, torch.Tensor]]:
    """MGNet on each pair's input (M_i, 4 + s) (`mgnet_input`), all in one padded batch on
    the model's device -> per pair its fp32 outputs without padding: scores, probabilities,
    verification, epipolar_distance (M_i,) and essential (3, 3). dtype: autocast dtype of
    the matrix products (None: fp32). A pair without matches gets empty outputs."""
    device = next(model.parameters()).device
    keys = ("scores", "probabilities", "verification", "epipolar_distance")
    outputs = [
        {**{k: torch.zeros(0, device=device) for k in keys}, "essential": torch.zeros(3, 3, device=device)}
        for _ in inputs
    ]
    todo = [i for i, c in enumerate(inputs) if len(c)]
    if not todo:
        return outputs
    n = max(len(inputs[i]) for i in todo)
    x = torch.zeros(len(todo), n, inputs[todo[0]].shape[-1], device=device)
    mask = torch.zeros(len(todo), n, dtype=torch.bool, device=device)
    for row, i in enumerate(todo):
        x[row, : len(inputs[i])], mask[row, : len(inputs[i])] = inputs[i], True
    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        out = model(x, mask)
    for row, i in enumerate(todo):
        outputs[i] = {**{k: out[k][row, : len(inputs[i])] for k in keys}, "essential": out["essential"][row]}
    return outputs


def keep_mask(scores, threshold: float, adalam_kept=None, adalam_threshold: float | None = None):
    """(M,) which matches are kept: MGNet score > threshold, or, where AdaLAM's decision
    `adalam_kept` (M,) bool is given, AdaLAM accepts the match and its score > adalam_threshold."""
    keep = scores > threshold
    if adalam_kept is not None:
        keep = keep | (adalam_kept & (scores > adalam_threshold))
    return keep


def runs_adalam_for(model_conf: dict) -> bool:
    """Whether weights of this conf need AdaLAM's decision: as an input channel or to build
    their input matches."""
    return "adalam" in model_conf["side_information"] or model_conf["input_matches"] == "mutual+adalam"


def with_adalam_accepted(matches0: torch.Tensor, decision: torch.Tensor, nn: torch.Tensor) -> torch.Tensor:
    """The input matches0 (N0,) of weights with input_matches "mutual+adalam": the putative
    (mutual) matches0 (N0,) and the nearest neighbours nn (N0,) that AdaLAM accepts
    (decision (N0, 2), the "adalam" channels of every keypoint of image 0); -1 elsewhere."""
    return torch.where((matches0 > -1) | (decision[:, 0] > 0), nn, -1)


def adalam_additions(decision: torch.Tensor, matches0: torch.Tensor, nn: torch.Tensor):
    """adalam_non_mutual's matches: AdaLAM's decision (N0, 2) ("adalam" channels of every
    keypoint of image 0), the putative matches0 (N0,) and the nearest neighbours nn (N0,) ->
    matches0 (N0,) of the nearest neighbours AdaLAM accepts that are not putative matches (-1
    elsewhere) and their scores (N0,): AdaLAM's confidence."""
    added = (decision[:, 0] > 0) & (matches0 == -1)
    return torch.where(added, nn, -1), torch.where(added, decision[:, 1], 0.0)


# The matcher options that decide MGNet's input and the kept set beside the weights and the
# threshold (MGNetMatcher.default_conf, HLoc's names for the nearest-neighbour tests).
MATCH_OPTIONS = {
    "ratio_threshold": None,
    "distance_threshold": None,
    "adalam_threshold": None,
    "adalam_non_mutual": False,
}


class PreparedPair(NamedTuple):
    """One pair made ready for MGNet: pairs (M, 2) the putative matches (index pairs), corr
    (M, 4 + s) MGNet's input, num_keypoints0 N0 of image 0, adalam_kept (M,) bool, whether AdaLAM accepts each putative
    match (None without adalam_threshold), and added (A, 2), added_scores (A,): the nearest
    neighbours AdaLAM accepts that are not putative matches and their AdaLAM confidence (None
    without adalam_non_mutual)."""

    pairs: torch.Tensor
    corr: torch.Tensor
    num_keypoints0: int
    adalam_kept: torch.Tensor | None = None
    added: torch.Tensor | None = None
    added_scores: torch.Tensor | None = None


class Decision(NamedTuple):
    """MGNetMatcher.decide's answer for one pair: keep (M,) bool over its putative matches,
    scores (M,) fp32 (what each match is kept by: the conf's keep score, 0 for a pair the
    min_verified_matches check empties) and outputs, the network's (mgnet_outputs)."""

    keep: torch.Tensor
    scores: torch.Tensor
    outputs: dict[str, torch.Tensor]


def runs_adalam_with(model_conf: dict, options: dict) -> bool:
    """Whether AdaLAM runs on a pair for these weights and matcher options."""
    return options["adalam_threshold"] is not None or options["adalam_non_mutual"] or runs_adalam_for(model_conf)


def _adalam_needs(model_conf: dict, what: str) -> str:
    """Who needs AdaLAM's decision, for the error that names missing features."""
    if "adalam" in model_conf["side_information"]:
        return f"{what}, which take the side input 'adalam',"
    if model_conf["input_matches"] == "mutual+adalam":
        return f"{what}, whose input holds the matches AdaLAM accepts (input_matches 'mutual+adalam'),"
    return "MGNetMatcher's adalam_threshold / adalam_non_mutual"


def _nearest_neighbor_input(model_conf: dict, data: dict, options: dict, what: str):
    """The putative matches (M, 2) the weights take, their per-match side inputs and, where
    AdaLAM runs, its decision on them (M, 2) and adalam_non_mutual's additions."""
    runs_adalam = runs_adalam_with(model_conf, options)
    matches0, side = putative_matches(
        data["descriptors0"],
        data["descriptors1"],
        model_conf,
        options["ratio_threshold"],
        options["distance_threshold"],
        nearest_neighbors=runs_adalam,
    )
    nearest = side.pop("nearest_neighbors", None)
    decision = added = None
    if runs_adalam:  # once per pair, on all nearest neighbours
        features = {k: data.get(k) for k in ADALAM_FEATURES}
        decision = adalam_from_features(features, nearest, _adalam_needs(model_conf, what))
        if model_conf["input_matches"] == "mutual+adalam":
            matches0 = with_adalam_accepted(matches0, decision, nearest[0])
        if options["adalam_non_mutual"]:
            added0, added_scores0 = adalam_additions(decision, matches0, nearest[0])
            added = (matches0_to_pairs(added0), added_scores0[added0 > -1])
    pairs = matches0_to_pairs(matches0)
    have = {k: v[pairs[:, 0]] for k, v in side.items()}
    if decision is not None:
        have["adalam"] = decision[pairs[:, 0]]
    return pairs, have, added


def size_batches(sizes: list[int], max_pairs: int, max_correspondences: int | None = None) -> list[list[int]]:
    """Indices of pairs with `sizes` matches in batches for MGNetMatcher.decide: sorted by size
    (little padding), at most max_pairs per batch and, if given, max_correspondences padded
    correspondences (pairs x the batch's largest pair; a larger pair alone)."""
    batches: list[list[int]] = []
    for i in sorted(range(len(sizes)), key=sizes.__getitem__):  # each pair the largest of its batch so far
        last = batches[-1] if batches else []
        if 0 < len(last) < max_pairs and (len(last) + 1) * sizes[i] <= (max_correspondences or math.inf):
            last.append(i)
        else:
            batches.append([i])
    return batches


def prepare_pair(
    model_conf: dict, data: dict, options: dict | None = None, matches=None, what: str = "these MGNet weights"
) -> PreparedPair:
    """The one path from a pair's features to MGNet's input (MGNetMatcher, and through it
    filter_matches, eval_pose and match_features).

    data, one pair without the batch axis, on one device: keypoints0/1 (N, 2) in pixels,
    image_size0/1 (w, h), optional intrinsics0/1 (3, 3) (else the guessed pinhole),
    descriptors0/1 (D, N), and scales0/1, oris0/1 (N,) where the weights' side inputs or
    AdaLAM need them. matches None: the nearest neighbours the weights take
    (putative_matches) after the options' ratio and distance tests, with AdaLAM's decision
    where options or weights ask for it (MATCH_OPTIONS); matches (M, 2): the caller's
    putative matches, whose side inputs come from the features or from channels given by
    hand in data ("ratio", "mutual", ... (M,) or (M, 2), side_information.side_inputs)."""
    options = {**MATCH_OPTIONS, **(options or {})}
    K0, K1 = (
        intrinsics_or_guess(data.get(f"intrinsics{i}"), data.get(f"image_size{i}"), f"intrinsics{i}") for i in (0, 1)
    )
    added = None
    if matches is None:
        matches, have, added = _nearest_neighbor_input(model_conf, data, options, what)
    elif options["adalam_threshold"] is not None or options["adalam_non_mutual"]:
        raise ValueError(
            "adalam_threshold and adalam_non_mutual need the nearest neighbours computed here (matches=None)."
        )
    else:
        given = (*SIDE_INFORMATION, *(f"{k}{i}" for k in ("descriptors", "image_size") for i in (0, 1)))
        have = {k: data[k] for k in given if data.get(k) is not None}
    have.update({f"{k}{i}": data.get(f"{k}{i}") for k in KEYPOINT_FEATURES for i in (0, 1)})
    corr = mgnet_input(model_conf, data["keypoints0"], data["keypoints1"], matches, K0, K1, have, what)
    adalam_kept = have["adalam"][:, 0] > 0 if options["adalam_threshold"] is not None else None
    num_keypoints0 = len(data["keypoints0"])
    return PreparedPair(matches, corr, num_keypoints0, adalam_kept, *(added or (None, None)))


class MGNetMatcher(nn.Module):
    """HLoc-shaped matcher: data with keypoints0/1 (1, N, 2), descriptors0/1 (1, D, N),
    image_size0/1 (1, 2) (w, h), optional intrinsics0/1 (1, 3, 3) and, for weights that take
    the keypoints' scales and orientations, scales0/1 and oris0/1 (1, N) (HLoc's SIFT
    features; `feature_keys` lists the features.h5 datasets it reads) -> matches0 (1, N0)
    long (index into image 1 or -1) and matching_scores0 (1, N0) (MGNet's score of the
    kept matches, 0 elsewhere). Bad input (wrong shapes, NaN / inf, keypoints far outside
    the image, a singular K) raises mgnet_hloc.validation.BadInputError naming the key.
    The three steps of forward (correspondences, decide, select) are what every entry point
    runs: match_features in batches, filter_matches, colmap_db and eval_pose around a model
    they pass in."""

    feature_keys = ("keypoints", "descriptors", "image_size")  # and those the weights' inputs need
    default_conf = {
        "weights": "default",  # "default", a checkpoint path, or None (untrained)
        "threshold": None,  # keep a match when MGNet's score > threshold (None: the weights' keep_threshold)
        # the score a match is kept by (and output): None the weights' own (their conf's keep_score,
        # the network's "scores"), else one of model.KEEP_SCORES of its verification and
        # probabilities ("probability" with threshold 0.5: match_features' "mgnet-planar")
        "keep_score": None,
        # a pair keeps nothing when fewer of its kept matches than this agree with the network's
        # own essential matrix (verification > 0.5): MGNet always finds some inliers, also
        # between images that do not overlap (None: no such check; match_features' "mgnet-gated")
        "min_verified_matches": None,
        # nearest-neighbour options, HLoc's names; do_mutual_check None: as the weights
        # expect (their conf's "input_matches"); a value that contradicts them is an error
        "do_mutual_check": None,
        "ratio_threshold": None,
        "distance_threshold": None,
        # also keep the matches AdaLAM accepts whose score > this (None: AdaLAM is not run;
        # it reads the keypoints' scales and oris)
        "adalam_threshold": None,
        # also keep the matches AdaLAM accepts among the nearest neighbours that MGNet does not
        # score (not mutual, for weights on mutual matches), with AdaLAM's confidence as score
        "adalam_non_mutual": False,
        "device": None,  # None: CUDA when available, else CPU
        "precision": "auto",  # auto | fp32 | bf16 | fp16 (module docstring)
    }

    def __init__(self, conf: dict | None = None, model: nn.Module | None = None):
        """model: an MGNet to use instead of loading conf["weights"] (which then only names it
        in messages)."""
        super().__init__()
        self.conf = validation.with_defaults(conf, self.default_conf, "MGNetMatcher")
        self.model = load_model(self.conf["weights"], self.conf["device"]) if model is None else model
        if self.conf["threshold"] is None:
            self.conf["threshold"] = self.model.conf["keep_threshold"]
        self.conf["threshold"] = validation.finite_number(self.conf["threshold"], "MGNetMatcher threshold")
        if self.conf["keep_score"] is not None and self.conf["keep_score"] not in KEEP_SCORES:
            raise ValueError(
                f"MGNetMatcher keep_score must be None or one of {KEEP_SCORES}, not {self.conf['keep_score']!r}."
            )
        expected = mutual_check_of(self.model.conf)
        if self.conf["do_mutual_check"] is not None and bool(self.conf["do_mutual_check"]) != expected:
            raise ValueError(
                f"MGNet weights {self.conf['weights']!r} were trained on {self.model.conf['input_matches']} "
                f"nearest-neighbour matches; do_mutual_check={self.conf['do_mutual_check']} would feed them "
                "another kind. Leave do_mutual_check unset (None)."
            )
        self.autocast_dtype = autocast_dtype(self.conf["precision"])
        if self.conf["adalam_threshold"] is not None:
            self.conf["adalam_threshold"] = validation.finite_number(
                self.conf["adalam_threshold"], "MGNetMatcher adalam_threshold"
            )
        minimum = self.conf["min_verified_matches"]
        if minimum is not None and (isinstance(minimum, bool) or not isinstance(minimum, int) or minimum < 1):
            raise ValueError(f"MGNetMatcher min_verified_matches must be None or an integer >= 1, not {minimum!r}.")
        if not isinstance(self.conf["adalam_non_mutual"], bool):
            value = self.conf["adalam_non_mutual"]
            raise ValueError(f"MGNetMatcher adalam_non_mutual must be True or False, not {value!r}.")
        self.options = {k: self.conf[k] for k in MATCH_OPTIONS}
        self.runs_adalam = runs_adalam_with(self.model.conf, self.options)
        needed = list(feature_keys(self.model.conf["side_information"]))
        if self.runs_adalam:
            needed += AdalamMatcher.feature_keys
        self.feature_keys = tuple(dict.fromkeys((*self.feature_keys, *needed)))

    @torch.no_grad()
    def correspondences(self, data: dict, matches=None) -> PreparedPair:
        """One pair's data without the batch axis (and optionally its putative matches (M, 2))
        -> its PreparedPair (prepare_pair), on the model's device."""
        device = next(self.model.parameters()).device
        data = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in data.items()}
        if matches is not None:
            matches = torch.as_tensor(matches).to(device)
        what = f"MGNet weights {self.conf['weights']!r}"
        return prepare_pair(self.model.conf, data, self.options, matches, what)

    @torch.no_grad()
    def decide(self, prepared: list[PreparedPair], dtype: torch.dtype | None | str = "conf") -> list[Decision]:
        """The one path from MGNet's input to kept matches, for every entry point: the network on
        the pairs' inputs in one padded batch (mgnet_outputs; dtype: the autocast dtype, "conf":
        the conf's precision), each pair's scores (the weights' keep score or the conf's, of its
        verification and probabilities; all 0 for a pair with fewer verified kept matches than
        min_verified_matches) and which of its matches are kept (keep_mask: the threshold, and
        AdaLAM's accepted ones from adalam_threshold up)."""
        dtype = self.autocast_dtype if dtype == "conf" else dtype
        outputs = mgnet_outputs(self.model, [p.corr for p in prepared], dtype)
        decisions = []
        for pair, output in zip(prepared, outputs):
            if self.conf["keep_score"] is None:
                scores = output["scores"]
            else:
                scores = keep_score(self.conf["keep_score"], output["verification"], output["probabilities"])
            minimum = self.conf["min_verified_matches"]
            if (
                minimum is not None
                and int(((scores > self.conf["threshold"]) & (output["verification"] > 0.5)).sum()) < minimum
            ):
                scores = torch.zeros_like(scores)
            scores = scores.float()
            keep = keep_mask(scores, self.conf["threshold"], pair.adalam_kept, self.conf["adalam_threshold"])
            decisions.append(Decision(keep, scores, output))
        return decisions

    def select(self, prepared: PreparedPair, decision: Decision) -> dict[str, torch.Tensor]:
        """matches0 (N0,) and matching_scores0 (N0,) (MGNet's scores) of the kept matches, and
        the added ones of adalam_non_mutual (AdaLAM's confidence): HLoc's outputs of a pair."""
        pairs, keep, n0 = prepared.pairs, decision.keep, prepared.num_keypoints0
        out_matches = torch.full((n0,), -1, dtype=torch.long, device=pairs.device)
        out_scores = torch.zeros(n0, device=pairs.device)
        out_matches[pairs[keep, 0]] = pairs[keep, 1]
        out_scores[pairs[keep, 0]] = decision.scores[keep]
        if prepared.added is not None:
            out_matches[prepared.added[:, 0]] = prepared.added[:, 1]
            out_scores[prepared.added[:, 0]] = prepared.added_scores.float()
        return {"matches0": out_matches, "matching_scores0": out_scores}

    @torch.no_grad()
    def forward(self, data: dict) -> dict[str, torch.Tensor]:
        if data["keypoints0"].shape[0] != 1:
            raise ValueError("MGNetMatcher matches one pair at a time (batch size 1).")
        validation.pair_features(data)
        prepared = self.correspondences({k: v[0] for k, v in data.items()})
        return {k: v[None] for k, v in self.select(prepared, self.decide([prepared])[0]).items()}
