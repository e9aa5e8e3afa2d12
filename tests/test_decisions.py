"""The default weights' fp32 decisions on a real pair are pinned: a change of the network's
code that moves a keep / reject decision beyond float rounding fails here.

tests/data/fountain-0004-0005-mgnet.npz holds MGNet's input for fountain-P11 0004 / 0005
(SIFT, 1,024 keypoints, mutual nearest neighbours, the default weights' side inputs, the
pinhole guessed from the image size, as HLoc's match_features calls it) and the scores the
default weights gave it in fp32 before the forward was made faster (commit f3ed9a5).
`python tests/test_decisions.py` writes it again from ../shared/data.
"""

from pathlib import Path

import numpy as np
import torch

from mgnet_hloc import load_model
from mgnet_hloc.matcher import mgnet_outputs

FIXTURE = Path(__file__).parent / "data" / "fountain-0004-0005-mgnet.npz"
# Scores this close to the keep threshold may flip with float rounding (another CPU's kernels).
ROUNDING = 1e-4


def test_fp32_decisions_on_a_real_pair_are_unchanged():
    reference = np.load(FIXTURE)
    model = load_model("default", "cpu")
    corr = torch.from_numpy(reference["correspondences"])
    scores = mgnet_outputs(model, [corr])[0]["scores"].numpy()
    threshold = model.conf["keep_threshold"]
    decided = np.abs(reference["scores"] - threshold) > ROUNDING
    assert decided.sum() > 300  # the pin is on a real pair's decisions, not on its rounding band
    np.testing.assert_array_equal(scores[decided] > threshold, reference["scores"][decided] > threshold)
    np.testing.assert_allclose(scores, reference["scores"], atol=ROUNDING)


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
    scores = mgnet_outputs(matcher.model, [corr])[0]["scores"]
    np.savez_compressed(path, correspondences=corr.numpy(), scores=scores.numpy())


if __name__ == "__main__":
    write_fixture()
