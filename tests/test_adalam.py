"""AdaLAM (kornia's AdalamFilter with HLoc's settings) as a matcher, in match_features,
eval_pose and the Aachen pipeline; MGNet and AdaLAM together ("mgnet+adalam"); eval_pose's
LO-RANSAC estimator."""

import json

import h5py
import numpy as np
import pytest
import torch

from mgnet_hloc import io
from mgnet_hloc import match_features as mf
from mgnet_hloc.adalam import AdalamMatcher, filter_nearest_neighbors, hloc_filter
from mgnet_hloc.evaluation.eval_pose import PosedPair, adalam_matches0, confs, evaluate_pair
from mgnet_hloc.matcher import MGNetMatcher, keep_mask, mgnet_outputs, with_adalam_accepted
from mgnet_hloc.model import keep_score
from mgnet_hloc.validation import BadInputError
from mgnet_hloc.poses import estimate_pose_lo_ransac, ransac_pose_errors, relative_pose_error
from pipelines import aachen
from test_eval_pose import K, _posed_features, _rotation

W, H = 640, 480
INLIERS, OUTLIERS = 300, 200


def _similar_pair(angle=30.0, scale=1.5, seed=0):
    """Features of two images (numpy, HLoc's layout): INLIERS keypoints of image 0 rotated by
    `angle` degrees and scaled by `scale` about the center into image 1 (0.5 px noise) with
    consistent scales and orientations and noisy copies of their descriptors, then OUTLIERS
    unrelated keypoints with random descriptors, scales and orientations in each image."""
    rng = np.random.default_rng(seed)
    kp0 = rng.uniform([0, 0], [W, H], (INLIERS, 2))
    a = np.radians(angle)
    A = scale * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    center = np.array([W / 2, H / 2])
    kp1 = (kp0 - center) @ A.T + center + rng.normal(0, 0.5, kp0.shape)
    scales0, oris0 = rng.uniform(1, 6, INLIERS), rng.uniform(-180, 180, INLIERS)
    desc = rng.normal(size=(128, INLIERS))
    views = [
        (kp0, desc, scales0, oris0),
        (kp1, desc + 0.3 * rng.normal(size=desc.shape), scales0 * scale, (oris0 + angle + 180) % 360 - 180),
    ]
    feats = []
    for kp, d, s, o in views:
        d = np.concatenate([d, rng.normal(size=(128, OUTLIERS))], 1)
        feats.append(
            {
                "keypoints": np.concatenate([kp, rng.uniform([0, 0], [W, H], (OUTLIERS, 2))]).astype(np.float32),
                "descriptors": (d / np.linalg.norm(d, axis=0)).astype(np.float32),
                "scores": np.zeros(INLIERS + OUTLIERS, np.float32),
                "scales": np.concatenate([s, rng.uniform(1, 6, OUTLIERS)]).astype(np.float32),
                "oris": np.concatenate([o, rng.uniform(-180, 180, OUTLIERS)]).astype(np.float32),
                "image_size": np.array([W, H]),
            }
        )
    return feats


def _batch(feats):
    return {
        f"{k}{i}": torch.from_numpy(np.asarray(v, np.float32))[None] for i, f in enumerate(feats) for k, v in f.items()
    }


def _correct(matches0):
    """Kept matches and those of them that pair an inlier with its own twin."""
    kept = torch.nonzero(matches0 > -1)[:, 0]
    return len(kept), int(((kept < INLIERS) & (matches0[kept] == kept)).sum())


def test_adalam_keeps_the_locally_consistent_matches():
    data = _batch(_similar_pair())
    out = AdalamMatcher()(data)
    assert out["matches0"].shape == out["matching_scores0"].shape == (1, INLIERS + OUTLIERS)
    assert out["matches0"].dtype == torch.long
    kept, correct = _correct(out["matches0"][0])
    assert correct >= 0.95 * INLIERS and kept - correct <= 5
    scores = out["matching_scores0"][0]
    assert ((scores > 0) == (out["matches0"][0] > -1)).all() and (scores <= 1).all()
    # the local models read the orientations: shuffled, no neighbourhood agrees with its seed
    shuffled = {
        **data,
        "oris1": data["oris1"][:, torch.randperm(INLIERS + OUTLIERS, generator=torch.Generator().manual_seed(0))],
    }
    assert _correct(AdalamMatcher()(shuffled)["matches0"][0])[0] < 0.2 * INLIERS


