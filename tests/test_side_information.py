"""Side information (descriptor ratio, mutual flag) as input channels, and the input that
weights declare: the matcher and filter_matches build exactly what the weights expect."""

import math

import numpy as np
import pytest
import torch

from mgnet_hloc import filter_matches, save_checkpoint
from mgnet_hloc.training.data import collate_pairs
from mgnet_hloc.matcher import MGNetMatcher, putative_matches
from mgnet_hloc.model import MGNet, model_input
from mgnet_hloc.nearest_neighbor import nearest_neighbor_matches0, nearest_neighbors_with_side_information
from mgnet_hloc.side_information import feature_keys, neighbor_consistency, side_inputs
from mgnet_hloc.training.train import load_initial_weights
from mgnet_hloc.validation import BadInputError


def _descriptors(seed=0, n0=40, n1=30):
    g = torch.Generator().manual_seed(seed)
    d0 = torch.nn.functional.normalize(torch.randn(16, n0, generator=g), dim=0)
    d1 = torch.nn.functional.normalize(torch.randn(16, n1, generator=g), dim=0)
    d1[:, :20] = torch.nn.functional.normalize(d0[:, :20] + 0.05 * torch.randn(16, 20, generator=g), dim=0)
    return d0, d1


def test_nearest_neighbors_with_side_information_by_hand():
    d0 = torch.tensor([[1.0, 0.0, 0.6], [0.0, 1.0, 0.8]])  # (D = 2, N0 = 3)
    d1 = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # (D = 2, N1 = 2)
    nn, ratio, mutual = nearest_neighbors_with_side_information(d0, d1)
    assert nn.tolist() == [0, 1, 1]
    assert mutual.tolist() == [True, True, False]  # image 1's descriptor 1 prefers descriptor 1
    # distances of descriptor 2: sqrt(2 - 2 * 0.8) to its nearest, sqrt(2 - 2 * 0.6) to the second
    np.testing.assert_allclose(ratio.numpy(), [0.0, 0.0, np.sqrt(0.4 / 0.8)], atol=1e-6)
    nn, ratio, mutual = nearest_neighbors_with_side_information(d0, d1[:, :1])
    assert nn.tolist() == [0, 0, 0] and ratio.tolist() == [0, 0, 0]


def test_putative_matches_without_side_information_are_hlocs_nn():
    d0, d1 = _descriptors()
    for input_matches, mutual in (("mutual", True), ("all", False)):
        conf = {"input_matches": input_matches, "side_information": ()}
        matches0, side = putative_matches(d0, d1, conf)
        assert side == {}
        torch.testing.assert_close(matches0, nearest_neighbor_matches0(d0, d1, mutual_check=mutual)[0])
        # with side information: the same matches, and their ratios and flags
        matches0_side, side = putative_matches(d0, d1, {**conf, "side_information": ("ratio",)})
        torch.testing.assert_close(matches0_side, matches0)
        assert side["ratio"].shape == (40,) and side["mutual"].dtype == torch.float32
    ratio_matches, _ = putative_matches(d0, d1, {"input_matches": "mutual", "side_information": ("ratio",)}, 0.8)
    hloc = nearest_neighbor_matches0(d0, d1, ratio_threshold=0.8, mutual_check=False)[0]
    assert ((ratio_matches > -1) <= (hloc > -1)).all()  # one-way ratio test, then mutual


def test_model_input_order_and_missing_side():
    corr = torch.zeros(2, 5, 4)
    x = model_input(corr, ("ratio", "mutual"), ratio=torch.full((2, 5), 0.5), mutual=torch.ones(2, 5))
    assert x.shape == (2, 5, 6) and (x[..., 4] == 0.5).all() and (x[..., 5] == 1).all()
    with pytest.raises(ValueError, match="ratio"):
        model_input(corr, ("ratio",))
    with pytest.raises(ValueError, match=r"\(B, N, 5\)"):
        MGNet({"side_information": ["ratio"]})(corr)
    with pytest.raises(ValueError, match="side_information"):
        MGNet({"side_information": ["ratio", "ratio"]})


