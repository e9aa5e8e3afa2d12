"""MGNet's training loss: L = L_c + beta * L_e (paper, Eq. loss; CLNet / OANet terms).

L_c: class-balanced binary cross-entropy on the logits of every stage, with CLNet's
adaptive temperature. Our reading of it (CLNet's loss code is not available to us): the
logit of a ground-truth inlier is scaled by exp(-|d - tau| / tau), d its epipolar
distance, tau the label threshold, so that inliers deep inside the threshold must be
predicted with larger margins than those at its edge; outliers keep temperature 1 (a
temperature on them would silence the many obvious outliers).
L_e: symmetric epipolar distance of the ground-truth inliers under the estimated essential
matrix, clamped at `geometric_clamp` (OANet's margin 0.1), averaged over inliers.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from .data import INLIER_THRESHOLD
from ..geometry import symmetric_epipolar_distance

default_conf = {
    "beta": 0.5,
    "inlier_threshold": INLIER_THRESHOLD,
    "geometric_clamp": 0.1,
    "adaptive_temperature": True,
}


def classification_loss(logits: torch.Tensor, distance: torch.Tensor, mask: torch.Tensor, conf: dict) -> torch.Tensor:
    """logits, distance (B, N), mask (B, N) bool -> scalar."""
    tau = conf["inlier_threshold"]
    positive = (distance < tau) & mask
    negative = (~positive) & mask
    n_pos = positive.sum(-1, keepdim=True).clamp(min=1)
    n_neg = negative.sum(-1, keepdim=True).clamp(min=1)
    if conf["adaptive_temperature"]:
        temperature = torch.where(positive, torch.exp(-(distance - tau).abs() / tau), 1.0)
        logits = logits * temperature
    per_item = F.binary_cross_entropy_with_logits(logits, positive.float(), reduction="none")
    # Each pair's inliers and outliers weigh half each (OANet's pos_weight = neg / pos).
    balanced = (per_item * positive).sum(-1) / n_pos[:, 0] + (per_item * negative).sum(-1) / n_neg[:, 0]
    return 0.5 * balanced.mean()


def geometric_loss(
    correspondences: torch.Tensor, essential: torch.Tensor, distance: torch.Tensor, mask: torch.Tensor, conf: dict
) -> torch.Tensor:
    """Clamped epipolar distance of GT inliers under the estimated E; (B, N, 4), (B, 3, 3)."""
    positive = ((distance < conf["inlier_threshold"]) & mask).float()
    residual = symmetric_epipolar_distance(correspondences[..., :2], correspondences[..., 2:], essential)
    residual = residual.clamp(max=conf["geometric_clamp"])
    return ((residual * positive).sum(-1) / positive.sum(-1).clamp(min=1)).mean()


def mgnet_loss(outputs: dict, batch: dict, conf: dict, use_geometric: bool = True) -> dict:
    """Total loss and its terms for a model output and a collated batch."""
    conf = {**default_conf, **conf}
    distance, mask = batch["epipolar_distance"], batch["mask"]
    l_c = sum(classification_loss(lg, distance, mask, conf) for lg in outputs["logits"])
    l_e = geometric_loss(batch["correspondences"], outputs["essential"], distance, mask, conf)
    total = l_c + (conf["beta"] * l_e if use_geometric else 0.0)
    return {"total": total, "classification": l_c.detach(), "geometric": l_e.detach()}