def _first(feats, n):
    """The features of an image's first n keypoints."""
    return {k: v if k == "image_size" else v[:, :n] if k == "descriptors" else v[:n] for k, v in feats.items()}


def test_adalam_on_images_with_at_most_one_keypoint():
    feats = _similar_pair()
    for n0, n1 in ((0, 50), (1, 50), (50, 0)):
        few = [_first(f, n) for f, n in zip(feats, (n0, n1))]
        out = AdalamMatcher()(_batch(few))
        assert out["matches0"].shape == (1, n0) and (out["matches0"] == -1).all()


def test_adalam_rejects_unknown_options_and_missing_inputs():
    with pytest.raises(ValueError, match="Unknown adalam options \\['ratio'\\]"):
        AdalamMatcher({"ratio": 0.8})
    data = _batch(_similar_pair())
    del data["scales1"]
    with pytest.raises(ValueError, match="scales1"):
        AdalamMatcher()(data)


@pytest.fixture
def no_worker_processes(monkeypatch):
    monkeypatch.setattr(mf, "NUM_WORKERS", 0)  # starting workers costs more than these tiny runs


def test_match_features_adalam_writes_hloc_matches(tmp_path, no_worker_processes):
    feats = _similar_pair()
    io.write_features(tmp_path / "feats.h5", {"db/a.jpg": feats[0], "query/b.jpg": feats[1]})
    (tmp_path / "pairs.txt").write_text("query/b.jpg db/a.jpg\ndb/a.jpg query/b.jpg\n")
    path = mf.main(mf.confs["AdaLAM"], tmp_path / "pairs.txt", "feats", tmp_path)
    assert path == tmp_path / "feats_matches-adalam_pairs.h5"
    with h5py.File(path, "r") as fd:
        assert list(fd) == ["query-b.jpg"] and list(fd["query-b.jpg"]) == ["db-a.jpg"]
        assert fd["query-b.jpg/db-a.jpg/matches0"].dtype == np.int16
        assert fd["query-b.jpg/db-a.jpg/matching_scores0"].dtype == np.float16
    # float16 scales and orientations in the file: the matches of the direct call on them
    half = [io.features_for_writing(f)[0] for f in feats[::-1]]
    expected = AdalamMatcher()(_batch(half))["matches0"][0].numpy()
    matches, _ = io.read_matches(path, "query/b.jpg", "db/a.jpg")
    np.testing.assert_array_equal(matches, np.stack([np.nonzero(expected > -1)[0], expected[expected > -1]], 1))
    assert len(matches) >= 0.95 * INLIERS