def test_zero_initialised_side_channels_reproduce_the_starting_weights(tmp_path):
    torch.manual_seed(0)
    base = MGNet().eval()
    path = save_checkpoint(tmp_path / "base.pt", base)
    extended = MGNet({"side_information": ["ratio", "mutual"]}).eval()
    load_initial_weights(extended, path)
    corr = torch.rand(1, 64, 4) - 0.5
    side = {"ratio": torch.rand(1, 64), "mutual": torch.ones(1, 64)}
    with torch.no_grad():
        expected = base(corr)["scores"]
        got = extended(model_input(corr, ("ratio", "mutual"), **side))["scores"]
    torch.testing.assert_close(got, expected)
    with pytest.raises(ValueError, match="shape"):
        load_initial_weights(MGNet({"channels": 64}), path)


def test_new_input_channels_start_at_zero_matched_by_name(tmp_path):
    """Weights with the ratio into a network that takes the scale and orientation inputs
    first: the ratio's weights move to its new channel, the new channels are zero, and the
    outputs at step 0 are the checkpoint's whatever the new inputs hold."""
    torch.manual_seed(0)
    base = MGNet({"side_information": ["ratio"]}).eval()
    path = save_checkpoint(tmp_path / "ratio.pt", base)
    names = ["log_scale_ratio", "orientation_difference", "ratio"]
    extended = MGNet({"side_information": names}).eval()
    load_initial_weights(extended, path)
    for k in (0, 1):
        old = base.state_dict()[f"iterations.{k}.perceptron.weight"]
        new = extended.state_dict()[f"iterations.{k}.perceptron.weight"]
        assert new.shape[1] == old.shape[1] + 3
        torch.testing.assert_close(new[:, [0, 1, 2, 3, 7]], old[:, :5], rtol=0, atol=0)
        assert (new[:, 4:7] == 0).all()
        if k == 1:  # iteration 2's prior channel, last in both
            torch.testing.assert_close(new[:, -1], old[:, -1], rtol=0, atol=0)
    corr = torch.rand(1, 64, 4) - 0.5
    ratio = torch.rand(1, 64)
    side = {"log_scale_ratio": torch.randn(1, 64), "orientation_difference": torch.randn(1, 64, 2), "ratio": ratio}
    with torch.no_grad():
        expected = base(model_input(corr, ("ratio",), ratio=ratio))["scores"]
        got = extended(model_input(corr, names, **side))["scores"]
    torch.testing.assert_close(got, expected)
    # a checkpoint input the network lacks is never dropped silently
    with pytest.raises(ValueError, match=r"no input channel \['ratio'\]"):
        load_initial_weights(MGNet({"side_information": ["log_scale_ratio"]}), path)


def test_collate_gathers_side_information_with_the_correspondences():
    items = [
        {
            "correspondences": np.arange(12, dtype=np.float32).reshape(3, 4),
            "epipolar_distance": np.zeros(3, np.float32),
            "ratio": np.array([0.1, 0.2, 0.3], np.float32),
            "mutual": np.array([1, 0, 1], np.float32),
        }
    ]
    batch = collate_pairs(items, 3, torch.Generator().manual_seed(0))
    for b in range(3):  # the ratio of each row belongs to its correspondence
        row = int(batch["correspondences"][0, b, 0]) // 4
        assert batch["ratio"][0, b] == pytest.approx([0.1, 0.2, 0.3][row])
        assert batch["mutual"][0, b] == [1, 0, 1][row]


def _pair(seed=0):
    rng = np.random.default_rng(seed)
    kpts0, kpts1 = rng.uniform(0, 640, (40, 2)), rng.uniform(0, 640, (30, 2))
    d0, d1 = _descriptors(seed)
    size = torch.tensor([[640.0, 480.0]])
    return {
        "keypoints0": torch.from_numpy(kpts0)[None].float(),
        "keypoints1": torch.from_numpy(kpts1)[None].float(),
        "descriptors0": d0[None],
        "descriptors1": d1[None],
        "image_size0": size,
        "image_size1": size,
    }


