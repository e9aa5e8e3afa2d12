"""Nearest-neighbour matching: exact small cases of HLoc's NN semantics."""

import numpy as np
import pytest
import torch

from mgnet_hloc.nearest_neighbor import match_nearest_neighbor, nearest_neighbor_matches0


def _unit(*rows):
    d = np.array(rows, dtype=np.float32)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).T  # (D, N)


# image 0: 3 descriptors; image 1: 3 descriptors
D0 = _unit([1, 0, 0], [0, 1, 0], [0.9, 0.1, 0])
D1 = _unit([1, 0.05, 0], [0, 1, 0.3], [0, 0.2, 1])


def test_plain_nn_and_mutual():
    # 0 -> 0, 1 -> 1, 2 -> 0; 1's nearest from image 1's side: 0 -> 0 (0 is closer than 2)
    np.testing.assert_array_equal(match_nearest_neighbor(D0, D1, mutual_check=False), [[0, 0], [1, 1], [2, 0]])
    np.testing.assert_array_equal(match_nearest_neighbor(D0, D1, mutual_check=True), [[0, 0], [1, 1]])


def test_ratio_test_on_distances():
    # d0[0] has two close neighbours (ambiguous), d0[1] one exact match (unambiguous)
    d0 = _unit([1, 0, 0], [0, 0, 1])
    d1 = _unit([1, 0.1, 0], [1, -0.12, 0], [0, 0, 1])
    sim = d0.T @ d1
    dist = 2 * (1 - np.sort(sim[0])[::-1][:2])
    ratio = np.sqrt(dist[0] / dist[1])  # Lowe's ratio of (unsquared) distances
    assert 0.5 < ratio < 1.0
    np.testing.assert_array_equal(
        match_nearest_neighbor(d0, d1, ratio_threshold=ratio - 1e-3, mutual_check=False), [[1, 2]]
    )
    np.testing.assert_array_equal(
        match_nearest_neighbor(d0, d1, ratio_threshold=ratio + 1e-3, mutual_check=False),
        [[0, 0], [1, 2]],
    )


def test_distance_threshold():
    d0 = _unit([1, 0, 0], [1, 1, 0])
    d1 = _unit([1, 0.1, 0])
    # distance of d0[1] to d1[0]: sqrt(2 (1 - cos)) ~ 0.69
    assert len(match_nearest_neighbor(d0, d1, distance_threshold=0.5, mutual_check=False)) == 1
    assert len(match_nearest_neighbor(d0, d1, distance_threshold=0.8, mutual_check=False)) == 2


def test_empty_and_single_descriptor():
    empty = np.zeros((3, 0), np.float32)
    assert match_nearest_neighbor(empty, D1).shape == (0, 2)
    assert match_nearest_neighbor(D0, empty).shape == (0, 2)
    m0, s0 = nearest_neighbor_matches0(torch.from_numpy(D0), torch.from_numpy(empty))
    assert m0.tolist() == [-1, -1, -1] and s0.tolist() == [0, 0, 0]
    # a single descriptor in image 1: the ratio test is skipped (as HLoc does)
    np.testing.assert_array_equal(match_nearest_neighbor(D0, D1[:, :1], ratio_threshold=0.8), [[0, 0]])


def test_torch_in_torch_out_and_scores():
    m = match_nearest_neighbor(torch.from_numpy(D0), torch.from_numpy(D1))
    assert isinstance(m, torch.Tensor) and m.tolist() == [[0, 0], [1, 1]]
    m0, s0 = nearest_neighbor_matches0(torch.from_numpy(D0)[None], torch.from_numpy(D1)[None])
    assert m0.shape == (1, 3) and m0.tolist() == [[0, 1, -1]]
    expected = (float(D0[:, 0] @ D1[:, 0]) + 1) / 2
    assert s0[0, 0].item() == pytest.approx(expected) and s0[0, 2].item() == 0


def test_float16_descriptors_and_shape_errors():
    m = match_nearest_neighbor(D0.astype(np.float16), D1.astype(np.float16))
    np.testing.assert_array_equal(m, [[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="descriptors"):
        match_nearest_neighbor(D0, D1[:2])