def test_match_features_adalam_refuses_features_without_scales(tmp_path, no_worker_processes):
    feats = _similar_pair()
    no_oris = {k: v for k, v in feats[1].items() if k != "oris"}
    io.write_features(tmp_path / "feats.h5", {"a.jpg": feats[0], "b.jpg": no_oris})
    (tmp_path / "pairs.txt").write_text("a.jpg b.jpg\n")
    with pytest.raises(ValueError, match=r"feats.h5 has no 'oris' for 1 image\(s\) \(e.g. 'b.jpg'\).*'adalam'"):
        mf.main(mf.confs["AdaLAM"], tmp_path / "pairs.txt", tmp_path / "feats.h5", matches=tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()
    mf.main(mf.confs["NN-mutual"], tmp_path / "pairs.txt", tmp_path / "feats.h5", matches=tmp_path / "m.h5")


def test_a_dask_task_reads_the_scales_too(tmp_path):
    feats = _similar_pair()
    io.write_features(tmp_path / "feats.h5", {"a.jpg": feats[0], "b.jpg": feats[1]})
    path = tmp_path / "feats.h5"
    stats = mf.match_chunk(mf.confs["AdaLAM"], [("a.jpg", "b.jpg")], path, path, tmp_path / "m.h5")
    assert stats["done"] == 1 and stats["skipped"] == []


def test_keep_mask_takes_adalams_matches_from_the_lower_threshold():
    scores = torch.tensor([0.9, 0.3, 0.05, 0.6, 0.2])
    adalam = torch.tensor([False, True, True, False, False])
    assert keep_mask(scores, 0.5).tolist() == [True, False, False, True, False]
    assert keep_mask(scores, 0.5, adalam, 0.1).tolist() == [True, True, False, True, False]


def test_mgnet_adalam_keeps_mgnets_matches_and_adalams_above_its_threshold(no_worker_processes, tmp_path):
    feats = _similar_pair()
    data = _batch(feats)
    assert mf.build_matcher(mf.confs["mgnet+adalam"]["model"]).conf["adalam_threshold"] == 0.1
    # MGNet keeps every inlier of this easy pair at its own threshold: a strict one leaves some to AdaLAM
    conf = {**mf.confs["mgnet+adalam"]["model"], "threshold": 0.995}
    both = mf.build_matcher(conf)
    assert {"scales", "oris"} <= set(mf.matcher_feature_keys(both))
    # by hand: MGNet's scores of the putative matches, AdaLAM's own decision
    plain = MGNetMatcher({"threshold": 0.995})
    prepared = plain.correspondences({k: v[0] for k, v in data.items()})
    assert prepared.adalam_kept is None
    scores = mgnet_outputs(plain.model, [prepared.corr], plain.autocast_dtype)[0]["scores"]
    idx0, matches0 = prepared.pairs.T
    adalam0 = AdalamMatcher()(data)["matches0"][0][idx0]
    expected = (scores > plain.conf["threshold"]) | ((adalam0 == matches0) & (scores > 0.1))
    out = both(data)
    kept = torch.nonzero(out["matches0"][0] > -1)[:, 0]
    assert kept.tolist() == idx0[expected].tolist()
    assert torch.equal(out["matches0"][0][kept], matches0[expected])
    torch.testing.assert_close(out["matching_scores0"][0][kept], scores[expected].float())
    # AdaLAM adds matches MGNet alone would drop, and the batched path of match_features agrees
    assert expected.sum() > (scores > plain.conf["threshold"]).sum()
    io.write_features(tmp_path / "feats.h5", {"a.jpg": feats[0], "b.jpg": feats[1]})
    (tmp_path / "pairs.txt").write_text("a.jpg b.jpg\n")
    batched = {**mf.confs["mgnet+adalam"], "batch_size": 2, "model": conf}
    path = mf.main(batched, tmp_path / "pairs.txt", tmp_path / "feats.h5", matches=tmp_path / "m.h5")
    matches, _ = io.read_matches(path, "a.jpg", "b.jpg")
    assert matches[:, 0].tolist() == kept.tolist()


def test_mgnet_adalam_names_the_missing_scales():
    feats = [{k: v for k, v in f.items() if k not in ("scales", "oris")} for f in _similar_pair()]
    untrained = MGNetMatcher({"weights": None, "adalam_threshold": 0.1})  # its inputs need no scales
    message = r"adalam_threshold / adalam_non_mutual need AdaLAM's decision.*; scales0, scales1, oris0, oris1 not"
    with pytest.raises(BadInputError, match=message):
        untrained(_batch(feats))
    with pytest.raises(ValueError, match="adalam_threshold"):
        MGNetMatcher({"adalam_threshold": float("nan")})


def _with_sift_frames(feats):
    """_posed_features' features with unit scales and zero orientations (a mild viewpoint change)."""
    return [{**f, "scales": np.ones(len(f["keypoints"])), "oris": np.zeros(len(f["keypoints"]))} for f in feats]


def test_eval_pose_adalam_on_the_features_of_the_other_methods():
    R, t, feats = _posed_features(unrelated=20)
    pair = PosedPair("a", "b", K, K, R, t)
    with pytest.raises(ValueError, match="scales and oris, which the features of 'a' \\(pair a b\\) lack"):
        adalam_matches0(*feats, pair)
    result = evaluate_pair(pair, *_with_sift_frames(feats), ["NN-mutual", "AdaLAM"], None, confs["default"])
    adalam = result["methods"]["AdaLAM"]
    # points spread over 4 m of depth: local affine models explain about half of them, and no outlier
    assert adalam["kept"] == adalam["correct"] >= 30
    assert max(adalam["errors"]) < 0.1


def test_eval_pose_mgnet_adalam_adds_adalams_matches_to_mgnets():
    R, t, feats = _posed_features(unrelated=20)
    feats = _with_sift_frames(feats)
    pair = PosedPair("a", "b", K, K, R, t)
    model = MGNetMatcher().model
    conf = {**confs["default"], "mgnet_threshold": 0.995}
    torch.manual_seed(0)  # AdaLAM's draws: its decision for MGNet+AdaLAM is the first
    result = evaluate_pair(pair, *feats, ["MGNet+RANSAC", "MGNet+AdaLAM", "AdaLAM"], model, conf)
    scores = result["mgnet_scores"]
    final = keep_score(
        model.conf["keep_score"], *(torch.from_numpy(scores[k])[None] for k in ("verification", "probability"))
    )[0]
    matches = scores["matches"]
    feats_t = [{k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in f.items()} for f in feats]
    torch.manual_seed(0)
    accepted, _ = filter_nearest_neighbors(
        hloc_filter(),
        feats_t[0]["keypoints"],
        feats_t[1]["keypoints"],
        *_nearest_neighbors(feats),
        *(feats_t[i][k] for k in ("scales", "oris") for i in (0, 1)),
        *(f["image_size"].tolist() for f in feats),
    )
    expected = keep_mask(final.numpy(), 0.995, accepted.numpy()[matches[:, 0]], 0.1)
    methods = result["methods"]
    assert methods["MGNet+AdaLAM"]["kept"] == expected.sum() > methods["MGNet+RANSAC"]["kept"]


def _noisy_two_view(seed=0):
    """200 normalized correspondences of a known pose, 1.5 px noise, 40 % outliers."""
    rng = np.random.default_rng(seed)
    R, t = _rotation([0.1, 1, 0], 10), np.array([1.0, 0.1, 0.05])
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (200, 3))
    X1 = X @ R.T + t
    x0, x1 = X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:] + rng.normal(0, 1.5 / 420, (200, 2))
    x1[:80] = rng.uniform(-0.5, 0.5, (80, 2))
    return x0, x1, R, t