def test_matcher_builds_the_input_the_weights_declare(tmp_path):
    torch.manual_seed(0)
    weights = save_checkpoint(
        tmp_path / "all.pt", MGNet({"side_information": ["ratio", "mutual"], "input_matches": "all"})
    )
    matcher = MGNetMatcher({"weights": str(weights), "threshold": -1.0, "device": "cpu"})
    out = matcher(_pair())
    # every keypoint of image 0 has a nearest neighbour: all NN were scored and kept
    assert (out["matches0"] > -1).all()
    with pytest.raises(ValueError, match="trained on all nearest-neighbour"):
        MGNetMatcher({"weights": str(weights), "do_mutual_check": True})
    mutual = save_checkpoint(tmp_path / "mutual.pt", MGNet())
    out = MGNetMatcher({"weights": str(mutual), "threshold": -1.0, "device": "cpu"})(_pair())
    expected = nearest_neighbor_matches0(_pair()["descriptors0"][0], _pair()["descriptors1"][0])[0]
    torch.testing.assert_close(out["matches0"][0], expected)


def test_filter_matches_asks_for_the_side_information_the_weights_need():
    torch.manual_seed(0)
    model = MGNet({"side_information": ["ratio"]}).eval()
    rng = np.random.default_rng(0)
    kpts = rng.uniform(0, 100, (20, 2))
    matches = np.stack([np.arange(20), np.arange(20)], 1)
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    with pytest.raises(ValueError, match="ratio"):
        filter_matches(kpts, kpts, matches, K, K, model=model)
    keep, scores = filter_matches(kpts, kpts, matches, K, K, model=model, ratio=np.full(20, 0.5))
    assert keep.shape == scores.shape == (20,)


def test_export_writes_the_keep_rule_and_drops_training_state(tmp_path):
    from mgnet_hloc import load_model
    from mgnet_hloc.checkpoint import read_checkpoint
    from mgnet_hloc.training.export import main as export

    torch.manual_seed(0)
    model = MGNet({"side_information": ["ratio"]})
    ckpt = save_checkpoint(tmp_path / "best.pt", model, {"step": 7}, optimizer={"state": {}}, step=7)
    out = export(ckpt, tmp_path / "w.pt", "combined", 0.3, "the commands")
    raw = read_checkpoint(out)
    assert "optimizer" not in raw and raw["metadata"]["made_by"] == "the commands" and raw["metadata"]["step"] == 7
    loaded = load_model(out, "cpu")
    assert loaded.conf["keep_score"] == "combined" and loaded.conf["keep_threshold"] == 0.3
    corr = model_input(torch.rand(1, 30, 4) - 0.5, ("ratio",), ratio=torch.rand(1, 30))
    with torch.no_grad():
        o = loaded(corr)
    torch.testing.assert_close(o["scores"], torch.sqrt(o["verification"] * o["probabilities"]))
    matcher = MGNetMatcher({"weights": str(out), "device": "cpu"})
    assert matcher.conf["threshold"] == 0.3  # the weights' threshold unless one is given
    with pytest.raises(ValueError, match="keep_threshold"):
        export(ckpt, tmp_path / "bad.pt", keep_threshold=1.5)


def test_filter_matches_warns_when_mutual_weights_get_many_to_one_matches(caplog):
    torch.manual_seed(0)
    model = MGNet().eval()
    rng = np.random.default_rng(0)
    kpts = rng.uniform(0, 100, (20, 2))
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    one_to_one = np.stack([np.arange(20), np.arange(20)], 1)
    with caplog.at_level("WARNING", logger="mgnet_hloc"):
        filter_matches(kpts, kpts, one_to_one, K, K, model=model)
        assert "mutual" not in caplog.text
        many_to_one = one_to_one.copy()
        many_to_one[:5, 1] = 0  # five keypoints of image 0 all matched to keypoint 0 of image 1
        filter_matches(kpts, kpts, many_to_one, K, K, model=model)
    assert "4 of 20 matches share a keypoint" in caplog.text and "mutual nearest neighbours" in caplog.text


