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
        torch.from_numpy(kpts0), torch.from_numpy(kpts1), torch.from_numpy(matches),
        torch.from_numpy(K0), torch.from_numpy(K1),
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
    guessed = filter_matches(kpts0, kpts1, matches, None, None, model=model, threshold=-1,
                             image_size0=size, image_size1=size)[1]
    explicit = filter_matches(kpts0, kpts1, matches, guess_intrinsics(*size), guess_intrinsics(*size),
                              model=model, threshold=-1)[1]
    np.testing.assert_allclose(guessed, explicit, atol=1e-6)
    with pytest.raises(ValueError, match="image size"):
        filter_matches(kpts0, kpts1, matches, None, K1, model=model)
    with pytest.raises(ValueError, match="outside the keypoints"):
        filter_matches(kpts0, kpts1, matches + [0, 100], K0, K1, model=model)


def test_matcher_outputs_hloc_format_and_agrees_with_filter(model, tmp_path):
    weights = save_checkpoint(tmp_path / "random.pt", model, metadata={"note": "random init"})
    matcher = MGNetMatcher({"weights": str(weights), "threshold": -1.0, "device": "cpu",
                            "precision": "fp32"})  # filter_matches scores in fp32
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
    _, scores = filter_matches(kpts0.astype(np.float32), kpts1.astype(np.float32), pairs, K0, K1,
                               model=matcher.model, threshold=-1)
    np.testing.assert_allclose(s0[0][valid].numpy(), scores, atol=1e-5)
    assert (s0[0][~valid] == 0).all()
    # a threshold above every score keeps nothing
    matcher.conf["threshold"] = float(scores.max())
    assert (matcher(data)["matches0"] == -1).all()


def test_matcher_rejects_unknown_options():
    with pytest.raises(ValueError, match="Unknown MGNetMatcher options.*thresh"):
        MGNetMatcher({"weights": None, "thresh": 0.3})
