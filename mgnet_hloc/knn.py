"""The k nearest nodes in feature space (MGNet's explicit graph, the neighbour-consistency
side input), made in chunks of rows so that memory stays linear in the number of nodes."""

from __future__ import annotations

import torch

# Entries made and reduced at once. On the CPU, sized to stay in the cache: kNN similarities
# (4 MiB in fp32) and edge entries (nodes x k x C, at inference; model.EDGE_CHUNK_ENTRIES).
# Elsewhere (CUDA) one size for both that bounds memory (256 MiB of fp32) with few kernel
# launches: a batch of 32 pairs at N = 2048 takes 2 kNN and 3 edge chunks instead of 128 and 192.
KNN_CHUNK_ENTRIES = 2**20
ACCELERATOR_CHUNK_ENTRIES = 2**26


def chunk_entries(device: torch.device, cpu_entries: int) -> int:
    """How many entries to make at once on `device` (cpu_entries on the CPU)."""
    return cpu_entries if device.type == "cpu" else ACCELERATOR_CHUNK_ENTRIES


def knn_indices(x: torch.Tensor, k: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (B, N, min(k, N)) of the nearest nodes of x (B, C, N) in feature space, self
    included. The similarities are a matrix product in the ambient autocast dtype (fp32
    without autocast; `python -m mgnet_hloc.evaluation.benchmark --strecha` measures how many decisions
    bf16 changes). mask (B, N): padded nodes are nobody's neighbour; a node of a pair with
    fewer valid nodes than neighbours repeats its nearest one (the max over neighbours is
    unchanged). The (B, N, N) similarities are computed for chunks of rows of at most
    chunk_entries(KNN_CHUNK_ENTRIES) entries and reduced to their top k at once, so memory is
    O(B N k) + 4 MiB on the CPU (N = 50,000: 10 MiB of indices) and the result is the
    unchunked one."""
    x = x.float()
    # -|f_i - f_j|^2 / 2 = f_i . f_j - |f_j|^2 / 2 - |f_i|^2 / 2; the last term is constant
    # along each row, the others are one product of [f; 1] with [f; -|f|^2 / 2].
    half_sq = -0.5 * (x * x).sum(1, keepdim=True)  # (B, 1, N)
    if mask is not None:  # -inf similarity to padded nodes
        half_sq = half_sq.masked_fill(~mask[:, None, :], float("-inf"))
    rows = torch.cat([x, torch.ones_like(half_sq)], 1).transpose(1, 2)  # (B, N, C + 1)
    cols = torch.cat([x, half_sq], 1)  # (B, C + 1, N)
    b, n = rows.shape[:2]
    k = min(k, n)
    step = max(1, chunk_entries(x.device, KNN_CHUNK_ENTRIES) // (b * n))
    # filled in place: each chunk's small result kept in a list while the chunks' large
    # similarities come and go fragments the heap
    idx = torch.empty(b, n, k, dtype=torch.long, device=x.device)
    padded = torch.empty(b, n, k, dtype=torch.bool, device=x.device) if mask is not None else None
    for i in range(0, n, step):
        values, indices = (rows[:, i : i + step] @ cols).topk(k, dim=-1)
        idx[:, i : i + step] = indices
        if padded is not None:
            padded[:, i : i + step] = values == float("-inf")
    return idx if padded is None else torch.where(padded, idx[..., :1], idx)
