"""Binary features (issue 33): OpenCV's ORB and AKAZE in HLoc's layout (uint8 descriptors, scales from
the keypoint size, oris from its angle, in SIFT's convention), Hamming nearest neighbours,
and MGNetMatcher's putative matches selecting them by the descriptors' dtype."""

import cv2
import numpy as np
import pytest
import torch

from mgnet_hloc import extract_features
from mgnet_hloc.io import features_for_writing
from mgnet_hloc.matcher import putative_matches
from mgnet_hloc.nearest_neighbor import (
    hamming_distances,
    hamming_matches0,
    hamming_neighbors_with_side_information,
    nearest_neighbors_with_side_information,
)
from mgnet_hloc.side_information import orientation_difference

ORB = extract_features.confs["orb-4000"]


def _texture(size=(360, 480), seed=0):
    rs = np.random.RandomState(seed)
    image = cv2.GaussianBlur(rs.rand(*size).astype(np.float32), (0, 0), 2.0)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


def _brute_force_hamming(d0, d1):
    bits0 = np.unpackbits(d0.T, axis=1).astype(int)
    bits1 = np.unpackbits(d1.T, axis=1).astype(int)
    return (bits0[:, None] != bits1[None]).sum(-1)


@pytest.mark.parametrize("conf_name, num_bytes", [("orb-4000", 32), ("akaze-4000", 61)])
def test_scales_and_orientations_on_a_rotated_scaled_copy(conf_name, num_bytes):
    conf = extract_features.confs[conf_name]
    image = _texture()
    h, w = image.shape
    angle, scale = 30.0, 1.25  # p1 = s R(angle) p0 in image coordinates (x towards y), as SIFT's oris
    M = cv2.getRotationMatrix2D((w / 2, h / 2), -angle, scale)
    copy = cv2.warpAffine(image, M, (w, h))
    f0, f1 = extract_features.extract(image, conf), extract_features.extract(copy, conf)
    assert f0["descriptors"].dtype == np.uint8 and f0["descriptors"].shape == (num_bytes, len(f0["keypoints"]))
    assert len(f0["keypoints"]) > 300 and np.all(f0["scales"] > 0)
    matches0, _ = hamming_matches0(*(torch.from_numpy(f["descriptors"]) for f in (f0, f1)), 0.8)
    i = np.nonzero(matches0.numpy() > -1)[0]
    j = matches0.numpy()[i]
    correct = np.linalg.norm(f0["keypoints"][i] @ M[:, :2].T + M[:, 2] - f1["keypoints"][j], axis=1) < 2
    assert correct.sum() > 50
    turn = (f1["oris"][j] - f0["oris"][i] + 180) % 360 - 180
    assert abs(np.median(turn[correct]) - angle) < 2
    ratio = f1["scales"][j] / f0["scales"][i]
    assert abs(np.median(ratio[correct]) - scale) < 0.08
    # the side input MGNet reads: cos, sin of the change of orientation
    diff = orientation_difference(torch.from_numpy(np.stack([f0["oris"][i], f1["oris"][j]], 1)[correct]))
    assert torch.allclose(
        diff.median(0).values.float(), torch.tensor([np.cos(np.radians(30)), 0.5], dtype=torch.float32), atol=0.05
    )


def test_orb_features_are_stored_as_hloc_would():
    feats = extract_features.extract(_texture((120, 160)), ORB)
    datasets, _ = features_for_writing(feats, as_half=True)
    assert datasets["descriptors"].dtype == np.uint8
    assert datasets["keypoints"].dtype == np.float32 and datasets["scales"].dtype == np.float16


def test_akaze_without_opencv_contrib_is_named(monkeypatch):
    monkeypatch.delattr(cv2, "AKAZE_create", raising=False)
    monkeypatch.delattr(cv2, "xfeatures2d", raising=False)
    with pytest.raises(ValueError, match="AKAZE needs OpenCV's contrib modules"):
        extract_features.extract(_texture((120, 160)), extract_features.confs["akaze-4000"])