# --- the SIFT cues AdaLAM uses: log scale ratio and orientation difference ---

CUES = ["ratio", "log_scale_ratio", "orientation_difference"]


def test_channels_of_hand_made_scales_and_orientations():
    matches = torch.tensor([[0, 1], [1, 0], [2, 2]])
    have = {
        "scales0": torch.tensor([1.0, 2.0, 4.0]),
        "scales1": torch.tensor([1.0, 2.0, 2.0]),
        "oris0": torch.tensor([10.0, 170.0, -90.0]),
        "oris1": torch.tensor([200.0, 40.0, -170.0]),
    }
    side = side_inputs(["log_scale_ratio", "orientation_difference"], have, matches)
    # scale1 / scale0: 2 / 1, 1 / 2, 2 / 4
    torch.testing.assert_close(side["log_scale_ratio"], torch.tensor([math.log(2), -math.log(2), -math.log(2)]))
    # ori1 - ori0: 40 - 10, 200 - 170 (= 30, the wrap does not matter), -170 + 90 = -80
    angles = torch.deg2rad(torch.tensor([30.0, 30.0, -80.0]))
    torch.testing.assert_close(side["orientation_difference"], torch.stack([angles.cos(), angles.sin()], -1))
    # the same from both keypoints' values per match (the training files' layout), batched
    per_match = {
        "scales": torch.tensor([[[1.0, 2.0], [2.0, 1.0]]]),
        "oris": torch.tensor([[[10.0, 40.0], [170.0, 200.0]]]),
    }
    batched = side_inputs(["orientation_difference", "log_scale_ratio"], per_match)
    torch.testing.assert_close(batched["log_scale_ratio"], side["log_scale_ratio"][None, :2])
    torch.testing.assert_close(batched["orientation_difference"], side["orientation_difference"][None, :2])
    # into the network input: 4 + 1 + 2 channels in the conf's order
    x = model_input(torch.zeros(3, 4), ("orientation_difference", "log_scale_ratio"), **side)
    assert x.shape == (3, 7)
    torch.testing.assert_close(x[:, 4:6], side["orientation_difference"])
    torch.testing.assert_close(x[:, 6], side["log_scale_ratio"])
    assert MGNet({"side_information": CUES}).input_channels == 8
    assert feature_keys(CUES) == ("descriptors", "scales", "oris") and feature_keys(["log_scale_ratio"]) == ("scales",)


def test_a_missing_or_bad_input_is_named():
    matches = torch.tensor([[0, 0]])
    with pytest.raises(BadInputError, match=r"'orientation_difference'.*'oris' \(oris0 and oris1\)"):
        side_inputs(["log_scale_ratio", "orientation_difference"], {"scales0": [2.0], "scales1": [1.0]}, matches)
    with pytest.raises(BadInputError, match="scales holds 1 non-finite or non-positive"):
        side_inputs(["log_scale_ratio"], {"scales0": [0.0], "scales1": [1.0]}, matches)
    with pytest.raises(BadInputError, match="not the nearest neighbour"):
        d = torch.eye(2)
        side_inputs(["ratio"], {"descriptors0": d, "descriptors1": d}, torch.tensor([[0, 1]]))


def _textured(h=400, w=480, seed=0):
    import cv2

    rs = np.random.RandomState(seed)
    image = cv2.GaussianBlur((rs.rand(h, w) * 255).astype(np.uint8), (0, 0), 3)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)


@pytest.fixture(scope="module")
def rotated_scaled_pair():
    """Real SIFT (ours) of an image and of its copy rotated by +30 degrees (R(a) of
    mgnet_hloc.side_information, in pixels) at scale 0.5, and the map between them."""
    import cv2

    from mgnet_hloc import extract_features
    from mgnet_hloc.training.data.augment import resize_and_rotation

    image = _textured()
    resize, rotate, (w1, h1), (w2, h2) = resize_and_rotation(480, 400, 30.0, 0.5)
    small = cv2.resize(image, (w1, h1), interpolation=cv2.INTER_AREA)
    copy = cv2.warpAffine(small, rotate[:2], (w2, h2), flags=cv2.INTER_LINEAR)
    conf = extract_features.confs["sift"]
    return extract_features.extract_sift(image, conf), extract_features.extract_sift(copy, conf), (rotate @ resize)[:2]


