"""The k nearest nodes in feature space (MGNet's explicit graph, the neighbour-consistency
side input), made in chunks of rows so that memory stays linear in the number of nodes."""

from __future__ import annotations

import torch
from torch.nn import functional as F

# Entries made and reduced at once. On the CPU, sized to stay in the cache: kNN similarities
# (4 MiB in fp32) and edge entries (nodes x k x C, at inference; model.EDGE_CHUNK_ENTRIES).
# Elsewhere (CUDA) one size for both that bounds memory (256 MiB of fp32) with few kernel
# launches: a batch of 32 pairs at N = 2048 takes 2 kNN and 3 edge chunks instead of 128 and 192.
KNN_CHUNK_ENTRIES = 2**20
ACCELERATOR_CHUNK_ENTRIES = 2**26
# fp32 similarities of rows of fewer than 64 x k columns, where torch.topk's CPU kernel takes its
# slower path, have their top k taken among the groups of TOPK_GROUP columns with the largest
# maxima (grouped_top_k). Not in bf16 / fp16: rounding makes ties common, which torch.topk
# would have to break again.
TOPK_GROUP = 8


def chunk_entries(device: torch.device, cpu_entries: int) -> int:
    """How many entries to make at once on `device` (cpu_entries on the CPU)."""
    return cpu_entries if device.type == "cpu" else ACCELERATOR_CHUNK_ENTRIES


def grouped_top_k(sim: torch.Tensor, k: int, columns: int) -> tuple[torch.Tensor, torch.Tensor]:
    """sim[..., :columns].topk(k) of (B, R, N) similarities, N a multiple of TOPK_GROUP with
    N / TOPK_GROUP > k, the columns past `columns` -inf. Group t holds the columns t + G j
    (G = N / TOPK_GROUP); a group whose maximum is not among the k + 1 largest maxima has k + 1
    groups before it whose maxima are at least as large, so the top k + 1 are the top k + 1 of
    the TOPK_GROUP (k + 1) entries of the k + 1 best groups. A row with two equal values among
    its top k + 1 (duplicate nodes) is taken by torch.topk itself, so that its ties fall as
    they always did."""
    b, r, n = sim.shape
    g = n // TOPK_GROUP
    groups = sim.view(b, r, TOPK_GROUP, g)  # (B, R, W, G): column w G + j
    best = groups.amax(2).topk(k + 1, -1, sorted=False).indices  # (B, R, k + 1) groups
    candidates = groups.gather(3, best[:, :, None, :].expand(-1, -1, TOPK_GROUP, -1))  # (B, R, W, k + 1)
    values, position = candidates.reshape(b, r, -1).topk(k + 1, -1)
    indices = (position // (k + 1)) * g + best.gather(2, position % (k + 1))
    tied = (values[..., 1:] == values[..., :-1]).any(-1)  # (B, R)
    values, indices = values[..., :k].contiguous(), indices[..., :k].contiguous()
    if tied.any():
        exact = sim[..., :columns][tied].topk(k, -1)
        values[tied], indices[tied] = exact.values, exact.indices
    return values, indices


def knn_indices(x: torch.Tensor, k: int, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (B, N, min(k, N)) of the nearest nodes of x (B, C, N) in feature space, self
    included. The similarities are a matrix product in the ambient autocast dtype (fp32
    without autocast; `python -m mgnet_hloc.evaluation.benchmark --strecha` measures how many decisions
    bf16 changes). mask (B, N): padded nodes are nobody's neighbour; a node of a pair with
    fewer valid nodes than neighbours repeats its nearest one (the max over neighbours is
    unchanged). The (B, N, N) similarities are computed for chunks of rows of at most
    chunk_entries(KNN_CHUNK_ENTRIES) entries and reduced to their top k at once (on the CPU by
    grouped_top_k), so memory is O(B N k) + 4 MiB on the CPU (N = 50,000: 10 MiB of indices)
    and the result is the unchunked one."""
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
    grouped = x.device.type == "cpu" and TOPK_GROUP * (k + 1) <= n < 64 * k
    if grouped:  # padded to a multiple of TOPK_GROUP with columns of similarity -inf
        cols = F.pad(cols, (0, -n % TOPK_GROUP))
        cols[:, -1, n:] = float("-inf")
    step = max(1, chunk_entries(x.device, KNN_CHUNK_ENTRIES) // (b * n))
    # filled in place: each chunk's small result kept in a list while the chunks' large
    # similarities come and go fragments the heap
    idx = torch.empty(b, n, k, dtype=torch.long, device=x.device)
    padded = torch.empty(b, n, k, dtype=torch.bool, device=x.device) if mask is not None else None
    for i in range(0, n, step):
        sim = rows[:, i : i + step] @ cols
        if grouped and sim.dtype == torch.float32:
            values, indices = grouped_top_k(sim, k, n)
        else:
            values, indices = sim[..., :n].topk(k, dim=-1)
        idx[:, i : i + step] = indices
        if padded is not None:
            padded[:, i : i + step] = values == float("-inf")
    return idx if padded is None else torch.where(padded, idx[..., :1], idx)
