"""filter_matches and MGNetMatcher: one normalization + scoring path, HLoc's outputs.
A randomly initialised network (load_model(None)) stands in for trained weights."""

import numpy as np
import pytest
import torch

from mgnet_hloc import filter_matches, load_model, save_checkpoint
from mgnet_hloc.geometry import guess_intrinsics, normalize_keypoints
from mgnet_hloc.matcher import MGNetMatcher, normalized_correspondences

K0 = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
K1 = np.array([[800.0, 0, 300.0], [0, 800.0, 200.0], [0, 0, 1]])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return load_model(None, device="cpu")


def _problem(n0=40, n1=30, m=20, seed=0):
    rs = np.random.RandomState(seed)
    kpts0 = rs.rand(n0, 2) * [640, 480]
    kpts1 = rs.rand(n1, 2) * [640, 480]
    matches = np.stack([rs.permutation(n0)[:m], rs.randint(0, n1, m)], 1)
    return kpts0, kpts1, matches


def test_normalization_is_geometrys():
    kpts0, kpts1, matches = _problem()
    corr = normalized_correspondences(
        torch.from_numpy(kpts0),
        torch.from_numpy(kpts1),
        torch.from_numpy(matches),
        torch.from_numpy(K0),
        torch.from_numpy(K1),
    )
    np.testing.assert_allclose(corr[:, :2].numpy(), normalize_keypoints(kpts0[matches[:, 0]], K0), atol=1e-6)
    np.testing.assert_allclose(corr[:, 2:].numpy(), normalize_keypoints(kpts1[matches[:, 1]], K1), atol=1e-6)


def test_filter_matches_shapes_threshold_and_empty(model):
    kpts0, kpts1, matches = _problem()
    keep, scores = filter_matches(kpts0, kpts1, matches, K0, K1, model=model, threshold=-1.0)
    assert keep.shape == scores.shape == (20,) and keep.dtype == bool and scores.dtype == np.float32
    assert keep.all() and ((scores >= 0) & (scores <= 1)).all()
    threshold = float(np.median(scores))
    keep_t, scores_t = filter_matches(kpts0, kpts1, matches, K0, K1, model=model, threshold=threshold)
    np.testing.assert_allclose(scores_t, scores, atol=1e-6)
    np.testing.assert_array_equal(keep_t, scores > threshold)
    keep0, scores0 = filter_matches(kpts0, kpts1, np.zeros((0, 2), int), K0, K1, model=model)
    assert keep0.shape == scores0.shape == (0,)


def test_guessed_intrinsics_need_the_image_size(model):
    kpts0, kpts1, matches = _problem(m=12)
    size = (640, 480)
    guessed = filter_matches(
        kpts0, kpts1, matches, None, None, model=model, threshold=-1, image_size0=size, image_size1=size
    )[1]
    explicit = filter_matches(
        kpts0, kpts1, matches, guess_intrinsics(*size), guess_intrinsics(*size), model=model, threshold=-1
    )[1]
    np.testing.assert_allclose(guessed, explicit, atol=1e-6)
    with pytest.raises(ValueError, match="image size"):
        filter_matches(kpts0, kpts1, matches, None, K1, model=model)
    with pytest.raises(ValueError, match="outside the keypoints"):
        filter_matches(kpts0, kpts1, matches + [0, 100], K0, K1, model=model)


def test_matcher_outputs_hloc_format_and_agrees_with_filter(model, tmp_path):
    weights = save_checkpoint(tmp_path / "random.pt", model, metadata={"note": "random init"})
    matcher = MGNetMatcher(
        {"weights": str(weights), "threshold": -1.0, "device": "cpu", "precision": "fp32"}
    )  # filter_matches below at the same precision
    rs = np.random.RandomState(1)
    n0, n1 = 25, 20
    desc1 = rs.randn(16, n1).astype(np.float32)
    desc0 = np.concatenate([desc1[:, rs.permutation(n1)], rs.randn(16, n0 - n1)], 1).astype(np.float32)
    desc0 /= np.linalg.norm(desc0, axis=0)
    desc1 /= np.linalg.norm(desc1, axis=0)
    kpts0, kpts1, _ = _problem(n0, n1)
    data = {
        "keypoints0": torch.from_numpy(kpts0).float()[None],
        "keypoints1": torch.from_numpy(kpts1).float()[None],
        "descriptors0": torch.from_numpy(desc0)[None],
        "descriptors1": torch.from_numpy(desc1)[None],
        "image_size0": torch.tensor([[640, 480]]),
        "image_size1": torch.tensor([[640, 480]]),
        "intrinsics0": torch.from_numpy(K0)[None],
        "intrinsics1": torch.from_numpy(K1)[None],
    }
    out = matcher(data)
    m0, s0 = out["matches0"], out["matching_scores0"]
    assert m0.shape == s0.shape == (1, n0) and m0.dtype == torch.long
    valid = m0[0] > -1
    assert valid.sum() == n1  # threshold -1 keeps every mutual NN match (the n1 permuted ones)
    pairs = np.stack([np.nonzero(valid.numpy())[0], m0[0][valid].numpy()], 1)
    assert (desc0[:, pairs[:, 0]] * desc1[:, pairs[:, 1]]).sum(0).min() > 0.999
    _, scores = filter_matches(
        kpts0.astype(np.float32),
        kpts1.astype(np.float32),
        pairs,
        K0,
        K1,
        model=matcher.model,
        threshold=-1,
        precision="fp32",
    )
    np.testing.assert_allclose(s0[0][valid].numpy(), scores, atol=1e-5)
    assert (s0[0][~valid] == 0).all()
    # a threshold above every score keeps nothing
    matcher.conf["threshold"] = float(scores.max())
    assert (matcher(data)["matches0"] == -1).all()


