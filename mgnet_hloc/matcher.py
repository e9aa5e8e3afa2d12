"""The matcher-filter: nearest-neighbour SIFT matches scored by MGNet, in HLoc's format.

Putative matches: mutual nearest neighbours without a ratio test by default. OANet,
CLNet and MGNet are trained and evaluated on plain nearest-neighbour SIFT matches (the
ratio test is at most a side input there): the network is the outlier filter, and a
ratio test would first throw away inliers it could have kept (on Strecha's fountain-P11,
mutual-only matches hold 90% of the ground-truth inliers against 74% with ratio 0.8, at a
precision of 0.61 against 0.94 that MGNet is there to raise; ../shared/data/strecha). The
mutual check removes many-to-one matches, which can never all be right, and HLoc applies
it in all its NN baselines. The training data (mgnet_hloc.data, conf "mutual") are built
the same way. Any HLoc NN setting can be chosen instead (conf).

Keypoints are normalized with the cameras' intrinsics K when known (the pipelines pass
them), else with the pinhole of `mgnet_hloc.geometry.guess_intrinsics` (focal 1.2 max(w, h),
principal point at the image center, COLMAP's prior). The data loaders apply the same guess
when training on guessed input (`guessed_intrinsics_probability`); the default weights were
trained on true intrinsics, and on fountain-P11 score as well with the guess (eval_pose
--mgnet_intrinsics guessed: AUC@5 0.931 against 0.919 with the true K, within RANSAC noise).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from . import validation
from .checkpoint import load_model
from .geometry import guess_intrinsics
from .nearest_neighbor import nearest_neighbor_matches0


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


@torch.no_grad()
def score_matches(model: nn.Module, kpts0, kpts1, matches, K0, K1) -> torch.Tensor:
    """MGNet's score (M,) in [0, 1] of each match (M, 2), on the model's device."""
    device = next(model.parameters()).device
    corr = normalized_correspondences(kpts0.to(device), kpts1.to(device), matches.to(device), K0, K1)
    validation.normalized_in_range(corr)
    return model(corr[None])["scores"][0]


class MGNetMatcher(nn.Module):
    """HLoc-shaped matcher: data with keypoints0/1 (1, N, 2), descriptors0/1 (1, D, N),
    image_size0/1 (1, 2) (w, h) and optional intrinsics0/1 (1, 3, 3) -> matches0 (1, N0)
    long (index into image 1 or -1) and matching_scores0 (1, N0) (MGNet's score of the
    kept matches, 0 elsewhere). Bad input (wrong shapes, NaN / inf, keypoints far outside
    the image, a singular K) raises mgnet_hloc.validation.BadInputError naming the key."""

    default_conf = {
        "weights": "default",  # "default", a checkpoint path, or None (untrained)
        "threshold": 0.5,  # keep a match when MGNet's score > threshold
        "do_mutual_check": True,  # nearest-neighbour options, HLoc's names
        "ratio_threshold": None,
        "distance_threshold": None,
        "device": None,  # None: CUDA when available, else CPU
    }

    def __init__(self, conf: dict | None = None):
        super().__init__()
        conf = dict(conf or {})
        unknown = sorted(set(conf) - set(self.default_conf))
        if unknown:
            raise ValueError(f"Unknown MGNetMatcher options {unknown}; known: {sorted(self.default_conf)}.")
        self.conf = {**self.default_conf, **conf}
        self.conf["threshold"] = validation.finite_number(self.conf["threshold"], "MGNetMatcher threshold")
        self.model = load_model(self.conf["weights"], self.conf["device"])

    def putative_matches(self, desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
        """(N0,) NN matches0 of (D, N0) and (D, N1) descriptors with the conf's settings."""
        matches0, _ = nearest_neighbor_matches0(
            desc0, desc1, self.conf["ratio_threshold"], self.conf["do_mutual_check"],
            self.conf["distance_threshold"],
        )
        return matches0

    @torch.no_grad()
    def forward(self, data: dict) -> dict[str, torch.Tensor]:
        if data["keypoints0"].shape[0] != 1:
            raise ValueError("MGNetMatcher matches one pair at a time (batch size 1).")
        validation.pair_features(data)
        device = next(self.model.parameters()).device
        kpts0, kpts1 = data["keypoints0"][0].to(device), data["keypoints1"][0].to(device)
        matches0 = self.putative_matches(data["descriptors0"][0].to(device), data["descriptors1"][0].to(device))
        K0, K1 = (
            intrinsics_or_guess(
                data[f"intrinsics{i}"][0] if f"intrinsics{i}" in data else None,
                data[f"image_size{i}"][0] if f"image_size{i}" in data else None,
                f"intrinsics{i}",
            )
            for i in (0, 1)
        )
        idx0 = torch.nonzero(matches0 > -1)[:, 0]
        pairs = torch.stack([idx0, matches0[idx0]], -1)
        scores = score_matches(self.model, kpts0, kpts1, pairs, K0, K1)
        keep = scores > self.conf["threshold"]
        out_matches = torch.full_like(matches0, -1)
        out_matches[idx0[keep]] = matches0[idx0[keep]]
        out_scores = torch.zeros(matches0.shape, device=device)
        out_scores[idx0[keep]] = scores[keep].float()
        return {"matches0": out_matches[None], "matching_scores0": out_scores[None]}
