"""MGNetMatcher's keep_score option: the score a match is kept by, the weights' own (None) or
one of model.KEEP_SCORES of the network's verification and probabilities, decided in the
matcher's one path; match_features' "mgnet-planar" conf (the probability alone > 0.5)."""

import pytest
import torch

from mgnet_hloc import match_features as mf
from mgnet_hloc.matcher import MGNetMatcher
from mgnet_hloc.model import KEEP_SCORES, default_conf, keep_score

PROBABILITY = torch.tensor([0.9, 0.6, 0.4, 0.2])
VERIFICATION = torch.tensor([0.1, 0.8, 0.7, 0.3])


class FixedOutputs(torch.nn.Module):
    """A stand-in for MGNet whose outputs on four correspondences are fixed: its own "scores"
    are the verification (weights of keep_score "verification")."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.conf = {**default_conf, "keep_score": "verification", "keep_threshold": 0.5}

    def forward(self, x, mask=None):
        assert x.shape[:2] == (1, 4)
        return {
            "scores": VERIFICATION[None],
            "probabilities": PROBABILITY[None],
            "verification": VERIFICATION[None],
            "epipolar_distance": torch.zeros(1, 4),
            "essential": torch.zeros(1, 3, 3),
        }


def _pair() -> dict:
    """Four keypoints in each image whose descriptors are one-hot: mutual matches i -> i."""
    kpts = torch.tensor([[10.0, 10], [50, 20], [90, 60], [30, 70]])[None]
    desc = torch.eye(4)[None]
    size = torch.tensor([[100.0, 80]])
    return {"keypoints0": kpts, "keypoints1": kpts + 2, "descriptors0": desc, "descriptors1": desc}, size


@pytest.mark.parametrize("kind", [None, *KEEP_SCORES])
def test_keep_score_decides_the_kept_set_as_model_keep_score_defines_it(kind):
    data, size = _pair()
    data.update(image_size0=size, image_size1=size)
    matcher = MGNetMatcher({"keep_score": kind, "threshold": 0.5, "precision": "fp32"}, model=FixedOutputs())
    out = matcher(data)
    score = VERIFICATION if kind is None else keep_score(kind, VERIFICATION, PROBABILITY)
    expected = torch.where(score > 0.5, torch.arange(4), -1)
    assert torch.equal(out["matches0"][0], expected)
    assert torch.allclose(out["matching_scores0"][0], torch.where(score > 0.5, score, 0.0))
    kept = {None: [1, 2], "verification": [1, 2], "probability": [0, 1], "combined": [1, 2], "adaptive": [0, 1, 2]}
    assert torch.nonzero(expected > -1)[:, 0].tolist() == kept[kind]  # the hand-computed sets


def test_keep_score_is_checked_and_the_planar_conf_is_listed():
    with pytest.raises(ValueError, match="keep_score"):
        MGNetMatcher({"keep_score": "probabilities"}, model=FixedOutputs())
    planar = mf.confs["mgnet-planar"]["model"]
    assert planar["keep_score"] == "probability" and planar["threshold"] == 0.5
    assert mf.confs["mgnet"]["model"]["keep_score"] is None
    matcher = MGNetMatcher({k: v for k, v in planar.items() if k != "name"}, model=FixedOutputs())
    assert (matcher.conf["keep_score"], matcher.conf["threshold"]) == ("probability", 0.5)


@pytest.mark.parametrize(("minimum", "kept"), [(None, [0, 1]), (1, [0, 1]), (2, []), (5, [])])
def test_a_pair_with_too_few_verified_kept_matches_keeps_nothing(minimum, kept):
    """keep_score "probability" keeps 0 and 1; only 1 of them is verified (> 0.5): with
    min_verified_matches 2 or more the pair keeps nothing, and its scores are 0."""
    data, size = _pair()
    data.update(image_size0=size, image_size1=size)
    conf = {"keep_score": "probability", "threshold": 0.5, "precision": "fp32", "min_verified_matches": minimum}
    out = MGNetMatcher(conf, model=FixedOutputs())(data)
    assert torch.nonzero(out["matches0"][0] > -1)[:, 0].tolist() == kept
    if not kept:
        assert not out["matching_scores0"].any()


def test_min_verified_matches_is_checked_and_the_gated_conf_is_listed():
    for bad in (0, 2.5, True, "15"):
        with pytest.raises(ValueError, match="min_verified_matches"):
            MGNetMatcher({"min_verified_matches": bad}, model=FixedOutputs())
    gated = mf.confs["mgnet-gated"]["model"]
    assert gated["min_verified_matches"] == 15 and mf.confs["mgnet"]["model"]["min_verified_matches"] is None
    assert {k: v for k, v in gated.items() if k != "min_verified_matches"} == {
        k: v for k, v in mf.confs["mgnet"]["model"].items() if k != "min_verified_matches"
    }