def test_lo_ransac_recovers_the_pose_and_its_runs_are_seeded_samples():
    x0, x1, R, t = _noisy_two_view()
    R_est, t_est, inliers = estimate_pose_lo_ransac(x0, x1, 1.0 / 420, seed=3)
    assert max(relative_pose_error(R_est, t_est, R, t)) < 2 and inliers[80:].mean() > 0.6 and inliers[:80].sum() <= 3
    assert estimate_pose_lo_ransac(x0[:4], x1[:4], 1.0 / 420) is None
    runs = ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=0, estimator="lo-ransac")
    assert len(runs) == 6 and len(set(runs)) > 1 and max(max(e) for e in runs) < 5
    assert ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=0, estimator="lo-ransac") == runs
    assert ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=1, estimator="lo-ransac") != runs
    with pytest.raises(ValueError, match="Unknown pose estimator 'magsac'"):
        ransac_pose_errors(x0, x1, R, t, 1.0 / 420, estimator="magsac")


def test_eval_pose_lo_ransac_recovers_a_known_relative_pose():
    R, t, feats = _posed_features(unrelated=20)
    pair = PosedPair("a", "b", K, K, R, t)
    conf = {**confs["default"], "estimator": "lo-ransac", "ransac_runs": 3}
    result = evaluate_pair(pair, *feats, ["NN-mutual", "NN-mutual+GT"], None, conf)
    for method in ("NN-mutual", "NN-mutual+GT"):
        assert len(result["methods"][method]["errors"]) == 3 and max(result["methods"][method]["errors"]) < 0.1


