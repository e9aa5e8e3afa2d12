"""The default weights' fp32 decisions on a real pair are pinned: a change of the network's
code that moves a keep / reject decision beyond float rounding fails here.

tests/data/fountain-0004-0005-mgnet.npz holds MGNet's input for fountain-P11 0004 / 0005
(SIFT, 1,024 keypoints, mutual nearest neighbours, the default weights' side inputs, the
pinhole guessed from the image size, as HLoc's match_features calls it) and the scores the
default weights gave it in fp32 on one thread before the forward was made faster (commit
f3ed9a5), with the CPU and torch that gave them: there the decisions must be exactly these.
`python tests/test_decisions.py` writes it again from ../shared/data.
"""

from pathlib import Path

import numpy as np
import torch

from mgnet_hloc import load_model
from mgnet_hloc.matcher import mgnet_outputs
from mgnet_hloc.provenance import cpu_model

FIXTURE = Path(__file__).parent / "data" / "fountain-0004-0005-mgnet.npz"
# Scores this close to the keep threshold may flip with float rounding.
ROUNDING = 1e-4


def pinned_scores(corr: torch.Tensor) -> np.ndarray:
    """The default weights' fp32 scores on one thread, as the fixture was made: the reduction
    order of a matrix product, and so its rounding, depends on the threads."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return mgnet_outputs(load_model("default", "cpu"), [corr])[0]["scores"].numpy()
    finally:
        torch.set_num_threads(threads)


def test_fp32_decisions_on_a_real_pair_are_unchanged():
    reference = np.load(FIXTURE)
    scores = pinned_scores(torch.from_numpy(reference["correspondences"]))
    threshold = load_model("default", "cpu").conf["keep_threshold"]
    flipped = (scores > threshold) != (reference["scores"] > threshold)
    if cpu_model() == str(reference["cpu"]) and torch.__version__ == str(reference["torch"]):
        decided = np.abs(reference["scores"] - threshold) > ROUNDING
        assert decided.sum() > 300  # the pin is on a real pair's decisions, not on its rounding band
        assert not flipped[decided].any()
        np.testing.assert_allclose(scores, reference["scores"], atol=ROUNDING)
    else:
        # Another CPU's or torch's kernels round otherwise, and this pair's kNN graphs have
        # near-ties that rounding moves: two threads instead of one, same machine, flip 4 of its
        # 347 decisions and leave the median score within 4e-5.
        assert flipped.mean() <= 0.02
        assert np.median(np.abs(scores - reference["scores"])) <= 1e-3


def write_fixture(path: Path = FIXTURE) -> None:
    """MGNet's input and fp32 scores of fountain-P11 0004 / 0005 into `path`."""
    from shared_data import strecha_scene

    from mgnet_hloc import extract_features
    from mgnet_hloc.matcher import MGNetMatcher

    scene = strecha_scene("fountain-P11")
    sift = extract_features.confs["sift-4096"]
    sift = {**sift, "model": {**sift["model"], "max_keypoints": 1024}}
    names = ("0004.jpg", "0005.jpg")
    feats = [extract_features.extract_sift(extract_features.read_image(scene / "images" / n), sift) for n in names]
    matcher = MGNetMatcher({"device": "cpu", "precision": "fp32"})
    data = {
        f"{k}{i}": torch.from_numpy(np.asarray(f[k], np.float32))
        for i, f in enumerate(feats)
        for k in matcher.feature_keys
    }
    corr = matcher.correspondences(data).corr
    scores = pinned_scores(corr)
    np.savez_compressed(path, correspondences=corr.numpy(), scores=scores, cpu=cpu_model(), torch=torch.__version__)


if __name__ == "__main__":
    write_fixture()
