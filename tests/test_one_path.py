"""One path from features to kept matches: on a real pair, every entry point that runs MGNet
keeps exactly the same matches at the same precision (HLoc's matcher call, match_features'
file, filter_matches, eval_pose's MGNet methods, training validation's keep rule)."""

import numpy as np
import pytest
import torch

from mgnet_hloc import extract_features, filter_matches, io, load_model
from mgnet_hloc import match_features as mf
from mgnet_hloc.evaluation.eval_pose import confs as eval_confs, evaluate_pair, pairs_from_strecha
from mgnet_hloc.matcher import MGNetMatcher, keep_mask, mgnet_outputs
from mgnet_hloc.nearest_neighbor import match_nearest_neighbor, matches0_to_pairs

pytestmark = [pytest.mark.shared_data, pytest.mark.slow]
SIFT = {**extract_features.confs["sift-4096"], "model": {**extract_features.confs["sift-4096"]["model"]}}
SIFT["model"]["max_keypoints"] = 1024  # enough matches to decide on, a few seconds per image


@pytest.fixture(scope="module")
def real_pair(tmp_path_factory):
    """fountain-P11 0004 / 0005 (a validation scene): its PosedPair and the features file."""
    from shared_data import strecha_scene

    scene = strecha_scene("fountain-P11")
    pair = next(p for p in pairs_from_strecha(scene, 60.0) if (p.name0, p.name1) == ("0004.jpg", "0005.jpg"))
    path = tmp_path_factory.mktemp("one_path") / "feats.h5"
    feats = {
        n: extract_features.extract_sift(extract_features.read_image(scene / "images" / n), SIFT)
        for n in (pair.name0, pair.name1)
    }
    io.write_features(path, feats)
    return pair, path


def _pair_data(matcher: MGNetMatcher, feats: list[dict]) -> dict:
    """The features the matcher reads, as HLoc's match_features passes them, without the batch axis."""
    return {
        f"{k}{i}": torch.from_numpy(np.asarray(f[k], np.float32))
        for i, f in enumerate(feats)
        for k in matcher.feature_keys
    }


@pytest.mark.parametrize("precision", ["fp32", "auto"])
@pytest.mark.parametrize("conf_name, method", [("mgnet", "MGNet+RANSAC"), ("mgnet+adalam", "MGNet+AdaLAM")])
def test_every_entry_point_keeps_the_same_matches(real_pair, tmp_path, monkeypatch, precision, conf_name, method):
    pair, path = real_pair
    monkeypatch.setattr(mf, "NUM_WORKERS", 0)
    feats = [io.read_features(path, n) for n in (pair.name0, pair.name1)]
    model = load_model("default", device="cpu")
    options = {**mf.confs[conf_name]["model"], "device": "cpu", "precision": precision}
    del options["name"]
    matcher = MGNetMatcher(options)
    data = _pair_data(matcher, feats)
    by_hloc = matches0_to_pairs(matcher({k: v[None] for k, v in data.items()})["matches0"][0]).numpy()
    assert len(by_hloc) > 100  # a real decision: many matches kept

    conf = {**mf.confs[conf_name], "model": {**mf.confs[conf_name]["model"], "device": "cpu", "precision": precision}}
    (tmp_path / "pairs.txt").write_text(f"{pair.name0} {pair.name1}\n")
    matches_path = mf.main(conf, tmp_path / "pairs.txt", path, matches=tmp_path / "matches.h5")
    by_file, _ = io.read_matches(matches_path, pair.name0, pair.name1)
    np.testing.assert_array_equal(by_file, by_hloc)

    # eval_pose inside HLoc's setting: the stored keypoints and the guessed pinhole
    eval_conf = {**eval_confs["default"], "mgnet_intrinsics": "guessed", "mgnet_precision": precision}
    result = evaluate_pair(pair, *feats, [method], model, eval_conf)
    assert result["methods"][method]["kept"] == len(by_hloc)
    if conf_name == "mgnet":
        putative, keep = result["mgnet_matches"]
        np.testing.assert_array_equal(putative[keep], by_hloc)

        # filter_matches on the same putative (mutual nearest neighbour) matches
        mutual = match_nearest_neighbor(feats[0]["descriptors"], feats[1]["descriptors"], mutual_check=True)
        np.testing.assert_array_equal(mutual, putative)
        keep, scores = filter_matches(feats[0], feats[1], mutual, None, None, model=model, precision=precision)
        np.testing.assert_array_equal(mutual[keep], by_hloc)

        # training validation's rule on the network's scores of that input
        prepared = matcher.correspondences(data)
        net_scores = mgnet_outputs(model, [prepared.corr], matcher.autocast_dtype)[0]["scores"]
        np.testing.assert_array_equal(net_scores.numpy(), scores)
        np.testing.assert_array_equal(mutual[keep_mask(net_scores, model.conf["keep_threshold"]).numpy()], by_hloc)
