"""The matcher confs by name, HLoc's `match_features.confs` layout: "mgnet" (mutual nearest
neighbours filtered by MGNet), its variants, and HLoc's baselines "NN-ratio" (mutual + ratio
0.8), "NN-mutual" and "AdaLAM" (HLoc's "adalam": kornia's AdalamFilter), and the matcher each
conf["model"] builds (match_features, colmap_db)."""

from __future__ import annotations

import torch

from . import validation
from .adalam import AdalamMatcher
from .matcher import MGNetMatcher
from .nearest_neighbor import NearestNeighborMatcher

confs = {
    "mgnet": {
        "output": "matches-mgnet",
        "batch_size": None,  # MGNet pairs per batch; None: BATCH_SIZES of the device
        "model": {"name": "mgnet", **{k: v for k, v in MGNetMatcher.default_conf.items() if k != "device"}},
    },
    "NN-ratio": {
        "output": "matches-NN-mutual-ratio.8",
        "model": {"name": "nearest_neighbor", "do_mutual_check": True, "ratio_threshold": 0.8},
    },
    "NN-mutual": {
        "output": "matches-NN-mutual",
        "model": {"name": "nearest_neighbor", "do_mutual_check": True},
    },
    "AdaLAM": {
        "output": "matches-adalam",
        "model": {"name": "adalam", **{k: v for k, v in AdalamMatcher.default_conf.items() if k != "device"}},
    },
}

# MGNet and AdaLAM together: AdaLAM's accepted matches kept from MGNet score 0.1 up
# (MGNetMatcher's adalam_threshold); AdaLAM's time comes on top of mgnet's (model card)
confs["mgnet+adalam"] = {
    **confs["mgnet"],
    "output": "matches-mgnet-adalam",
    "model": {**confs["mgnet"]["model"], "adalam_threshold": 0.1},
}

# MGNet on planar scenes (docs/homography.md): kept by the network's inlier probability > 0.5
# alone, without the verification by its essential matrix, which a plane leaves ill-posed
# (the rule chosen on the Oxford graf sequence only)
confs["mgnet-planar"] = {
    **confs["mgnet"],
    "output": "matches-mgnet-planar",
    "model": {**confs["mgnet"]["model"], "keep_score": "probability", "threshold": 0.5},
}

# COLMAP's min_num_inliers: a pair is kept when at least 15 of MGNet's kept matches agree with its E
confs["mgnet-gated"] = {
    **confs["mgnet"],
    "output": "matches-mgnet-gated",
    "model": {**confs["mgnet"]["model"], "min_verified_matches": 15},
}

MATCHERS = {"mgnet": MGNetMatcher, "nearest_neighbor": NearestNeighborMatcher, "adalam": AdalamMatcher}
MATCHER_NAMES = {"mgnet": "MGNetMatcher", "nearest_neighbor": "nearest_neighbor", "adalam": "adalam"}  # in messages


def check_model_conf(model_conf: dict) -> dict:
    """A conf["model"] without its name, checked as its matcher checks it: a name of MATCHERS,
    no option the matcher lacks (ValueError naming them), without building the matcher."""
    name = model_conf.get("name")
    if name not in MATCHERS:
        raise ValueError(f"Unknown matcher {name!r}; known: {sorted(MATCHERS)}.")
    options = {k: v for k, v in model_conf.items() if k != "name"}
    validation.with_defaults(options, MATCHERS[name].default_conf, MATCHER_NAMES[name])
    return options


def build_matcher(model_conf: dict) -> torch.nn.Module:
    """The matcher of a conf["model"] (a name of MATCHERS), in eval mode."""
    options = check_model_conf(model_conf)
    return MATCHERS[model_conf["name"]](options).eval()