def test_matcher_rejects_unknown_options():
    with pytest.raises(ValueError, match="Unknown MGNetMatcher options.*thresh"):
        MGNetMatcher({"weights": None, "thresh": 0.3})


def test_bad_arrays_are_refused_naming_the_argument(model):
    """Issue 10 case 1: no reshaping of what does not fit, no silent garbage."""
    kpts0, kpts1, matches = _problem(m=12)
    cases = [
        ((kpts0, kpts1, matches.T), r"matches must have shape \(M, 2\).*\(2, 12\)"),
        ((kpts0, kpts1, np.c_[matches, matches[:, :1]]), r"matches must have shape \(M, 2\).*\(12, 3\)"),
        ((np.c_[kpts0, kpts0[:, :1]], kpts1, matches), r"kpts0 must have shape \(N, 2\).*\(40, 3\)"),
        ((kpts0, kpts1, matches + 0.4), "matches must hold integer indices.*float64"),
        ((kpts0, kpts1.reshape(-1), matches), r"kpts1 must have shape \(N, 2\)"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            filter_matches(*args, K0, K1, model=model)
    for threshold in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="threshold must be finite"):
            filter_matches(kpts0, kpts1, matches, K0, K1, model=model, threshold=threshold)


def test_non_finite_and_far_keypoints_are_named(model):
    """Issue 10 cases 1-2: NaN / inf / 1e30 keypoints never give scores."""
    kpts0, kpts1, matches = _problem(m=12)
    bad = kpts0.copy()
    bad[matches[3, 0]] = np.nan
    with pytest.raises(ValueError, match=r"kpts0 holds 1 NaN or inf keypoint"):
        filter_matches(bad, kpts1, matches, K0, K1, model=model)
    bad[matches[3, 0]] = 1e30
    with pytest.raises(ValueError, match="correspondence.*focal lengths off the optical axis.*#3"):
        filter_matches(bad, kpts1, matches, K0, K1, model=model)
    with pytest.raises(ValueError, match="kpts0: 1 keypoint.*far outside the 640x480 image"):
        filter_matches(bad, kpts1, matches, None, None, model=model, image_size0=(640, 480), image_size1=(640, 480))


def test_singular_intrinsics_are_named(model):
    """Issue 10 case 9: a singular K is refused by name, not a raw linalg.inv error."""
    kpts0, kpts1, matches = _problem(m=12)
    singular = K1.copy()
    singular[2] = 0
    with pytest.raises(ValueError, match="Intrinsics K1 are singular"):
        filter_matches(kpts0, kpts1, matches, K0, singular, model=model)
    with pytest.raises(ValueError, match="Intrinsics K0 holds 1 NaN"):
        filter_matches(kpts0, kpts1, matches, np.where(K0 == 500.0, np.nan, K0), K1, model=model)


def test_matcher_refuses_bad_input_naming_the_key(model, tmp_path):
    """Issue 10 cases 1-2 and 9 through MGNetMatcher."""
    matcher = MGNetMatcher({"weights": None, "device": "cpu"})
    rs = np.random.RandomState(0)
    data = {
        "keypoints0": torch.rand(1, 20, 2) * 100,
        "keypoints1": torch.rand(1, 20, 2) * 100,
        "descriptors0": torch.randn(1, 8, 20),
        "descriptors1": torch.randn(1, 8, 20),
        "image_size0": torch.tensor([[100, 100]]),
        "image_size1": torch.tensor([[100, 100]]),
    }
    assert matcher(data)["matches0"].shape == (1, 20)
    bad = {**data, "keypoints1": data["keypoints1"].clone()}
    bad["keypoints1"][0, rs.randint(20), 0] = float("inf")
    with pytest.raises(ValueError, match="keypoints1 holds 1 NaN or inf keypoint"):
        matcher(bad)
    with pytest.raises(ValueError, match=r"descriptors0 must have shape \(1, D, 20\)"):
        matcher({**data, "descriptors0": torch.randn(1, 8, 19)})
    with pytest.raises(ValueError, match="keypoints0: 20 keypoint.*far outside"):
        matcher({**data, "keypoints0": data["keypoints0"] * 1e28})
    with pytest.raises(ValueError, match="Intrinsics intrinsics1 are singular"):
        matcher({**data, "intrinsics1": torch.zeros(1, 3, 3, dtype=torch.float64)})
    with pytest.raises(ValueError, match="MGNetMatcher threshold must be finite"):
        MGNetMatcher({"weights": None, "threshold": float("nan")})