def _mutual_matches_and_correct(pair):
    """Both images' features, their mutual nearest-neighbour matches (M, 2) and which of
    them the map between the images confirms (within 1.5 px)."""
    from mgnet_hloc.training.data.augment import map_points

    feats0, feats1, A = pair
    desc0, desc1 = (torch.from_numpy(f["descriptors"]) for f in (feats0, feats1))
    nn, _, mutual = nearest_neighbors_with_side_information(desc0, desc1)
    matches = torch.stack([torch.arange(len(nn)), nn], -1)[mutual]
    correct = (
        np.linalg.norm(map_points(A, feats0["keypoints"][matches[:, 0]]) - feats1["keypoints"][matches[:, 1]], axis=1)
        < 1.5
    )
    return feats0, feats1, matches, correct


@pytest.mark.slow
def test_correct_matches_of_a_rotated_scaled_copy_have_its_scale_and_rotation(rotated_scaled_pair):
    feats0, feats1, matches, correct = _mutual_matches_and_correct(rotated_scaled_pair)
    assert correct.sum() > 100
    have = {f"{k}{i}": torch.from_numpy(f[k]) for i, f in enumerate((feats0, feats1)) for k in ("scales", "oris")}
    side = side_inputs(["log_scale_ratio", "orientation_difference"], have, matches)
    assert abs(side["log_scale_ratio"][correct].median().item() - math.log(0.5)) < 0.02
    cos, sin = side["orientation_difference"][correct].median(0).values.tolist()
    assert abs(cos - math.cos(math.radians(30))) < 0.01 and abs(sin - math.sin(math.radians(30))) < 0.01


def _cue_model(seed=0):
    """Random weights taking the cues; kept by the inlier probability, a smooth function of
    the input (an untrained network's eight-point E can swing with the last bit of one)."""
    torch.manual_seed(seed)
    return MGNet({"side_information": CUES, "keep_score": "probability"}).eval()


def _hloc_features(pair):
    """The two images' features as HLoc's features.h5 stores them (float16 but keypoints)."""
    feats0, feats1, _ = pair
    return [
        {k: (v if k in ("keypoints", "image_size") else v.astype(np.float16)) for k, v in f.items()}
        for f in (feats0, feats1)
    ]


@pytest.mark.slow
def test_filter_matches_from_hloc_features_equals_the_side_inputs_by_hand(rotated_scaled_pair):
    model = _cue_model()
    f0, f1 = _hloc_features(rotated_scaled_pair)
    desc0, desc1 = (torch.from_numpy(f["descriptors"].astype(np.float32)) for f in (f0, f1))
    nn, ratio, mutual = nearest_neighbors_with_side_information(desc0, desc1)
    matches = torch.stack([torch.arange(len(nn)), nn], -1)[mutual].numpy()
    i, j = matches[:, 0], matches[:, 1]
    angle = np.deg2rad(f1["oris"][j].astype(np.float64) - f0["oris"][i].astype(np.float64))
    by_hand = dict(
        ratio=ratio[mutual].numpy(),
        # torch's float32 log, as the matcher's: the network's kNN graph can tell one bit apart
        log_scale_ratio=torch.from_numpy(f1["scales"][j].astype(np.float32) / f0["scales"][i].astype(np.float32))
        .log()
        .numpy(),
        orientation_difference=np.stack([np.cos(angle), np.sin(angle)], 1),
    )
    sizes = dict(image_size0=f0["image_size"], image_size1=f1["image_size"])
    expected = filter_matches(f0["keypoints"], f1["keypoints"], matches, None, None, model=model, **sizes, **by_hand)[1]
    from_dicts = filter_matches(f0, f1, matches, None, None, model=model)[1]
    np.testing.assert_allclose(from_dicts, expected, atol=1e-5)
    arrays = {f"{k}{n}": f[k] for n, f in enumerate((f0, f1)) for k in ("descriptors", "scales", "oris")}
    from_arrays = filter_matches(f0["keypoints"], f1["keypoints"], matches, None, None, model=model, **sizes, **arrays)
    np.testing.assert_allclose(from_arrays[1], expected, atol=1e-5)
    # the cues count: other orientations give other scores
    turned = filter_matches({**f0, "oris": f0["oris"] + np.float16(90)}, f1, matches, None, None, model=model)[1]
    assert np.abs(turned - expected).max() > 1e-2


