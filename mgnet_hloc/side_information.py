"""MGNet's side inputs: the per-match channels after the four coordinates, and the one place
that builds the channels some weights declare (conf["side_information"]) from what a caller has.

Channels (SIDE_INFORMATION: name -> number of channels), in the order the conf lists them:
  "ratio" (1)                   Lowe's ratio: nearest / second-nearest descriptor distance of
                                the match's keypoint of image 0;
  "mutual" (1)                  1 where the match is a mutual nearest neighbour, else 0;
  "log_scale_ratio" (1)         ln(scale1 / scale0) of the two keypoints' detection scales;
  "orientation_difference" (2)  cos and sin of ori1 - ori0, the keypoints' orientations;
  "neighbor_consistency" (1)    the fraction of the match's NEIGHBORS nearest matches (by
                                their keypoints in image 0) that agree with the similarity
                                its own two keypoints define (neighbor_consistency): the cue
                                of AdaLAM's local verification, in a number per match;
  "adalam" (2)                  AdaLAM's decision on the match, run on the nearest neighbours
                                of all keypoints of image 0 with HLoc's settings
                                (mgnet_hloc.adalam.filter_nearest_neighbors): 1 where it
                                accepts the match, else 0, and its confidence score.

Scales and orientations follow the feature files, whose conventions are the same in ours
(mgnet_hloc.extract_features) and in HLoc's SIFT ("dog" extractor, conf "sift"): `scales`
(N,) in pixels of the original image (SIFT's scale times the resize factor) and `oris` (N,)
in degrees, measured in the pixel frame (x right, y down) from +x towards +y. So under a
similarity of pixels x' = s R(a) x + t with R(a) = [[cos a, -sin a], [sin a, cos a]], a
keypoint's scale becomes s * scale and its orientation ori + a (mod 360): a correct match
between an image and such a copy has log_scale_ratio ln s and orientation_difference
(cos a, sin a) (tests/test_side_information.py measures this on real SIFT).

What a caller has (`side_inputs`' `have`), any of:
  per match, (..., M) or (..., M, 2): the channels themselves by name (given by hand), and
      "scales", "oris" (..., M, 2), both keypoints' values (the training files' layout);
  per keypoint, with the (M, 2) index pairs `matches`: "descriptors0", "descriptors1"
      (D, N0), (D, N1) (for ratio and mutual: the matches must be nearest neighbours of
      their keypoint of image 0), "scales0", "scales1", "oris0", "oris1" (N0,), (N1,),
      "keypoints0", "keypoints1" (N0, 2), (N1, 2) in pixels (with scales and oris, for
      neighbor_consistency, which the training files hold per match: mgnet_hloc.training.data.oanet),
      and "image_size0", "image_size1" (w, h) with the descriptors, keypoints, scales and oris
      for adalam.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch

from .adalam import filter_nearest_neighbors, hloc_filter
from .knn import knn_indices
from .nearest_neighbor import nearest_neighbors_with_side_information
from .validation import BadInputError

SIDE_INFORMATION = {
    "ratio": 1,
    "mutual": 1,
    "log_scale_ratio": 1,
    "orientation_difference": 2,
    "neighbor_consistency": 1,
    "adalam": 2,
}
# The per-match value each channel is computed from (training items' keys, mgnet_hloc.training.data).
MATCH_SOURCES = {
    "ratio": "ratio",
    "mutual": "mutual",
    "log_scale_ratio": "scales",
    "orientation_difference": "oris",
    "neighbor_consistency": "neighbor_consistency",
    "adalam": "adalam",
}
# Per-keypoint features beyond the descriptors that channels are computed from.
KEYPOINT_FEATURES = ("scales", "oris")
# The per-keypoint features (features.h5 datasets beyond the keypoints) each channel is computed from.
FEATURE_SOURCES = {
    "ratio": ("descriptors",),
    "mutual": ("descriptors",),
    "log_scale_ratio": ("scales",),
    "orientation_difference": ("oris",),
    "neighbor_consistency": ("scales", "oris"),
    "adalam": ("descriptors", "scales", "oris"),
}
# neighbor_consistency: how many nearest matches each match is checked against, and when a
# neighbour agrees (AdaLAM's default thresholds for the changes of orientation and scale).
NEIGHBORS = 16
MAX_RELATIVE_ERROR = 0.5  # of the neighbour's predicted position, over its predicted distance
MAX_ORIENTATION_CHANGE_DEG = 30.0
MAX_SCALE_CHANGE_FACTOR = 1.5


def num_channels(names: Sequence[str]) -> int:
    """Input channels of the side information `names`."""
    return sum(SIDE_INFORMATION[name] for name in names)


def input_channel_names(names: Sequence[str]) -> list[str]:
    """One name per input channel of an MGNet with side information `names`: the four
    coordinates, then each side input's channels ("name" or "name[k]")."""
    side = [
        name if SIDE_INFORMATION[name] == 1 else f"{name}[{k}]" for name in names for k in range(SIDE_INFORMATION[name])
    ]
    return ["x0", "y0", "x1", "y1", *side]