def test_hamming_nearest_neighbors_equal_brute_force():
    rs = np.random.RandomState(1)
    d0 = rs.randint(0, 256, (32, 60)).astype(np.uint8)
    d1 = np.concatenate([d0[:, :40] ^ (rs.rand(32, 40) < 0.03).astype(np.uint8), rs.randint(0, 256, (32, 30))], 1)
    d1 = d1.astype(np.uint8)
    dist = _brute_force_hamming(d0, d1)
    assert np.array_equal(hamming_distances(torch.from_numpy(d0), torch.from_numpy(d1)).numpy(), dist)
    nn, ratio, mutual = hamming_neighbors_with_side_information(torch.from_numpy(d0), torch.from_numpy(d1))
    order = np.sort(dist, 1)
    assert np.array_equal(nn.numpy(), dist.argmin(1))
    assert np.allclose(ratio.numpy(), order[:, 0] / order[:, 1])
    assert np.array_equal(mutual.numpy(), dist.argmin(0)[dist.argmin(1)] == np.arange(60))
    matches0, _ = hamming_matches0(torch.from_numpy(d0), torch.from_numpy(d1), 0.8, True)
    expected = np.where(mutual.numpy() & (order[:, 0] <= 0.8 * order[:, 1]), dist.argmin(1), -1)
    assert np.array_equal(matches0.numpy(), expected)
    assert (matches0[:40] == torch.arange(40)).all()


def test_putative_matches_select_hamming_by_dtype_and_keep_float_as_it_was():
    conf = {"input_matches": "mutual", "side_information": ("ratio",)}
    rs = np.random.RandomState(2)
    d0, d1 = (torch.from_numpy(rs.randint(0, 256, (32, n)).astype(np.uint8)) for n in (50, 70))
    matches0, side = putative_matches(d0, d1, conf)
    nn, ratio, mutual = hamming_neighbors_with_side_information(d0, d1)
    assert torch.equal(matches0, torch.where(mutual, nn, -1)) and torch.equal(side["ratio"], ratio)
    f0, f1 = (
        torch.nn.functional.normalize(torch.randn(128, n, generator=torch.Generator().manual_seed(n)), dim=0)
        for n in (50, 70)
    )
    matches0, side = putative_matches(f0, f1, conf)
    nn, ratio, mutual = nearest_neighbors_with_side_information(f0, f1)
    assert torch.equal(matches0, torch.where(mutual, nn, -1)) and torch.equal(side["ratio"], ratio)


def test_mgnet_scores_orb_matches_through_its_one_path():
    from mgnet_hloc.evaluation.eval_pose import mgnet_pair_data
    from mgnet_hloc.matcher import MGNetMatcher, mgnet_outputs

    image = _texture((240, 320))
    h, w = image.shape
    copy = cv2.warpAffine(image, cv2.getRotationMatrix2D((w / 2, h / 2), -10, 1.1), (w, h))
    feats = [extract_features.extract(x, ORB) for x in (image, copy)]
    data, _ = mgnet_pair_data(*feats, None, None, "guessed")
    assert data["descriptors0"].dtype == torch.uint8
    matcher = MGNetMatcher({"precision": "fp32"})
    prepared = matcher.correspondences(data)
    nn, _, mutual = hamming_neighbors_with_side_information(data["descriptors0"], data["descriptors1"])
    assert len(prepared.pairs) == int(mutual.sum())
    scores = mgnet_outputs(matcher.model, [prepared.corr])[0]["scores"]
    assert scores.shape == (len(prepared.pairs),) and torch.isfinite(scores).all()


def _exact_binary_pair():
    """Three keypoints in image 0, two in image 1, every byte of a descriptor the same value:
    0x00 and 0xFF in image 0 are a bit a byte from 0x80 and 0x7F in image 1 (Hamming 32), 7 a
    byte from the other one (224); 0x01 (image 0) is nearest to 0x80 by Hamming (64), not
    mutually. The float path on the bytes as numbers (the cast baseline) pairs them otherwise.
    Image 1 lies along x from image 0 (R = I): a match is a ground-truth inlier where both
    keypoints are on the same row, which only the Hamming pairs (0, 0) and (1, 1) are."""
    from mgnet_hloc.evaluation.eval_pose import PosedPair

    def feats(values, rows, x):
        kpts = np.array([[x, r] for r in rows], np.float32)
        desc = np.repeat(np.array(values, np.uint8)[None], 32, 0)
        return {"keypoints": kpts, "descriptors": desc, "image_size": np.array([640, 480], np.float32)}

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pair = PosedPair("a", "b", K, K, np.eye(3), np.array([1.0, 0, 0]))
    return pair, feats([0x00, 0xFF, 0x01], [100, 300, 400], 100), feats([0x80, 0x7F], [100, 300], 300)