@pytest.mark.slow
def test_aachen_demo_reports_adalam(tmp_path):
    out = tmp_path / "outputs"
    assert (
        aachen.cli(
            [
                "--demo_conf",
                "tiny",
                "--export_dir",
                str(out),
                "--matchers",
                "NN-ratio",
                "AdaLAM",
                "mgnet+adalam",
                "--num_covis",
                "2",
                "--num_loc",
                "2",
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert list(report) == ["NN-ratio", "AdaLAM", "mgnet+adalam"] and set(report["AdaLAM"]) == {"day", "night"}
    full = json.loads((out / "report_full.json").read_text())
    assert list(full["weights"]) == ["mgnet+adalam"]  # the weights behind it, by content
    assert full["weights"]["mgnet+adalam"]["sha1"] == aachen.weights_digest("default")
    assert any(line.startswith("| AdaLAM |") for line in (out / "report.md").read_text().splitlines())
    with h5py.File(out / "AdaLAM" / "matches-db.h5", "r") as fd:
        assert len(fd) > 0


def _nearest_neighbors(feats):
    from mgnet_hloc.nearest_neighbor import nearest_neighbors_with_side_information

    return nearest_neighbors_with_side_information(
        *(torch.from_numpy(f["descriptors"]) for f in feats)
    )  # nn, ratio, mutual (N0,)


def _decision(feats, nn, ratio, mutual, per_match=False, seed=0):
    """filter_nearest_neighbors of the pair with HLoc's settings, image 1's values per
    keypoint or (per_match) per match of image 0's keypoints, as the training files hold them."""
    f0, f1 = ({k: torch.from_numpy(np.asarray(v)) for k, v in f.items()} for f in feats)
    ones = (f1["keypoints"][nn], f1["scales"][nn], f1["oris"][nn]) if per_match else None
    k1, s1, o1 = ones or (f1["keypoints"], f1["scales"], f1["oris"])
    index = torch.arange(len(nn)) if per_match else nn
    torch.manual_seed(seed)  # AdaLAM's RANSACs draw from torch's generator
    return filter_nearest_neighbors(
        hloc_filter(), f0["keypoints"], k1, index, ratio, mutual, f0["scales"], s1, f0["oris"], o1, (W, H), (W, H)
    )


def test_adalam_on_our_nearest_neighbours_equals_kornias_match_and_filter():
    """filter_nearest_neighbors on our NN (ratio of distances, mutual flag) accepts exactly
    what the "adalam" matcher (kornia's match_and_filter on the descriptors) accepts, with the
    same confidence scores; the training files' layout (image 1's values per match) too."""
    feats = _similar_pair()
    nn, ratio, mutual = _nearest_neighbors(feats)
    torch.manual_seed(0)
    out = AdalamMatcher()(_batch(feats))
    accepted, score = _decision(feats, nn, ratio, mutual)
    assert torch.equal(accepted, out["matches0"][0] > -1) and accepted.sum() >= 0.95 * INLIERS
    assert torch.equal(out["matches0"][0][accepted], nn[accepted])
    torch.testing.assert_close(score, out["matching_scores0"][0])
    per_match = _decision(feats, nn, ratio, mutual, per_match=True)
    assert torch.equal(per_match[0], accepted) and torch.equal(per_match[1], score)
    # kornia matches nothing with fewer than two keypoints in either image
    few = _decision([_first(feats[0], 50), _first(feats[1], 1)], torch.zeros(50).long(), ratio[:50], mutual[:50])
    assert not few[0].any() and not few[1].any()


def _write_nearest_neighbors(path, feats, nn, ratio, mutual):
    """A training file of one pair holding all its nearest neighbours (image 1's keypoint,
    scale and orientation per match, as the builders write them); returns their pixels."""
    from mgnet_hloc.training.data.oanet import OANetWriter

    pixels = np.concatenate([feats[0]["keypoints"], feats[1]["keypoints"][nn.numpy()]], 1)
    with OANetWriter(path) as writer:
        n = len(nn)
        writer.write(
            "a", pixels / 500, np.zeros(n), np.eye(3), np.ones(3), np.eye(3), np.eye(3), ratio.numpy(),
            mutual.numpy(), (W, H), (W, H), pixels=pixels,
            scales=np.stack([feats[0]["scales"], feats[1]["scales"][nn.numpy()]], 1),
            oris=np.stack([feats[0]["oris"], feats[1]["oris"][nn.numpy()]], 1),
        )  # fmt: skip
    return pixels


def test_adalam_channels_of_the_matcher_equal_the_training_items(tmp_path):
    """The "adalam" side input (accepted 0 / 1, confidence) that the matcher builds from the
    features equals what a training item of the same pair holds (computed on all the file's
    nearest neighbours before the mutual ones are taken), and naming what it lacks."""
    from mgnet_hloc.training.data.oanet import OANetDataset
    from mgnet_hloc.side_information import side_inputs

    feats = _similar_pair()
    nn, ratio, mutual = _nearest_neighbors(feats)
    matches = torch.nonzero(mutual)[:, 0]
    matches = torch.stack([matches, nn[matches]], -1)
    have = {f"{k}{i}": torch.from_numpy(np.asarray(v)) for i, f in enumerate(feats) for k, v in f.items()}
    torch.manual_seed(0)
    channels = side_inputs(["adalam"], have, matches)["adalam"]
    accepted, score = _decision(feats, nn, ratio, mutual)
    assert channels.shape == (len(matches), 2)
    assert torch.equal(channels[:, 0], accepted[matches[:, 0]].float())
    assert torch.equal(channels[:, 1], score[matches[:, 0]])
    _write_nearest_neighbors(tmp_path / "set.h5", feats, nn, ratio, mutual)
    torch.manual_seed(0)
    item = OANetDataset(tmp_path / "set.h5", {"mutual_only": True, "adalam": True})[0]
    np.testing.assert_array_equal(item["adalam"], channels.numpy())
    assert "adalam" not in OANetDataset(tmp_path / "set.h5")[0]  # only for networks that read it
    with pytest.raises(BadInputError, match=r"'adalam'.*image_size0"):
        side_inputs(["adalam"], {k: v for k, v in have.items() if k != "image_size0"}, matches)


def test_mgnet_with_the_adalam_channels_in_the_matcher_and_filter_matches(tmp_path):
    """Weights that take "adalam" get it built by MGNetMatcher (which then reads the
    scales and oris) and by filter_matches from the features; without the scales the error
    names the input."""
    from mgnet_hloc import filter_matches, save_checkpoint
    from mgnet_hloc.model import MGNet

    torch.manual_seed(0)
    weights = save_checkpoint(tmp_path / "adalam.pt", MGNet({"side_information": ["ratio", "adalam"]}))
    matcher = MGNetMatcher({"weights": str(weights), "device": "cpu", "precision": "fp32"})
    model = matcher.model
    assert {"scales", "oris", "image_size"} <= set(matcher.feature_keys)
    feats = _similar_pair()
    torch.manual_seed(1)
    out = matcher(_batch(feats))
    nn, _, mutual = _nearest_neighbors(feats)
    idx = torch.nonzero(mutual)[:, 0]
    matches = torch.stack([idx, nn[idx]], -1).numpy()
    torch.manual_seed(1)
    keep, scores = filter_matches(feats[0], feats[1], matches, None, None, model=model, precision="fp32")
    kept = np.nonzero(out["matches0"][0].numpy() > -1)[0]
    np.testing.assert_array_equal(kept, matches[keep, 0])
    torch.testing.assert_close(out["matching_scores0"][0][kept].numpy(), scores[keep])
    data = _batch(feats)
    del data["scales0"]
    with pytest.raises(BadInputError, match=r"'adalam'.*scales0"):
        matcher(data)


def _with_copies(feats, n=20):
    """The pair with second keypoints 0.5 px beside the first n inliers of image 0 (descriptors
    a little noisier): their nearest neighbour is the inlier's twin, which is not theirs."""
    rng = np.random.default_rng(1)
    copies = np.arange(n)
    f0 = dict(feats[0])
    f0["keypoints"] = np.concatenate([f0["keypoints"], f0["keypoints"][copies] + 0.5]).astype(np.float32)
    d = f0["descriptors"][:, copies] + 0.05 * rng.normal(size=(128, n))
    f0["descriptors"] = np.concatenate([f0["descriptors"], d / np.linalg.norm(d, axis=0)], 1).astype(np.float32)
    for k in ("scales", "oris", "scores"):
        f0[k] = np.concatenate([f0[k], f0[k][copies]])
    return [f0, feats[1]]


def test_with_adalam_accepted_adds_the_nearest_neighbours_adalam_accepts():
    matches0 = torch.tensor([-1, 3, -1, -1, 0])
    decision = torch.tensor([[1.0, 0.7], [0.0, 0.0], [0.0, 0.0], [1.0, 0.2], [1.0, 0.9]])
    nn = torch.tensor([5, 3, 2, 7, 0])
    assert with_adalam_accepted(matches0, decision, nn).tolist() == [5, 3, -1, 7, 0]


def test_mutual_adalam_input_in_the_matcher_eval_pose_and_the_training_items(tmp_path):
    """Weights with input_matches "mutual+adalam" score the mutual nearest neighbours and the
    other ones AdaLAM accepts (here most of the 20 copies), with the mutual flag as a channel:
    in MGNetMatcher (threshold -1: every input match is output), in eval_pose, and in the
    training items of a file holding all of the pair's nearest neighbours."""
    from mgnet_hloc import save_checkpoint
    from mgnet_hloc.training.data.oanet import OANetDataset, OANetWriter
    from mgnet_hloc.model import MGNet
    from mgnet_hloc.training.train import file_conf

    feats = _with_copies(_similar_pair())
    nn, ratio, mutual = _nearest_neighbors(feats)
    accepted, _ = _decision(feats, nn, ratio, mutual, seed=2)
    expected = mutual | accepted
    assert (accepted & ~mutual).sum() >= 10
    torch.manual_seed(0)
    cues = ["ratio", "mutual"]
    weights = save_checkpoint(tmp_path / "w.pt", MGNet({"side_information": cues, "input_matches": "mutual+adalam"}))
    conf = {"weights": str(weights), "threshold": -1.0, "device": "cpu", "precision": "fp32"}
    matcher = MGNetMatcher({**conf, "do_mutual_check": True})  # the mutual check comes before AdaLAM's
    with pytest.raises(ValueError, match="do_mutual_check=False would feed them another kind"):
        MGNetMatcher({**conf, "do_mutual_check": False})
    assert {"scales", "oris", "image_size"} <= set(matcher.feature_keys)
    torch.manual_seed(2)
    out = matcher(_batch(feats))
    assert torch.equal(out["matches0"][0], torch.where(expected, nn, -1))
    data = _batch(feats)
    del data["oris1"]
    with pytest.raises(BadInputError, match=r"input_matches 'mutual\+adalam'.*oris1 not given"):
        matcher(data)
    # eval_pose: the same input matches (AdaLAM's draws seeded alike)
    pair = PosedPair("a", "b", K, K, np.eye(3), np.array([1.0, 0.0, 0.0]))
    torch.manual_seed(2)
    result = evaluate_pair(pair, *feats, ["MGNet+RANSAC"], matcher.model, confs["default"])
    idx0 = torch.nonzero(expected)[:, 0]
    np.testing.assert_array_equal(result["mgnet_matches"][0], torch.stack([idx0, nn[idx0]], -1).numpy())
    # training items: all nearest neighbours in the file, the mutual ones and AdaLAM's taken
    pixels = _write_nearest_neighbors(tmp_path / "set.h5", feats, nn, ratio, mutual)
    n = len(nn)
    torch.manual_seed(2)
    item = OANetDataset(tmp_path / "set.h5", file_conf("mutual+adalam", cues))[0]
    np.testing.assert_array_equal(item["correspondences"], pixels[expected.numpy()] / 500)
    np.testing.assert_array_equal(item["mutual"], mutual[expected].float().numpy())
    assert "adalam" not in item  # not an input of these weights
    with OANetWriter(tmp_path / "bare.h5") as writer:
        writer.write("a", pixels / 500, np.zeros(n), np.eye(3), np.ones(3), np.eye(3), np.eye(3), ratio.numpy())
    with pytest.raises(ValueError, match=r"bare.h5 has no group\(s\) \[.*'scales'.*adalam_accepted"):
        OANetDataset(tmp_path / "bare.h5", file_conf("mutual+adalam", cues))


def test_adalam_non_mutual_adds_the_nearest_neighbours_adalam_accepts_that_mgnet_never_scores():
    """adalam_non_mutual: MGNet's kept mutual matches stay as they are, and the non-mutual
    nearest neighbours that AdaLAM accepts join them with AdaLAM's confidence as score (here
    second keypoints 0.5 px beside 20 inliers of image 0, whose nearest neighbour is the same
    keypoint of image 1); eval_pose's MGNet+AdaLAM keeps the same when the conf says so."""
    feats = _with_copies(_similar_pair())
    nn, ratio, mutual = _nearest_neighbors(feats)
    assert not mutual[INLIERS + OUTLIERS :].all()
    conf = {"weights": None, "threshold": 0.5, "device": "cpu", "precision": "fp32"}
    torch.manual_seed(0)
    plain = MGNetMatcher(conf)
    torch.manual_seed(2)
    base = plain(_batch(feats))
    torch.manual_seed(0)
    adding = MGNetMatcher({**conf, "adalam_non_mutual": True})
    torch.manual_seed(2)
    out = adding(_batch(feats))
    accepted, score = _decision(feats, nn, ratio, mutual, seed=2)  # seeded as the matcher's AdaLAM
    added = accepted & ~mutual
    assert added.sum() >= 10  # most of the copies
    expected = torch.where(added, nn, base["matches0"][0])
    assert torch.equal(out["matches0"][0], expected)
    torch.testing.assert_close(out["matching_scores0"][0], torch.where(added, score, base["matching_scores0"][0]))
    with pytest.raises(ValueError, match="adalam_non_mutual must be True or False"):
        MGNetMatcher({**conf, "adalam_non_mutual": "yes"})


def test_mutual_ratio_input_in_the_matcher_and_the_training_items(tmp_path):
    """Weights with input_matches "mutual+ratio" score the mutual nearest neighbours and the
    other ones whose ratio is at most model.SUPERSET_RATIO (here the 20 copies, whose nearest
    neighbour is their twin's), in MGNetMatcher and in the training items of a file holding
    all of the pair's nearest neighbours; no AdaLAM runs for them."""
    from mgnet_hloc import save_checkpoint
    from mgnet_hloc.training.data.oanet import OANetDataset
    from mgnet_hloc.model import SUPERSET_RATIO, MGNet
    from mgnet_hloc.training.train import file_conf

    feats = _with_copies(_similar_pair())
    nn, ratio, mutual = _nearest_neighbors(feats)
    expected = mutual | (ratio <= SUPERSET_RATIO)
    assert (expected & ~mutual)[INLIERS + OUTLIERS :].sum() == 20 and (~expected).any()
    torch.manual_seed(0)
    cues = ["ratio", "mutual"]
    weights = save_checkpoint(tmp_path / "w.pt", MGNet({"side_information": cues, "input_matches": "mutual+ratio"}))
    matcher = MGNetMatcher({"weights": str(weights), "threshold": -1.0, "device": "cpu", "precision": "fp32"})
    assert not matcher.runs_adalam
    out = matcher(_batch(feats))
    assert torch.equal(out["matches0"][0], torch.where(expected, nn, -1))
    pixels = _write_nearest_neighbors(tmp_path / "set.h5", feats, nn, ratio, mutual)
    item = OANetDataset(tmp_path / "set.h5", file_conf("mutual+ratio", cues))[0]
    np.testing.assert_array_equal(item["correspondences"], pixels[expected.numpy()] / 500)
    np.testing.assert_array_equal(item["mutual"], mutual[expected].float().numpy())
