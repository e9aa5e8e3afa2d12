"""Synthetic training pairs and the shared collate."""

import numpy as np
import pytest
import torch

from mgnet_hloc.training.data import INLIER_THRESHOLD, collate_pairs, PairCollator
from mgnet_hloc.training.data.synthetic import (
    OUTLIER_KINDS,
    SyntheticPairs,
    SyntheticValidationSet,
    pair_rng,
    sample_pair,
)
from mgnet_hloc.geometry import essential_from_pose, skew, symmetric_epipolar_distance_np
from mgnet_hloc.poses import rotation_angle_deg


@pytest.fixture(scope="module")
def pairs():
    return [sample_pair(pair_rng(7, i), 500) for i in range(24)]


def test_shapes_and_dtypes(pairs):
    item = pairs[0]
    assert item["correspondences"].shape == (500, 4) and item["correspondences"].dtype == np.float32
    assert item["epipolar_distance"].shape == (500,) and item["epipolar_distance"].dtype == np.float32
    for key in ("E", "R", "K0", "K1"):
        assert item[key].shape == (3, 3) and item[key].dtype == np.float32
    assert item["t"].shape == (3,) and item["t"].dtype == np.float32
    assert item["outlier_kind"].shape == (500,)
    assert np.isfinite(item["correspondences"]).all()


def test_pose_and_essential_are_consistent(pairs):
    for item in pairs:
        R, t = item["R"].astype(np.float64), item["t"].astype(np.float64)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(R) > 0
        assert rotation_angle_deg(R, np.eye(3)) <= 60.0 + 1e-3
        assert abs(np.linalg.norm(t) - 1) < 1e-5
        np.testing.assert_allclose(item["E"], skew(t) @ R, atol=1e-5)


def test_labels_match_geometry(pairs):
    for item in pairs:
        c = item["correspondences"]
        d = symmetric_epipolar_distance_np(c[:, :2], c[:, 2:], essential_from_pose(item["R"], item["t"]))
        np.testing.assert_allclose(item["epipolar_distance"], d, rtol=1e-3, atol=1e-9)
        # Keypoints lie inside their images.
        for side, (K, size) in enumerate([(item["K0"], item["image_size0"]), (item["K1"], item["image_size1"])]):
            uv = c[:, 2 * side : 2 * side + 2] @ K[:2, :2].T + K[:2, 2]
            assert (uv >= -1e-2).all() and (uv <= size - 1 + 1e-2).all()
        # True matches (noise 0.5-1.5 px) are inliers nearly always; wrong matches mostly not.
        true = item["outlier_kind"] < 0
        labelled = item["epipolar_distance"] < INLIER_THRESHOLD
        if true.any():
            assert labelled[true].mean() > 0.97
        if (~true).sum() > 50:
            assert labelled[~true].mean() < 0.5


def test_inlier_ratio_varies_widely(pairs):
    ratios = np.array([(p["epipolar_distance"] < INLIER_THRESHOLD).mean() for p in pairs])
    assert ratios.min() < 0.2 and ratios.max() > 0.4 and ratios.max() < 0.75
    kinds = np.concatenate([p["outlier_kind"] for p in pairs])
    assert set(np.unique(kinds)) == set(range(-1, len(OUTLIER_KINDS)))


def test_determinism_by_seed():
    a = sample_pair(pair_rng(3, 5), 300)
    b = sample_pair(pair_rng(3, 5), 300)
    c = sample_pair(pair_rng(4, 5), 300)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["correspondences"], c["correspondences"])


def test_stream_is_worker_independent():
    ds = SyntheticPairs(seed=1, num_correspondences=64, length=6)
    single = [item["correspondences"] for item in ds]
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    multi = [item["correspondences"].numpy() for item in loader]
    assert len(single) == len(multi) == 6
    key = lambda a: a.tobytes()  # noqa: E731
    assert sorted(map(key, single)) == sorted(map(key, multi))
    assert len(set(map(key, single))) == 6


def test_validation_set_fixed():
    a, b = (
        SyntheticValidationSet(3, seed=9, num_correspondences=50),
        SyntheticValidationSet(3, seed=9, num_correspondences=50),
    )
    assert len(a) == 3 and a[2]["name"] == "synthetic-9-2"
    np.testing.assert_array_equal(a[1]["correspondences"], b[1]["correspondences"])


def _item(n, value=0.0):
    corr = np.arange(4 * n, dtype=np.float32).reshape(n, 4) + value
    return {
        "correspondences": corr,
        "epipolar_distance": corr[:, 0] * 1e-6,
        "E": np.eye(3),
        "R": np.eye(3),
        "t": np.ones(3),
        "name": f"p{n}",
    }