@pytest.mark.slow
def test_matcher_builds_the_cues_from_hlocs_data_as_filter_matches(rotated_scaled_pair, tmp_path):
    weights = save_checkpoint(tmp_path / "cues.pt", _cue_model())
    matcher = MGNetMatcher({"weights": str(weights), "threshold": -1.0, "device": "cpu", "precision": "fp32"})
    assert matcher.feature_keys == ("keypoints", "descriptors", "image_size", "scales", "oris")
    f0, f1 = _hloc_features(rotated_scaled_pair)
    data = {f"{k}{i}": torch.from_numpy(np.asarray(f[k])).float()[None] for i, f in enumerate((f0, f1)) for k in f}
    out = matcher(data)
    idx0 = torch.nonzero(out["matches0"][0] > -1)[:, 0]
    matches = np.stack([idx0.numpy(), out["matches0"][0, idx0].numpy()], 1)
    scores = filter_matches(f0, f1, matches, None, None, model=matcher.model, precision="fp32")[1]  # as the matcher
    np.testing.assert_allclose(out["matching_scores0"][0, idx0].numpy(), scores, atol=1e-5)
    without = {k: v for k, v in data.items() if not k.startswith("oris")}
    with pytest.raises(BadInputError, match=r"cues.pt' take the side input 'orientation_difference'"):
        matcher(without)
    with pytest.raises(BadInputError, match=r"scales0 must have shape \(1, \d+\)"):
        matcher({**data, "scales0": data["scales0"][:, :-1]})


def test_filter_matches_names_the_input_it_cannot_build():
    model = _cue_model()
    rng = np.random.default_rng(0)
    kpts = rng.uniform(0, 100, (20, 2))
    matches = np.stack([np.arange(20), np.arange(20)], 1)
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    feats = {"keypoints": kpts, "scales": np.ones(20), "image_size": np.array([100, 100])}
    with pytest.raises(BadInputError, match=r"take the side input 'orientation_difference'.*oris0 and oris1"):
        filter_matches(feats, feats, matches, K, K, model=model, ratio=np.full(20, 0.5))
    with pytest.raises(BadInputError, match=r"oris1 must hold one value per keypoint \(20\)"):
        filter_matches(
            feats, feats, matches, K, K, model=model, ratio=np.full(20, 0.5), oris0=np.zeros(20), oris1=np.zeros(3)
        )
    keep, scores = filter_matches(
        feats, feats, matches, K, K, model=model, ratio=np.full(20, 0.5), oris0=np.zeros(20), oris1=np.zeros(20)
    )
    assert keep.shape == scores.shape == (20,)


def test_shipped_weights_read_the_sift_cues():
    matcher = MGNetMatcher({"device": "cpu"})
    assert matcher.model.conf["side_information"] == (*CUES, "neighbor_consistency")
    assert matcher.feature_keys == ("keypoints", "descriptors", "image_size", "scales", "oris")


def _similar_matches():
    """Six matches on a grid whose image-1 keypoints are image 0's under p -> 2 R(90 deg) p + (100, 50),
    scales doubled and orientations turned by 90 degrees; then match 5 is moved away."""
    p0 = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [20.0, 0.0], [20.0, 10.0]])
    p1 = torch.stack([-2 * p0[:, 1], 2 * p0[:, 0]], -1) + torch.tensor([100.0, 50.0])
    p1[5] += torch.tensor([30.0, -40.0])
    scales = torch.tensor([[1.0, 2.0]]).repeat(6, 1)
    oris = torch.tensor([[15.0, 105.0]]).repeat(6, 1)
    return torch.cat([p0, p1], -1), scales, oris