def feature_keys(names: Sequence[str]) -> tuple[str, ...]:
    """The per-keypoint features (features.h5 datasets) the side information `names` is
    computed from, in a fixed order."""
    needed = {key for name in names for key in FEATURE_SOURCES[name]}
    return tuple(key for key in ("descriptors", *KEYPOINT_FEATURES) if key in needed)


def log_scale_ratio(scales: torch.Tensor) -> torch.Tensor:
    """(..., M, 2) scales of both keypoints of each match -> (..., M) ln(scale1 / scale0)."""
    return torch.log(scales[..., 1] / scales[..., 0])


def orientation_difference(oris: torch.Tensor) -> torch.Tensor:
    """(..., M, 2) orientations in degrees of both keypoints -> (..., M, 2) cos and sin of
    ori1 - ori0."""
    angle = torch.deg2rad(oris[..., 1].double() - oris[..., 0].double())
    return torch.stack([torch.cos(angle), torch.sin(angle)], -1).to(oris.dtype)


def neighbor_consistency(pixels: torch.Tensor, scales: torch.Tensor, oris: torch.Tensor) -> torch.Tensor:
    """(M, 4) matched keypoints in pixels (x0, y0, x1, y1), their (M, 2) scales and
    orientations in degrees -> (M,) the fraction of each match's NEIGHBORS nearest other
    matches (by keypoint of image 0) that agree with it. Match i's keypoints define the
    similarity p -> p1_i + s_i R(a_i) (p - p0_i) (s_i the scale ratio, a_i the orientation
    change); neighbour j agrees when that maps p0_j within MAX_RELATIVE_ERROR x s_i |p0_j - p0_i|
    of p1_j and its own orientation and scale changes are within MAX_ORIENTATION_CHANGE_DEG
    and a factor MAX_SCALE_CHANGE_FACTOR of match i's. 0 for a match without neighbours."""
    m = len(pixels)
    if m < 2:
        return torch.zeros(m, dtype=torch.float32, device=pixels.device)
    p = pixels.double()
    p0, p1 = p[:, :2], p[:, 2:]
    log_s = log_scale_ratio(scales.double())
    angle = torch.deg2rad(oris[:, 1].double() - oris[:, 0].double())
    idx = knn_indices(p0.T[None], NEIGHBORS + 1)[0]  # (M, k + 1), itself among them
    v = p0[idx] - p0[:, None]  # (M, k + 1, 2)
    s, c, n = log_s.exp()[:, None], torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    predicted = p1[:, None] + s[..., None] * torch.stack(
        [c * v[..., 0] - n * v[..., 1], n * v[..., 0] + c * v[..., 1]], -1
    )
    error = (predicted - p1[idx]).norm(dim=-1)
    turn = torch.remainder(angle[idx] - angle[:, None] + torch.pi, 2 * torch.pi) - torch.pi
    agree = (
        (error < MAX_RELATIVE_ERROR * s * v.norm(dim=-1))
        & (turn.abs() < math.radians(MAX_ORIENTATION_CHANGE_DEG))
        & ((log_s[idx] - log_s[:, None]).abs() < math.log(MAX_SCALE_CHANGE_FACTOR))
    )
    other = idx != torch.arange(m, device=idx.device)[:, None]
    return ((agree & other).sum(1) / other.sum(1).clamp(min=1)).float()


