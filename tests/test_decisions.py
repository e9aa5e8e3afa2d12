"""The default weights' decisions on a real pair are pinned: a change of the network's code
that moves a keep / reject decision beyond float rounding fails here.

tests/data/fountain-0004-0005-mgnet.npz holds MGNet's input for fountain-P11 0004 / 0005
(SIFT, 1,024 keypoints, mutual nearest neighbours, the default weights' side inputs, the
pinhole guessed from the image size, as HLoc's match_features calls it) and the scores of the
default weights run in fp64, which no CPU's or thread count's rounding moves. The fp32 forward
must give the same scores within ROUNDING on any machine, alone or padded in a batch (before
the eight-point solve was fp64, its fp32 rounding moved 2 of these 347 decisions).
`python tests/test_decisions.py` writes it again from ../shared/data.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from mgnet_hloc import load_model
from mgnet_hloc.matcher import mgnet_outputs

FIXTURE = Path(__file__).parent / "data" / "fountain-0004-0005-mgnet.npz"
# fp32 against fp64: measured within 1e-5 on one and two threads.
ROUNDING = 1e-4


def reference_scores(corr: torch.Tensor) -> np.ndarray:
    """The default weights' scores of one pair's input (M, 4 + s), the network run in fp64."""
    with torch.no_grad():
        return load_model("default", "cpu").double()(corr.double()[None])["scores"][0].numpy()


@pytest.fixture(scope="module")
def reference():
    return np.load(FIXTURE)


def assert_decisions_pinned(scores: np.ndarray, reference) -> None:
    threshold = load_model("default", "cpu").conf["keep_threshold"]
    decided = np.abs(reference["scores"] - threshold) > ROUNDING
    assert decided.sum() > 300  # the pin is on a real pair's decisions, not on its rounding band
    assert ((scores > threshold) == (reference["scores"] > threshold))[decided].all()
    np.testing.assert_allclose(scores, reference["scores"], atol=ROUNDING)


def test_fp64_scores_are_the_pinned_ones(reference):
    scores = reference_scores(torch.from_numpy(reference["correspondences"]))
    np.testing.assert_allclose(scores, reference["scores"], atol=1e-9)


@pytest.mark.parametrize("threads", [1, 2])
def test_fp32_decisions_on_a_real_pair_are_the_pinned_ones(reference, threads):
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        scores = mgnet_outputs(load_model("default", "cpu"), [torch.from_numpy(reference["correspondences"])])
    finally:
        torch.set_num_threads(before)
    assert_decisions_pinned(scores[0]["scores"].numpy(), reference)


def test_fp32_decisions_padded_in_a_batch_are_the_pinned_ones(reference):
    corr = torch.from_numpy(reference["correspondences"])
    longer = torch.cat([corr, corr[:100]])  # the pair is padded to the other pair's length
    scores = mgnet_outputs(load_model("default", "cpu"), [corr, longer])[0]["scores"].numpy()
    assert_decisions_pinned(scores, reference)


def write_fixture(path: Path = FIXTURE) -> None:
    """MGNet's input and fp64 scores of fountain-P11 0004 / 0005 into `path`."""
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
    np.savez_compressed(path, correspondences=corr.numpy(), scores=reference_scores(corr))


if __name__ == "__main__":
    write_fixture()