def test_eval_pose_baselines_match_binary_descriptors_by_hamming_distance():
    from mgnet_hloc.evaluation.eval_pose import confs, evaluate_pair

    pair, f0, f1 = _exact_binary_pair()
    d0, d1 = (torch.from_numpy(f["descriptors"]) for f in (f0, f1))
    assert np.array_equal(_brute_force_hamming(f0["descriptors"], f1["descriptors"]), [[32, 224], [224, 32], [64, 192]])
    methods = ("NN-ratio", "NN-mutual", "NN-mutual+GT")
    result = evaluate_pair(pair, f0, f1, methods, None, dict(confs["default"]))
    assert result["gt_inliers"] == 2  # all nearest neighbours (0, 0), (1, 1), (2, 0): two on their row
    for method in methods:  # the mutual Hamming pairs (0, 0), (1, 1), ratio 32 / 224, both correct
        assert (result["methods"][method]["kept"], result["methods"][method]["correct"]) == (2, 2), method
    # the one dispatch: nearest_neighbor_matches0 (and match_nearest_neighbor) by dtype, float as before
    from mgnet_hloc.nearest_neighbor import match_nearest_neighbor, nearest_neighbor_matches0

    assert np.array_equal(match_nearest_neighbor(f0["descriptors"], f1["descriptors"], 0.8), [[0, 0], [1, 1]])
    matches0, scores0 = nearest_neighbor_matches0(d0, d1, None, False)
    assert matches0.tolist() == [0, 1, 0] and torch.allclose(scores0, 1 - torch.tensor([32.0, 32, 64]) / 256)
    float_matches0, _ = nearest_neighbor_matches0(d0.float(), d1.float(), None, True)
    assert float_matches0.tolist() == [-1, 0, -1]  # the bytes' similarities as numbers: one wrong pair


def test_eval_pose_adalam_on_orb_is_eval_homographys():
    from mgnet_hloc.evaluation import eval_homography
    from mgnet_hloc.evaluation.eval_pose import adalam_matches0
    from mgnet_hloc.nearest_neighbor import matches0_to_pairs

    image = _texture((240, 320))
    h, w = image.shape
    copy = cv2.warpAffine(image, cv2.getRotationMatrix2D((w / 2, h / 2), -10, 1.1), (w, h))
    f0, f1 = (extract_features.extract(x, ORB) for x in (image, copy))
    pair, _, _ = _exact_binary_pair()
    kept = matches0_to_pairs(adalam_matches0(f0, f1, pair).numpy())
    desc = [torch.from_numpy(f["descriptors"]) for f in (f0, f1)]
    expected = eval_homography.adalam_matches(f0, f1, eval_homography.nearest_neighbors(*desc))
    assert len(kept) > 50 and np.array_equal(kept, expected)


def test_match_features_matches_stored_orb_by_hamming_distance(tmp_path, monkeypatch):
    from mgnet_hloc import io
    from mgnet_hloc import match_features as mf
    from mgnet_hloc.nearest_neighbor import matches0_to_pairs

    monkeypatch.setattr(mf, "NUM_WORKERS", 0)
    image = _texture((240, 320))
    h, w = image.shape
    copy = cv2.warpAffine(image, cv2.getRotationMatrix2D((w / 2, h / 2), -10, 1.1), (w, h))
    feats = {"a.png": extract_features.extract(image, ORB), "b.png": extract_features.extract(copy, ORB)}
    io.write_features(tmp_path / "feats.h5", feats)
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    dataset = mf.FeaturePairsDataset([("a.png", "b.png")], tmp_path / "feats.h5", tmp_path / "feats.h5")
    assert dataset[0]["descriptors0"].dtype == torch.uint8 and dataset[0]["keypoints0"].dtype == torch.float32
    path = mf.main(mf.confs["NN-ratio"], tmp_path / "pairs.txt", tmp_path / "feats.h5", matches=tmp_path / "m.h5")
    stored, _ = io.read_matches(path, "a.png", "b.png")
    expected, _ = hamming_matches0(*(torch.from_numpy(feats[n]["descriptors"]) for n in ("a.png", "b.png")), 0.8)
    assert len(stored) > 50 and np.array_equal(stored, matches0_to_pairs(expected).numpy())
