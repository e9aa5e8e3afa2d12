"""Nearest-neighbour matching: exact small cases of HLoc's NN semantics."""

import numpy as np
import pytest
import torch

from mgnet_hloc import nearest_neighbor as nn_module
from mgnet_hloc.nearest_neighbor import (
    match_nearest_neighbor,
    nearest_neighbor_matches0,
    nearest_neighbors_with_side_information,
)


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


def _reference_matches0(d0, d1, ratio_threshold, mutual_check):
    """HLoc's matcher written out on the whole similarity matrix (first of equal maxima)."""
    sim = d0.T @ d1

    def nn(s):
        if ratio_threshold:
            values, indices = s.topk(2, dim=1)
            ok = 2 * (1 - values[:, 0]) <= ratio_threshold**2 * 2 * (1 - values[:, 1])
        else:
            values, indices = s.max(dim=1, keepdim=True)
            ok = torch.ones(len(s), dtype=torch.bool)
        return torch.where(ok, indices[:, 0], -1)

    matches0 = nn(sim)
    if mutual_check:
        matches1 = nn(sim.T)
        back = matches1[matches0.clamp(min=0)]
        matches0 = torch.where((matches0 > -1) & (back == torch.arange(len(matches0))), matches0, -1)
    return matches0


def _permuted_descriptors(n: int, gen: torch.Generator) -> torch.Tensor:
    """(6, n) permutations of (5, 4, 3, 2, 1, 0) / 8: equal norms, and every similarity a
    multiple of 1/64, exact in any order of summation, with many ties."""
    values = torch.arange(5, -1, -1).float() / 8
    return torch.stack([values[torch.randperm(6, generator=gen)] for _ in range(n)], 1)


@pytest.mark.parametrize("ratio_threshold", [None, 0.97])
@pytest.mark.parametrize("mutual_check", [False, True])
def test_similarity_blocks_equal_the_whole_matrix(monkeypatch, ratio_threshold, mutual_check):
    # repeated descriptors in both images (equal rows and columns); blocks of 37, 5 and 1 rows
    gen = torch.Generator().manual_seed(0)
    d0 = _permuted_descriptors(37, gen)
    d1 = torch.cat([d0[:, :15], _permuted_descriptors(5, gen), d0[:, 3:6]], 1)
    d0[:, 30:] = d0[:, :7]
    expected = _reference_matches0(d0, d1, ratio_threshold, mutual_check)
    assert (expected > -1).sum() > 5
    for rows in (37, 5, 1):
        monkeypatch.setattr(nn_module, "BLOCK_BYTES", 4 * 23 * rows)
        matches0, _ = nearest_neighbor_matches0(d0, d1, ratio_threshold, mutual_check)
        assert matches0.tolist() == expected.tolist(), rows


def test_side_information_from_blocks(monkeypatch):
    gen = torch.Generator().manual_seed(1)
    d0 = _permuted_descriptors(40, gen)
    d1 = torch.cat([d0[:, 5:25], _permuted_descriptors(11, gen)], 1)
    expected = nearest_neighbors_with_side_information(d0, d1)
    monkeypatch.setattr(nn_module, "BLOCK_BYTES", 4 * 31 * 3)
    for value, reference in zip(nearest_neighbors_with_side_information(d0, d1), expected):
        assert value.tolist() == reference.tolist()
    mutual = _reference_matches0(d0, d1, None, True)
    assert expected[2].tolist() == (mutual > -1).tolist()
