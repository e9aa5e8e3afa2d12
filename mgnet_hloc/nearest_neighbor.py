"""Nearest-neighbour descriptor matching with HLoc's semantics (torch, CPU or CUDA).

For L2-normalized descriptors (RootSIFT) the similarity is s = d0 . d1 and the squared
distance 2 (1 - s). Ratio test: d(nn1)^2 <= ratio^2 * d(nn2)^2 (Lowe's ratio on distances,
compared squared); distance test: d(nn1)^2 <= threshold^2; mutual check: i -> j and j -> i,
the tests applied in both directions; score (s + 1) / 2. The ratio test is skipped when an
image has a single descriptor, and an image without descriptors matches nothing.
"""

from __future__ import annotations

import numpy as np
import torch

from . import validation


BLOCK_BYTES = 2**21  # similarity rows computed at once on the CPU: they stay in the cache


def _best_similarities(desc0: torch.Tensor, desc1: torch.Tensor, k0: int, k1: int):
    """The k0 (1 or 2) largest similarities desc0[:, i] . desc1[:, j] of each row i, with the
    index of the largest, and the k1 (0, 1 or 2) largest of each column j, with the index of
    the largest, from (D, N0) and (D, N1) descriptors: (N0, k0) values and (N0, 1) indices
    into image 1, (N1, k1) values and (N1, 1) indices into image 0 (None for k1 = 0). The
    index is that of the first of equal maxima. On the CPU the (N0, N1) similarity matrix is
    computed in blocks of rows that fit the cache: a reduction over the rows of the whole
    matrix is slower than the matrix product. The second largest is the maximum once the
    largest is set to -inf, which is faster than topk(2) (docs/benchmarks.md)."""
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    rows = n0 if desc0.device.type != "cpu" else max(1, BLOCK_BYTES // (4 * n1))
    d0, d1 = desc0.float().T.contiguous(), desc1.float().to(desc0.device)
    # the outputs are filled in place: a list of each block's small results, kept while the
    # blocks' large temporaries come and go, fragmented the heap (GBs at 100,000 keypoints)
    row_values = torch.empty(n0, k0, device=d0.device)
    row_indices = torch.empty(n0, 1, dtype=torch.long, device=d0.device)
    col_values = torch.full((k1, n1), float("-inf"), device=d0.device)
    col_indices = torch.zeros(1, n1, dtype=torch.long, device=d0.device)
    for start in range(0, n0, rows):
        sim = d0[start : start + rows] @ d1  # (b, N1)
        stop = start + len(sim)
        values, indices = sim.max(dim=1, keepdim=True)
        row_values[start:stop, :1], row_indices[start:stop] = values, indices
        if k0 == 2:
            row_values[start:stop, 1:] = sim.scatter_(1, indices, float("-inf")).amax(dim=1, keepdim=True)
            sim.scatter_(1, indices, values)  # the block as it was, for the columns
        if k1 == 0:
            continue
        values, indices = sim.max(dim=0, keepdim=True)  # (1, N1), merged with the earlier blocks' best
        if k1 == 2:  # second of two sorted pairs: max(min(a1, b1), max(a2, b2))
            second = sim.scatter_(0, indices, float("-inf")).amax(dim=0, keepdim=True)
            col_values[1:] = torch.maximum(torch.minimum(values, col_values[:1]), torch.maximum(second, col_values[1:]))
        larger = values > col_values[:1]  # strictly: the first of equal maxima stays
        col_values[:1] = torch.where(larger, values, col_values[:1])
        col_indices[larger] = indices[larger] + start
    if k1 == 0:
        return row_values, row_indices, None, None
    return row_values, row_indices, col_values.T, col_indices.T


def _nn_tests(sim_nn: torch.Tensor, ind_nn: torch.Tensor, ratio_threshold, distance_threshold):
    """HLoc's tests on the best (and second best) similarities (N, 1 | 2) of each
    descriptor: (matches (N,) or -1, scores (N,))."""
    dist_nn = 2 * (1 - sim_nn)
    mask = torch.ones(ind_nn.shape[:-1], dtype=torch.bool, device=sim_nn.device)
    if ratio_threshold:
        mask &= dist_nn[..., 0] <= (ratio_threshold**2) * dist_nn[..., 1]
    if distance_threshold:
        mask &= dist_nn[..., 0] <= distance_threshold**2
    matches = torch.where(mask, ind_nn[..., 0], ind_nn.new_tensor(-1))
    scores = torch.where(mask, (sim_nn[..., 0] + 1) / 2, sim_nn.new_tensor(0))
    return matches, scores


def _mutual(matches0: torch.Tensor, matches1: torch.Tensor) -> torch.Tensor:
    """Keep i -> matches0[i] only where matches1[matches0[i]] == i."""
    idx0 = torch.arange(matches0.shape[-1], device=matches0.device)
    back = torch.gather(matches1, -1, matches0.clamp(min=0))
    return torch.where((matches0 > -1) & (back == idx0), matches0, matches0.new_tensor(-1))


def nearest_neighbor_matches0(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    ratio_threshold: float | None = None,
    mutual_check: bool = True,
    distance_threshold: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """HLoc-format NN matches of (..., D, N0) and (..., D, N1) descriptors:
    matches0 (..., N0) long (index into image 1 or -1) and matching_scores0 (..., N0).
    Packed binary (uint8) descriptors are matched by Hamming distance (hamming_matches0):
    the one place where the descriptor type picks the distance."""
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        matches0 = torch.full(desc0.shape[:-2] + (n0,), -1, dtype=torch.long, device=desc0.device)
        return matches0, torch.zeros(matches0.shape, device=desc0.device)
    if desc0.ndim > 2:
        batch = desc0.shape[:-2]
        d0, d1 = desc0.reshape(-1, *desc0.shape[-2:]), desc1.reshape(-1, *desc1.shape[-2:])
        tests = (ratio_threshold, mutual_check, distance_threshold)
        outputs = [nearest_neighbor_matches0(a, b, *tests) for a, b in zip(d0, d1)]
        return tuple(torch.stack(v).reshape(*batch, n0) for v in zip(*outputs))
    if is_binary(desc0):
        return hamming_matches0(desc0, desc1, ratio_threshold, mutual_check, distance_threshold)
    if n0 == 1 or n1 == 1:
        ratio_threshold = None
    k = 2 if ratio_threshold else 1
    row_values, row_indices, col_values, col_indices = _best_similarities(desc0, desc1, k, k if mutual_check else 0)
    matches0, scores0 = _nn_tests(row_values, row_indices, ratio_threshold, distance_threshold)
    if mutual_check:
        matches1, _ = _nn_tests(col_values, col_indices, ratio_threshold, distance_threshold)
        matches0 = _mutual(matches0, matches1)
        scores0 = torch.where(matches0 > -1, scores0, scores0.new_tensor(0))
    return matches0, scores0


def nearest_neighbors_with_side_information(
    desc0: torch.Tensor, desc1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For each of the (D, N0) descriptors of image 0, against (D, N1) of image 1: the
    index (N0,) of its nearest neighbour, Lowe's ratio (N0,) of the distances to the nearest
    and the second-nearest (0 when image 1 has a single descriptor) and whether the match
    is mutual (N0,) bool; on the descriptors' device. Packed binary (uint8) descriptors: by
    Hamming distance (hamming_neighbors_with_side_information)."""
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        empty = torch.zeros(0, device=desc0.device)
        return empty.long(), empty, empty.bool()
    if is_binary(desc0):
        return hamming_neighbors_with_side_information(desc0, desc1)
    top_values, top_indices, _, col_indices = _best_similarities(desc0, desc1, min(2, n1), 1)
    nn = top_indices[:, 0]
    mutual = col_indices[nn, 0] == torch.arange(n0, device=desc0.device)
    return nn, _ratio(top_values), mutual


def nearest_neighbors_and_ratio(desc0: torch.Tensor, desc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest neighbour (N0,) and ratio (N0,) of nearest_neighbors_with_side_information
    for (D, N0), (D, N1) float descriptors, without the search of image 1's rows for the
    mutual flag: the cost of N0 rows when N0 is much smaller than N1."""
    if desc0.shape[-1] == 0 or desc1.shape[-1] == 0:
        empty = torch.zeros(0, device=desc0.device)
        return empty.long(), empty
    top_values, top_indices, _, _ = _best_similarities(desc0, desc1, min(2, desc1.shape[-1]), 0)
    return top_indices[:, 0], _ratio(top_values)


def _ratio(top_values: torch.Tensor) -> torch.Tensor:
    """Lowe's ratio (N,) of the distances from the (N, 2) best similarities (0 for (N, 1))."""
    if top_values.shape[-1] < 2:
        return torch.zeros(len(top_values), device=top_values.device)
    dist = (2 * (1 - top_values)).clamp(min=0).sqrt()
    return dist[:, 0] / dist[:, 1].clamp(min=1e-10)


def matches0_to_pairs(matches0) -> np.ndarray | torch.Tensor:
    """(N0,) matches0 -> (M, 2) index pairs (i, matches0[i]) where matches0[i] > -1."""
    if isinstance(matches0, torch.Tensor):
        idx = torch.nonzero(matches0 > -1)[:, 0]
        return torch.stack([idx, matches0[idx]], -1)
    matches0 = np.asarray(matches0)
    idx = np.nonzero(matches0 > -1)[0]
    return np.stack([idx, matches0[idx]], -1).astype(np.int64)


def match_nearest_neighbor(
    desc0,
    desc1,
    ratio_threshold: float | None = None,
    mutual_check: bool = True,
    distance_threshold: float | None = None,
):
    """(M, 2) index pairs of the NN matches of desc0 (D, N0) and desc1 (D, N1) (Hamming for
    uint8 binary descriptors, nearest_neighbor_matches0); numpy in -> numpy out, torch in ->
    torch out (on the input's device)."""
    as_numpy = not isinstance(desc0, torch.Tensor)
    d0 = torch.from_numpy(np.asarray(desc0)) if as_numpy else desc0
    d1 = torch.from_numpy(np.asarray(desc1)) if as_numpy else desc1.to(d0.device)
    if d0.ndim != 2 or d1.ndim != 2 or d0.shape[0] != d1.shape[0]:
        raise ValueError(f"Expected descriptors (D, N0) and (D, N1), got {tuple(d0.shape)} and {tuple(d1.shape)}.")
    matches0, _ = nearest_neighbor_matches0(d0, d1, ratio_threshold, mutual_check, distance_threshold)
    pairs = matches0_to_pairs(matches0)
    return pairs.cpu().numpy() if as_numpy else pairs


class NearestNeighborMatcher(torch.nn.Module):
    """HLoc's "nearest_neighbor" matcher (same options and outputs): data with
    descriptors0/1 (B, D, N) -> matches0 (B, N0), matching_scores0 (B, N0)."""

    default_conf = {"ratio_threshold": None, "distance_threshold": None, "do_mutual_check": True}

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = validation.with_defaults(conf, self.default_conf, "nearest_neighbor")

    @torch.no_grad()
    def forward(self, data: dict) -> dict[str, torch.Tensor]:
        matches0, scores0 = nearest_neighbor_matches0(
            data["descriptors0"],
            data["descriptors1"],
            self.conf["ratio_threshold"],
            self.conf["do_mutual_check"],
            self.conf["distance_threshold"],
        )
        return {"matches0": matches0, "matching_scores0": scores0}


# Binary descriptors (ORB, AKAZE): packed bits, uint8 (D bytes, N), as OpenCV returns them and
# HLoc would store them. Their nearest neighbours are by Hamming distance; the ratio is that
# of the Hamming distances to the nearest and the second-nearest; the score 1 - d / bits.


def is_binary(desc) -> bool:
    """Whether descriptors are packed binary ones (uint8), matched by Hamming distance."""
    return desc.dtype in (torch.uint8, np.uint8)


def _unpacked_bits(desc: torch.Tensor) -> torch.Tensor:
    """(D, N) uint8 packed bits -> (8 D, N) float32 zeros and ones."""
    shifts = torch.arange(8, dtype=torch.uint8, device=desc.device)
    bits = (desc[:, None, :] >> shifts[None, :, None]) & 1
    return bits.reshape(-1, desc.shape[-1]).float()


def hamming_distances(desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
    """(N0, N1) float32 Hamming distances (exact integers) of (D, N0) and (D, N1) uint8
    packed binary descriptors: |a| + |b| - 2 a . b of the unpacked bits."""
    if desc0.shape[0] != desc1.shape[0]:
        raise ValueError(f"Binary descriptors of {desc0.shape[0]} and {desc1.shape[0]} bytes cannot be matched.")
    b0, b1 = _unpacked_bits(desc0), _unpacked_bits(desc1.to(desc0.device))
    return b0.sum(0)[:, None] + b1.sum(0)[None] - 2 * (b0.T @ b1)


def _hamming_best(desc0: torch.Tensor, desc1: torch.Tensor):
    """Two smallest Hamming distances (N0, 2) of each row (the second inf for a single
    descriptor in image 1) with the index (N0,) of the first of the smallest, and the
    index (N1,) of the first of the smallest of each column."""
    dist = hamming_distances(desc0, desc1)
    k = min(2, dist.shape[1])
    values, indices = dist.topk(k, dim=1, largest=False, sorted=True)
    first = dist.argmin(dim=1)  # the first of equal minima, as the float path
    if k == 1:
        values = torch.cat([values, torch.full_like(values, float("inf"))], 1)
    return values, first, dist.argmin(dim=0)


def hamming_matches0(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    ratio_threshold: float | None = None,
    mutual_check: bool = True,
    distance_threshold: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """nearest_neighbor_matches0 for (D, N0), (D, N1) uint8 binary descriptors by Hamming
    distance: ratio test d1 <= ratio d2, distance test d1 <= distance_threshold (bits),
    mutual check; matches0 (N0,) and scores0 (N0,) 1 - d1 / bits."""
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        return torch.full((n0,), -1, dtype=torch.long, device=desc0.device), torch.zeros(n0, device=desc0.device)
    values, nn, back = _hamming_best(desc0, desc1)
    keep = torch.ones(n0, dtype=torch.bool, device=desc0.device)
    if ratio_threshold and n1 > 1:
        keep &= values[:, 0] <= ratio_threshold * values[:, 1]
    if distance_threshold:
        keep &= values[:, 0] <= distance_threshold
    if mutual_check:
        keep &= back[nn] == torch.arange(n0, device=desc0.device)
    matches0 = torch.where(keep, nn, nn.new_tensor(-1))
    scores0 = torch.where(keep, 1 - values[:, 0] / (8 * desc0.shape[0]), values.new_tensor(0))
    return matches0, scores0


def hamming_neighbors_with_side_information(
    desc0: torch.Tensor, desc1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """nearest_neighbors_with_side_information for uint8 binary descriptors: the Hamming
    nearest neighbour (N0,), the ratio (N0,) of the Hamming distances to the nearest and the
    second-nearest (0 for a single descriptor in image 1; 1 where both are 0) and the mutual
    flag (N0,) bool."""
    n0, n1 = desc0.shape[-1], desc1.shape[-1]
    if n0 == 0 or n1 == 0:
        empty = torch.zeros(0, device=desc0.device)
        return empty.long(), empty, empty.bool()
    values, nn, back = _hamming_best(desc0, desc1)
    if n1 > 1:
        ratio = torch.where(values[:, 1] > 0, values[:, 0] / values[:, 1].clamp(min=1), torch.ones_like(values[:, 0]))
    else:
        ratio = torch.zeros(n0, device=desc0.device)
    mutual = back[nn] == torch.arange(n0, device=desc0.device)
    return nn, ratio, mutual


ROOTSIFT_EPS = 1e-6


def sift_to_rootsift(desc: np.ndarray) -> np.ndarray:
    """(N, 128) SIFT -> RootSIFT, the space SIFT is matched in: L1-normalize, square root,
    L2-normalize (extract_features, colmap_db's COLMAP descriptors)."""
    desc = desc / (np.linalg.norm(desc, ord=1, axis=-1, keepdims=True) + ROOTSIFT_EPS)
    desc = np.sqrt(desc.clip(min=ROOTSIFT_EPS))
    return desc / (np.linalg.norm(desc, axis=-1, keepdims=True) + ROOTSIFT_EPS)