def test_collate_exact_size():
    g = torch.Generator().manual_seed(0)
    batch = collate_pairs([_item(10), _item(3), _item(0)], 6, generator=g)
    assert batch["correspondences"].shape == (3, 6, 4) and batch["epipolar_distance"].shape == (3, 6)
    assert batch["E"].shape == (3, 3, 3) and batch["name"] == ["p10", "p3", "p0"]
    rows = batch["correspondences"][0]
    assert len({tuple(r.tolist()) for r in rows}) == 6  # subsampled without repeats
    assert set(rows[:, 0].tolist()) <= set(range(0, 40, 4))
    assert {tuple(r.tolist()) for r in batch["correspondences"][1]} == {
        tuple(r) for r in _item(3)["correspondences"].tolist()
    }
    # Distances travel with their correspondences.
    np.testing.assert_allclose(batch["epipolar_distance"][:2], batch["correspondences"][:2, :, 0] * 1e-6)
    assert batch["mask"][0].all() and not batch["mask"][2].any()
    # Repeats are masked out: each of the 3 correspondences of pair 1 counts once.
    assert batch["mask"][1].sum() == 3
    assert {tuple(r.tolist()) for r in batch["correspondences"][1][batch["mask"][1]]} == {
        tuple(r) for r in _item(3)["correspondences"].tolist()
    }
    assert (batch["epipolar_distance"][2] > INLIER_THRESHOLD).all()


def test_collate_zero_padding_keeps_each_pair_alone():
    g = torch.Generator().manual_seed(0)
    batch = collate_pairs([_item(10), _item(3), _item(0)], 6, generator=g, padding="zeros")
    assert batch["correspondences"].shape == (3, 6, 4)
    assert batch["mask"].sum(1).tolist() == [6, 3, 0]
    # the short pair: its own correspondences in order, then zeros; no repeats
    assert batch["correspondences"][1, :3].tolist() == _item(3)["correspondences"].tolist()
    assert not batch["correspondences"][1, 3:].any() and (batch["epipolar_distance"][1, 3:] > INLIER_THRESHOLD).all()
    # no pair reaches N: the batch is as long as its largest pair
    batch = collate_pairs([_item(4), _item(2)], 6, padding="zeros")
    assert batch["correspondences"].shape == (2, 4, 4) and batch["mask"].sum(1).tolist() == [4, 2]
    with pytest.raises(ValueError, match="padding"):
        collate_pairs([_item(4)], 6, padding="mask")


def test_collate_default_size_and_loader():
    batch = collate_pairs([_item(5), _item(2)])
    assert batch["correspondences"].shape == (2, 5, 4)
    loader = torch.utils.data.DataLoader(
        SyntheticPairs(seed=0, num_correspondences=40, length=4), batch_size=2, collate_fn=PairCollator(32)
    )
    batches = list(loader)
    assert len(batches) == 2 and batches[0]["correspondences"].shape == (2, 32, 4)
    assert batches[0]["K0"].shape == (2, 3, 3)


def test_guessed_intrinsics_items():
    """MGNet's input inside HLoc: coordinates normalized by the guessed pinhole; the
    labels and the pose stay the true ones; E relates the new coordinates."""
    from mgnet_hloc.geometry import guess_intrinsics

    true = sample_pair(pair_rng(5, 0), 300)
    guessed = sample_pair(pair_rng(5, 0), 300, {"guessed_intrinsics_probability": 1.0})
    assert true["intrinsics"] == "true" and guessed["intrinsics"] == "guessed"
    np.testing.assert_array_equal(true["epipolar_distance"], guessed["epipolar_distance"])
    np.testing.assert_array_equal(true["R"], guessed["R"])
    G0 = guess_intrinsics(*guessed["image_size0"])
    np.testing.assert_allclose(guessed["K0"], G0, rtol=1e-6)
    # Same pixels either way.
    px_true = true["correspondences"][:, :2] @ true["K0"][:2, :2].T + true["K0"][:2, 2]
    px_guess = guessed["correspondences"][:, :2] * G0[0, 0] + G0[:2, 2]
    np.testing.assert_allclose(px_guess, px_true, atol=1e-2)
    c = guessed["correspondences"].astype(np.float64)
    x0, x1 = np.c_[c[:, :2], np.ones(len(c))], np.c_[c[:, 2:], np.ones(len(c))]
    residual = np.abs(np.einsum("ni,ij,nj->n", x1, guessed["E"].astype(np.float64), x0))
    kind = guessed["outlier_kind"]
    assert (kind == -1).sum() > 10 and (kind == 0).sum() > 10
    assert np.median(residual[kind == -1]) < 0.05 * np.median(residual[kind == 0])