def adalam_decision(kpts0, kpts1, nn, ratio, mutual, scales0, scales1, oris0, oris1, size0, size1) -> torch.Tensor:
    """(N0, 2) the "adalam" channels of the nearest-neighbour match of every keypoint of
    image 0 (arguments as mgnet_hloc.adalam.filter_nearest_neighbors'): 1 where AdaLAM with
    HLoc's settings accepts it, else 0, and its confidence score."""
    device = torch.as_tensor(kpts0).device
    adalam = hloc_filter(str(device))
    accepted, score = filter_nearest_neighbors(
        adalam, kpts0, kpts1, nn, ratio, mutual, scales0, scales1, oris0, oris1, size0, size1
    )
    return torch.stack([accepted.float(), score.float()], -1).to(device)


ADALAM_FEATURE_KEYS = ("keypoints", *KEYPOINT_FEATURES, "image_size")  # per image, beside the descriptors
ADALAM_FEATURES = tuple(f"{k}{i}" for k in ADALAM_FEATURE_KEYS for i in (0, 1))


def adalam_from_features(features: Mapping, nearest_neighbors, what: str) -> torch.Tensor:
    """(N0, 2) adalam_decision of every keypoint of image 0 from a pair's per-keypoint
    ADALAM_FEATURES (keypoints in pixels, SIFT scales and oris, image sizes (w, h)) and the
    nearest neighbours (nn, ratio, mutual) of its descriptors
    (nearest_neighbors_with_side_information). A missing or bad feature is a BadInputError
    naming it (`what` says who needs them)."""
    missing = [k for k in ADALAM_FEATURES if features.get(k) is None]
    if missing:
        raise BadInputError(
            f"{what} need AdaLAM's decision, built from {', '.join(ADALAM_FEATURES)}; "
            f"{', '.join(missing)} not given. HLoc's SIFT writes the scales and oris."
        )
    nn = nearest_neighbors[0]
    values = {k: torch.as_tensor(features[k]).to(nn.device) for k in ADALAM_FEATURES}
    for k in ("scales0", "scales1", "oris0", "oris1"):
        _check(values[k].float(), k, positive=k.startswith("scales"), where="the keypoints")
    return adalam_decision(
        values["keypoints0"],
        values["keypoints1"],
        *nearest_neighbors,
        *(values[k] for k in ("scales0", "scales1", "oris0", "oris1")),
        *(values[f"image_size{i}"].reshape(-1)[:2].tolist() for i in (0, 1)),
    )


# The channels computed from both keypoints' values per match (..., M, 2).
FROM_KEYPOINT_VALUES = {"log_scale_ratio": log_scale_ratio, "orientation_difference": orientation_difference}


def _per_match(matches: torch.Tensor, values0, values1, name: str) -> torch.Tensor:
    """(M, 2) values of both keypoints of each match from the per-keypoint (N0,), (N1,)."""
    out = []
    for i, values in enumerate((values0, values1)):
        values = torch.as_tensor(values).to(matches.device).reshape(-1)
        n = int(matches[:, i].max()) + 1 if len(matches) else 0
        if len(values) < n:
            raise BadInputError(f"{name}{i} has {len(values)} values, but the matches index keypoint {n - 1}.")
        out.append(values.float()[matches[:, i]])
    return torch.stack(out, -1)


def _check(values: torch.Tensor, name: str, positive: bool = False, where: str = "the matched keypoints") -> None:
    """BadInputError naming `name` for non-finite (or, positive: non-positive) values."""
    bad = ~torch.isfinite(values) | ((values <= 0) if positive else torch.zeros_like(values, dtype=torch.bool))
    if bad.any():
        what = "non-finite or non-positive" if positive else "non-finite"
        raise BadInputError(f"{name} holds {int(bad.sum())} {what} value(s) among {where}.")


def _nearest_neighbor_side(matches: torch.Tensor, desc0, desc1) -> dict[str, torch.Tensor]:
    """ratio and mutual (M,) of matches that are each the nearest neighbour of their
    keypoint of image 0, and "nearest_neighbors": (nn, ratio, mutual) of every keypoint of
    image 0 (nearest_neighbors_with_side_information)."""
    desc0 = torch.as_tensor(desc0).float().to(matches.device)
    desc1 = torch.as_tensor(desc1).float().to(matches.device)
    nn, ratio, mutual = nearest_neighbors_with_side_information(desc0, desc1)
    if len(matches):
        not_nn = torch.nonzero(nn[matches[:, 0]] != matches[:, 1])[:, 0]
        if len(not_nn):
            k = int(not_nn[0])
            raise BadInputError(
                f"{len(not_nn)} of {len(matches)} matches (e.g. #{k}, {tuple(matches[k].tolist())}) are not the "
                "nearest neighbour of their keypoint of image 0 among the descriptors of image 1: their ratio "
                "and mutual flag are undefined. Pass nearest-neighbour matches, or ratio / mutual by hand."
            )
    return {
        "ratio": ratio[matches[:, 0]],
        "mutual": mutual[matches[:, 0]].float(),
        "nearest_neighbors": (nn, ratio, mutual),
    }