def test_neighbor_consistency_counts_the_neighbours_that_share_the_similarity():
    pixels, scales, oris = _similar_matches()
    # five neighbours each (fewer than NEIGHBORS): the moved match agrees with nobody, the
    # others with the four unmoved ones
    expected = torch.tensor([0.8, 0.8, 0.8, 0.8, 0.8, 0.0])
    torch.testing.assert_close(neighbor_consistency(pixels, scales, oris), expected)
    # orientation changes more than 30 degrees apart, or scale changes a factor 1.5 apart, disagree
    turned, grown = oris.clone(), scales.clone()
    turned[0, 1] += 35.0
    grown[0, 1] *= 1.6
    for args in ((pixels, scales, turned), (pixels, grown, oris)):
        torch.testing.assert_close(neighbor_consistency(*args), torch.tensor([0.0, 0.6, 0.6, 0.6, 0.6, 0.0]))
    # within the thresholds they agree; a set of one match has no neighbour
    turned[0, 1], grown[0, 1] = 105.0 + 25.0, 2.0 * 1.4
    torch.testing.assert_close(neighbor_consistency(pixels, grown, turned), expected)
    assert neighbor_consistency(pixels[:1], scales[:1], oris[:1]).tolist() == [0.0]


def test_neighbor_consistency_from_keypoints_equals_the_training_items(tmp_path):
    from mgnet_hloc.training.data.oanet import OANetDataset, OANetWriter

    pixels, scales, oris = _similar_matches()
    order = torch.tensor([3, 0, 5, 1, 4, 2])  # keypoints stored in another order than the matches
    matches = torch.stack([order, torch.arange(6)], -1)
    have = {"keypoints0": torch.zeros(6, 2), "keypoints1": pixels[:, 2:], "scales1": scales[:, 1], "oris1": oris[:, 1]}
    have["keypoints0"][order], have["scales0"], have["oris0"] = pixels[:, :2], torch.ones(6), torch.zeros(6)
    have["scales0"][order], have["oris0"][order] = scales[:, 0], oris[:, 0]
    from_keypoints = side_inputs(["neighbor_consistency"], have, matches)["neighbor_consistency"]
    torch.testing.assert_close(from_keypoints, neighbor_consistency(pixels, scales, oris))
    with OANetWriter(tmp_path / "set.h5") as writer:
        K = np.eye(3)
        corr = pixels.numpy() / 100
        writer.write(
            "a",
            corr,
            np.zeros(6),
            np.eye(3),
            np.ones(3),
            K,
            K,
            np.zeros(6),
            np.ones(6),
            pixels=pixels.numpy(),
            scales=scales.numpy(),
            oris=oris.numpy(),
        )
    item = OANetDataset(tmp_path / "set.h5", {"neighbor_consistency": True})[0]
    np.testing.assert_allclose(item["neighbor_consistency"], from_keypoints.numpy())
    assert "neighbor_consistency" not in OANetDataset(tmp_path / "set.h5")[0]  # only for networks that read it
    with pytest.raises(BadInputError, match=r"'neighbor_consistency'.*keypoints0, keypoints1, scales0"):
        side_inputs(["neighbor_consistency"], {k: v for k, v in have.items() if k != "oris1"}, matches)


@pytest.mark.slow
def test_correct_matches_of_a_rotated_scaled_copy_agree_with_their_neighbours(rotated_scaled_pair):
    feats0, feats1, matches, correct = _mutual_matches_and_correct(rotated_scaled_pair)
    have = {
        f"{k}{i}": torch.from_numpy(f[k])
        for i, f in enumerate((feats0, feats1))
        for k in ("keypoints", "scales", "oris")
    }
    consistency = side_inputs(["neighbor_consistency"], have, matches)["neighbor_consistency"].numpy()
    assert np.median(consistency[correct]) > 0.7 and np.median(consistency[~correct]) < 0.1