def side_inputs(
    names: Sequence[str], have: Mapping, matches: torch.Tensor | None = None, what: str = "these MGNet weights"
) -> dict[str, torch.Tensor]:
    """{name: (..., M) or (..., M, 2)} of each side input in `names`, from what the caller
    has (module docstring): a channel given by hand is taken as it is, else it is computed
    from the matched keypoints' features. A channel that cannot be built is a
    BadInputError naming it and what it is built from (`what` names whose input it is)."""
    have = {k: v for k, v in have.items() if v is not None}
    device = matches.device if matches is not None else None
    out, computed = {}, {}
    for name in names:
        if name not in SIDE_INFORMATION:
            raise ValueError(f"Unknown side information {name!r}; known: {list(SIDE_INFORMATION)}.")
        if name in have:
            out[name] = torch.as_tensor(have[name])
            continue
        source = FEATURE_SOURCES[name][0]
        per_keypoint = [f"{source}0", f"{source}1"]
        if name == "neighbor_consistency":
            keys = [f"{k}{i}" for k in ("keypoints", *FEATURE_SOURCES[name]) for i in (0, 1)]
            if matches is not None and all(k in have for k in keys):
                per_match = {k: _per_match(matches, have[f"{k}0"], have[f"{k}1"], k) for k in FEATURE_SOURCES[name]}
                pixels = torch.cat(
                    [torch.as_tensor(have[f"keypoints{i}"]).to(matches.device)[matches[:, i]] for i in (0, 1)], -1
                )
                for key, values in per_match.items():
                    _check(values, key, positive=key == "scales")
                out[name] = neighbor_consistency(pixels, per_match["scales"], per_match["oris"])
                continue
            raise BadInputError(
                f"{what} take the side input {name!r} (side_information {list(names)}), which is built from the "
                f"keypoints and their 'scales' and 'oris' ({', '.join(keys)}); they were not given. HLoc's SIFT "
                "writes them; or use weights without this input."
            )
        if name == "adalam":
            if matches is None or not all(k in have for k in ("descriptors0", "descriptors1")):
                raise BadInputError(
                    f"{what} take the side input {name!r} (side_information {list(names)}), AdaLAM's decision on "
                    "the nearest neighbours of the descriptors (descriptors0, descriptors1), which were not given."
                )
            if not computed:
                computed = _nearest_neighbor_side(matches, have["descriptors0"], have["descriptors1"])
            needs = f"{what}, which take the side input {name!r},"
            out[name] = adalam_from_features(have, computed["nearest_neighbors"], needs)[matches[:, 0]]
            continue
        if source == "descriptors":
            if matches is not None and all(k in have for k in per_keypoint):
                if not computed:
                    computed = _nearest_neighbor_side(matches, have["descriptors0"], have["descriptors1"])
                out[name] = computed[name]
                continue
        else:
            if MATCH_SOURCES[name] in have:
                values = torch.as_tensor(have[MATCH_SOURCES[name]]).float()
            elif matches is not None and all(k in have for k in per_keypoint):
                values = _per_match(matches, have[per_keypoint[0]], have[per_keypoint[1]], source)
            else:
                values = None
            if values is not None:
                _check(values, source, positive=source == "scales")
                out[name] = FROM_KEYPOINT_VALUES[name](values)
                continue
        raise BadInputError(
            f"{what} take the side input {name!r} (side_information {list(names)}), which is built from the "
            f"keypoints' {source!r} ({' and '.join(per_keypoint)}); they were not given"
            + ("." if source == "descriptors" else ". HLoc's SIFT writes them; or use weights without this input.")
        )
    if device is not None:
        out = {k: v.to(device) for k, v in out.items()}
    return out
