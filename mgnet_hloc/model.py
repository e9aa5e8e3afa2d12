"""MGNet: learning correspondences via multiple graphs (Dai et al., AAAI 2024).

One iteration f(C) of the network (channels S = 128, N correspondences):

    perceptron            (B, 4|5, N) -> (B, S, N)
    local graphs          implicit (DiffPool -> OA filtering -> DiffUnpool) then
                          explicit (kNN in feature space, edge MLP, max over k),
                          each followed by ResNet (PointCN) blocks
    local prediction      (B, S, N) -> P_l (B, N)
    global graph          GSDA: soft degrees from p = relu(tanh(P_l)) scale the nodes
    global prediction     ResNet block, 1x1 conv -> P_g (B, N)

Two iterations, a weighted eight-point solve on iteration 2 and the verification of
every correspondence against the estimated essential matrix give the final scores.

Decisions the paper leaves open, and why:
- GSDA softmax axis: softmax over the first index (each column of A sums to 1). A row-wise
  softmax makes every degree equal (D = 2I) and GSDA an identity; normalizing columns gives
  node i the degree 1 + sum_j A_ij, large where p_i is large and agrees with confident
  nodes, which is what the paper's ablation needs (GSDA beating GAA = AV and GAIA = (A+I)V).
- E^g joins V by concatenation [V || D V] and a 1x1 conv inside the global ResNet block,
  so the network can learn how much the degree scaling counts (a residual sum would fix it).
- Iteration 2's input is C with relu(tanh(P_g^1)) as a fifth channel (CLNet), detached as
  in OANet so that iteration 2 does not back-propagate into iteration 1's decision.
- DiffUnpool's output is concatenated with its input and fused by a 1x1 conv (OANet), so
  each node keeps its own feature beside the cluster context.
- Verification gives a soft score: scores = exp(-ln 2 * d / tau), d the squared symmetric
  epipolar distance to the estimated E, tau = `verification_threshold` (1e-4, the
  ground-truth label threshold). score > 0.5 is exactly the paper's hard decision d < tau,
  and HLoc gets the per-match score it stores as matching_scores0. Which score keeps a
  match (this verification, the inlier probability, or a mix of the two) and at which
  threshold is part of the conf ("keep_score", "keep_threshold"), decided on real pairs
  (mgnet_hloc.evaluation.eval_pose --sweep; the model card says on which).
- N < 8 (E undetermined): "essential" is zero and every score falls back to iteration
  2's inlier probability sigmoid(P_g^2). N < k: each node takes all N nodes as neighbours.
  N = 0: empty outputs.

Batches of pairs of different sizes are padded to a common N with a mask (B, N), True where
a correspondence is real. Every step that mixes correspondences ignores the padded ones:
context-norm statistics, the DiffPool softmax over N, the kNN neighbours, the global graph's
sums, the eight-point weights; N < 8 and N < k hold per pair. In eval mode a padded batch
gives each pair's scores as alone, up to float rounding (training-mode batch norms would
count padded entries in their batch statistics).

Memory is linear in N (the kNN similarities are reduced in chunks of rows, at inference the
edges in chunks of nodes, each chunk's result written into one preallocated output so that no
small block outlives the chunks' temporaries and fragments the heap; the global graph is low
rank); training holds the (B, N, k, C) edges for the backward pass. Importing the model changes
no process-wide setting (allocator, threads).

Reduced precision: under torch.autocast the matrix products (the kNN similarities among them)
run in bf16 / fp16; the norms are computed in fp32. The eight-point solve and the verification
are fp64 always: in fp32 the smallest eigenvalues of X^T W X lie closer together than its
rounding, and rounding-level changes of the weights (batching, threads, autocast) moved E.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .geometry import symmetric_epipolar_distance
from .knn import chunk_entries, knn_indices
from .side_information import SIDE_INFORMATION, num_channels

default_conf = {
    "iterations": 2,
    "channels": 128,  # S
    "clusters": 100,  # M
    "knn": 24,  # k
    # Local graphs in order; the paper's MGNet builds the implicit graph first.
    "local_graphs": ("implicit", "explicit"),
    "blocks_pre_pool": 3,  # PointCN blocks before DiffPool
    "oa_filters": 3,
    "blocks_implicit": 3,  # ResNet blocks on F^I
    "blocks_explicit": 3,  # ResNet blocks on F^E
    "global_graph": "gsda",  # gcn | gaa | gaia | gsda
    # "fast": the first edge layer computed per node, batch norms folded at inference and
    # the global graph in O(N) (all exact); "plain": the paper's formulas as written, edge
    # features [f_i || f_i - f_j] materialised for all k neighbours and the N x N global
    # adjacency built (the reference that tests and the benchmark compare against).
    "implementation": "fast",
    "verification_threshold": 1e-4,
    "norm_eps": 1e-3,
    # Per-correspondence inputs after the 4 coordinates, in this order (names of
    # mgnet_hloc.side_information.SIDE_INFORMATION): "ratio", the nearest / second-nearest
    # descriptor distance; "mutual", 1 for a mutual nearest neighbour (informative only when
    # the input is not mutual-only); "log_scale_ratio" and "orientation_difference" (cos,
    # sin: two channels) of the two keypoints' SIFT scales and orientations.
    "side_information": (),
    # The putative matches the weights were trained on, which the matcher builds for them:
    # "mutual" or "all" nearest neighbours, or "mutual+adalam": the mutual ones and the other
    # nearest neighbours that AdaLAM accepts, or "mutual+ratio": the mutual ones and the other
    # nearest neighbours whose ratio is at most SUPERSET_RATIO (no effect on the network itself).
    "input_matches": "mutual",
    # What "scores" is, the number a match is kept by (score > keep_threshold):
    # "verification" the soft epipolar check against the estimated E, "probability" the
    # network's inlier probability sigmoid(P_g^2), "combined" their geometric mean,
    # "adaptive" the two mixed per pair by the trust in E (see keep_score).
    "keep_score": "verification",
    "keep_threshold": 0.5,
}
KEEP_SCORES = ("verification", "probability", "combined", "adaptive")
INPUT_MATCHES = ("mutual", "all", "mutual+adalam", "mutual+ratio")
# input_matches "mutual+ratio": a nearest neighbour that is not mutual joins the input when its
# ratio (nearest / second-nearest descriptor distance) is at most this.
SUPERSET_RATIO = 0.9

GLOBAL_GRAPHS = ("gcn", "gaa", "gaia", "gsda")
LOCAL_GRAPHS = ("implicit", "explicit")


def keep_score(kind: str, verification, probability):
    """The score a match is kept by (KEEP_SCORES), from the verification and probability of
    each pair's correspondences, (..., N) torch tensors or numpy arrays (padded entries 0).

    "adaptive": trust * verification + (1 - trust) * probability, with trust = sum(p v) /
    sum(p) over the pair, the share of the network's inlier mass that its E verifies. Where
    E explains the confident matches this is the verification; where E is wrong (few
    correct matches, a near-degenerate scene) it falls back to the probability."""
    if kind == "verification":
        return verification
    if kind == "probability":
        return probability
    if kind == "combined":
        return (verification * probability) ** 0.5
    if kind == "adaptive":
        trust = (verification * probability).sum(-1)[..., None] / (probability.sum(-1)[..., None] + 1e-12)
        return trust * verification + (1 - trust) * probability
    raise ValueError(f"keep_score must be one of {KEEP_SCORES}, not {kind!r}")


def model_input(correspondences: torch.Tensor, side_information=(), **side: torch.Tensor) -> torch.Tensor:
    """(..., N, 4) normalized correspondences and the named side inputs (..., N) or
    (..., N, c) (c channels of each: SIDE_INFORMATION) -> (..., N, 4 + num_channels(
    side_information)), the input of an MGNet with that conf."""
    missing = [name for name in side_information if side.get(name) is None]
    if missing:
        raise ValueError(f"these MGNet weights need the side information {missing} of every correspondence")
    shape = correspondences.shape[:-1]
    channels = [side[name].to(correspondences).reshape(*shape, SIDE_INFORMATION[name]) for name in side_information]
    return torch.cat([correspondences, *channels], -1)


def context_norm(x: torch.Tensor, eps: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Instance normalization over the N correspondences; (B, C, N). Zero for N = 1.
    mask (B, N): statistics over the valid entries only; padded entries become 0."""
    if mask is None:
        return F.layer_norm(x, x.shape[-1:], eps=eps)
    m = mask[:, None, :].to(x.dtype)  # (B, 1, N)
    count = m.sum(-1, keepdim=True)
    centered = (x - (x * m).sum(-1, keepdim=True) / count) * m
    return centered * torch.rsqrt(centered.square().sum(-1, keepdim=True) / count + eps)


def context_norm_bn_relu(x: torch.Tensor, bn: nn.BatchNorm1d, eps: float, mask: torch.Tensor | None = None):
    """relu(bn(context_norm(x))) on (B, C, N). With the batch norm in eval mode and no mask it
    is one group norm (a group per channel: the context norm's statistics) whose affine is the
    batch norm's, running statistics folded in: the same algebra in one pass instead of three
    (group norm refuses N = 1, where the context norm is 0)."""
    if bn.training or mask is not None or x.shape[-1] == 1:
        return torch.relu(bn(context_norm(x, eps, mask)))
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    # Under autocast x is bf16 / fp16 and would be copied to fp32 and back for the next
    # product; the group norm takes it as it is (its statistics in fp32 all the same).
    with torch.autocast(x.device.type, enabled=False):
        return F.group_norm(x, x.shape[1], scale, bn.bias - bn.running_mean * scale, eps).relu_()


class Conv1x1(nn.Conv1d):
    """1x1 Conv1d computed as one matrix product: the same parameters and result, faster on
    the CPU than the convolution kernel for (B, C, N) inputs."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, N) -> (B, C', N)
        b = len(x)
        # x in bf16 / fp16 (under autocast): the bias cast before it is expanded, so that autocast
        # does not cast a (B, C', N) copy of it
        bias = self.bias if x.dtype == self.bias.dtype else self.bias.to(x.dtype)
        weight = self.weight[:, :, 0].expand(b, -1, -1)
        return torch.baddbmm(bias[:, None].expand(b, -1, x.shape[-1]), weight, x)


class PointCN(nn.Module):
    """ResNet block of OANet / CNe: 2 x (context norm, batch norm, ReLU, 1x1 conv)."""

    def __init__(self, channels: int, out_channels: int | None = None, eps: float = 1e-3):
        super().__init__()
        out_channels = out_channels or channels
        self.eps = eps
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv1 = Conv1x1(channels, out_channels)
        self.bn2 = nn.BatchNorm1d(out_channels)
        self.conv2 = Conv1x1(out_channels, out_channels)
        self.shortcut = Conv1x1(channels, out_channels) if out_channels != channels else nn.Identity()

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        # (B, C, N), mask (B, N) or None -> (B, C', N)
        y = self.conv1(context_norm_bn_relu(x, self.bn1, self.eps, mask))
        y = self.conv2(context_norm_bn_relu(y, self.bn2, self.eps, mask))
        return y + self.shortcut(x)


class OAFilter(nn.Module):
    """Order-aware filtering of OANet on M clusters: mixes channels, then clusters."""

    def __init__(self, channels: int, clusters: int, eps: float = 1e-3):
        super().__init__()
        self.eps = eps
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv1 = Conv1x1(channels, channels)
        self.bn2 = nn.BatchNorm1d(clusters)
        self.conv2 = Conv1x1(clusters, clusters)  # across the M clusters
        self.bn3 = nn.BatchNorm1d(channels)
        self.conv3 = Conv1x1(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, M)
        y = self.conv1(context_norm_bn_relu(x, self.bn1, self.eps))
        y = y + self.conv2(torch.relu(self.bn2(y.transpose(1, 2)))).transpose(1, 2)
        y = self.conv3(context_norm_bn_relu(y, self.bn3, self.eps))
        return y + x


class ImplicitGraph(nn.Module):
    """OANet's implicit local graph: DiffPool -> OA filtering -> DiffUnpool, ResNet blocks."""

    def __init__(self, conf: dict):
        super().__init__()
        c, m, eps = conf["channels"], conf["clusters"], conf["norm_eps"]
        self.eps = eps
        self.pre = nn.ModuleList(PointCN(c, eps=eps) for _ in range(conf["blocks_pre_pool"]))
        self.pool_bn = nn.BatchNorm1d(c)
        self.pool_conv = Conv1x1(c, m)
        self.filters = nn.Sequential(*[OAFilter(c, m, eps) for _ in range(conf["oa_filters"])])
        self.unpool_bn = nn.BatchNorm1d(c)
        self.unpool_conv = Conv1x1(c, m)
        self.fuse = PointCN(2 * c, c, eps=eps)
        self.post = nn.ModuleList(PointCN(c, eps=eps) for _ in range(conf["blocks_implicit"] - 1))

    def assignment(self, x: torch.Tensor, bn: nn.Module, conv: nn.Module, mask) -> torch.Tensor:
        return conv(context_norm_bn_relu(x, bn, self.eps, mask))  # (B, M, N)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        # (B, C, N), mask (B, N) or None -> (B, C, N)
        for block in self.pre:
            x = block(x, mask)
        # DiffPool: each cluster is a soft average over the N (valid) nodes.
        pool_logits = self.assignment(x, self.pool_bn, self.pool_conv, mask)
        if mask is not None:
            pool_logits = pool_logits.masked_fill(~mask[:, None, :], float("-inf"))
        pool = torch.softmax(pool_logits, dim=2)
        clusters = self.filters(x @ pool.transpose(1, 2))  # (B, C, M)
        # DiffUnpool: each node is a soft mixture of the M clusters.
        unpool = torch.softmax(self.assignment(x, self.unpool_bn, self.unpool_conv, mask), dim=1)
        x = self.fuse(torch.cat([x, clusters @ unpool], 1), mask)  # (B, C, N)
        for block in self.post:
            x = block(x, mask)
        return x


# Edge entries (nodes x k x C, at inference) made and reduced at once on the CPU, sized to
# stay in the cache (elsewhere knn.ACCELERATOR_CHUNK_ENTRIES).
EDGE_CHUNK_ENTRIES = 2**18


class ExplicitGraph(nn.Module):
    """Explicit kNN graph: edges [f_i || f_i - f_j], two-layer MLP, max over neighbours."""

    def __init__(self, conf: dict):
        super().__init__()
        c = conf["channels"]
        self.k = conf["knn"]
        self.plain = conf["implementation"] == "plain"
        self.edge1 = nn.Linear(2 * c, c)
        self.bn1 = nn.BatchNorm1d(c)
        self.edge2 = nn.Linear(c, c)
        self.bn2 = nn.BatchNorm1d(c)
        self.post = nn.ModuleList(PointCN(c, eps=conf["norm_eps"]) for _ in range(conf["blocks_explicit"]))

    def node_terms(self, xt: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor):
        """W [f_i; f_i - f_j] + b = (W_a + W_b) f_i + b - W_b f_j: (B, N, C) -> the two per-node
        terms (W_a + W_b) f_i + b and W_b f_j, each (B, N, C), one product per node."""
        c = xt.shape[-1]
        return F.linear(xt, weight[:, :c] + weight[:, c:], bias), F.linear(xt, weight[:, c:])

    def first_edge_layer(
        self, x: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        """(B, C, N), (B, N, k) -> pre-activations (B, N, k, C) of W [f_i || f_i - f_j] + b."""
        xt = x.transpose(1, 2)  # (B, N, C)
        b, n, k = idx.shape
        flat_idx = flat_neighbours(idx).reshape(-1)

        def gather(f: torch.Tensor) -> torch.Tensor:  # (B, N, C') -> (B, N, k, C') of neighbours
            return f.reshape(b * n, -1).index_select(0, flat_idx).reshape(b, n, k, -1)

        if self.plain:
            fi = xt[:, :, None, :].expand(-1, -1, k, -1)
            return F.linear(torch.cat([fi, fi - gather(xt)], -1), weight, bias)
        own, neighbour = self.node_terms(xt, weight, bias)
        return own[:, :, None, :] - gather(neighbour)

    def edges_with_batch_norms(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Training (and the plain implementation): batch norms as modules on the (B N k, C)
        edges. (B, C, N), (B, N, k) -> max over neighbours (B, N, C), before the last ReLU."""
        b, c, n = x.shape
        h = self.first_edge_layer(x, idx, self.edge1.weight, self.edge1.bias)  # (B, N, k, C)
        h = torch.relu(self.bn1(h.reshape(-1, c)))
        return self.bn2(self.edge2(h)).reshape(b, n, idx.shape[-1], c).amax(2)

    def edges_folded(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Inference: both batch norms folded into the linear layers (running statistics), the
        edges made and reduced for chunks of nodes of at most chunk_entries(EDGE_CHUNK_ENTRIES)
        edge entries (on the CPU, they stay in the cache). (B, C, N), (B, N, k) -> max over
        neighbours (B, N, C), before the last ReLU."""
        w1, b1 = fold_batch_norm(self.edge1, self.bn1)
        w2, b2 = fold_batch_norm(self.edge2, self.bn2)
        b, c, n = x.shape
        k = idx.shape[-1]
        own, neighbour = (t.reshape(b * n, c) for t in self.node_terms(x.transpose(1, 2), w1, b1))
        flat_idx = flat_neighbours(idx).reshape(b * n, k)
        step = max(1, chunk_entries(x.device, EDGE_CHUNK_ENTRIES) // (k * c))
        maxima = own.new_empty(b * n, c)  # filled in place (see knn_indices)
        for i in range(0, b * n, step):
            h = neighbour.index_select(0, flat_idx[i : i + step].reshape(-1)).reshape(-1, k, c)
            h = torch.sub(own[i : i + step, None], h, out=h).relu_()  # (step, k, C), in place
            # max_j (W h_ij + b) = max_j (W h_ij) + b: the bias is added after the max.
            torch.amax(h @ w2.T, 1, out=maxima[i : i + step])
        return (maxima + b2).reshape(b, n, c)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        # (B, C, N), mask (B, N) or None -> (B, C, N)
        idx = knn_indices(x, self.k, mask)  # (B, N, k)
        h = self.edges_with_batch_norms(x, idx) if self.training or self.plain else self.edges_folded(x, idx)
        # max_j relu(h_ij) = relu(max_j h_ij): the last ReLU runs on (B, N, C) only.
        x = torch.relu(h).transpose(1, 2)  # (B, C, N)
        for block in self.post:
            x = block(x, mask)
        return x


def flat_neighbours(idx: torch.Tensor) -> torch.Tensor:
    """Neighbour indices (B, N, k) within each pair -> indices (B, N, k) into the B N nodes."""
    b, n = idx.shape[:2]
    return idx + n * torch.arange(b, device=idx.device)[:, None, None]


def fold_batch_norm(linear: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of bn(linear(x)) with the batch norm's running statistics."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return linear.weight * scale[:, None], (linear.bias - bn.running_mean) * scale + bn.bias


# exp(p_i p_j) = sum_n (p_i p_j)^n / n!; with 0 <= p < 1 the terms past n = 12 are below
# 1/13! ~ 2e-10 relative, so the N x N kernel is the rank-13 product phi(p_i) . phi(p_j).
EXP_KERNEL_ORDER = 12


def exp_kernel_features(p: torch.Tensor) -> torch.Tensor:
    """phi(p) (B, N, R+1) with phi_n = p^n / sqrt(n!), so exp(p_i p_j) = phi(p_i) . phi(p_j)."""
    n = torch.arange(EXP_KERNEL_ORDER + 1, device=p.device, dtype=p.dtype)
    inv_sqrt_factorial = torch.exp(-0.5 * torch.lgamma(n + 1))
    return p[..., None] ** n * inv_sqrt_factorial


def global_edges(v: torch.Tensor, p: torch.Tensor, kind: str, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Global-graph messages E^g (B, C, N) from nodes v (B, C, N), p = relu(tanh(P_l)) (B, N);
    mask (B, N): the sums run over the valid nodes only.

    With A = softmax(p p^T) over its first index (A_ij = exp(p_i p_j) / Z_j,
    Z_j = sum_i exp(p_i p_j)):
    gsda: D v with D = diag(1 + sum_j A_ij); gaa: A v; gaia: (A + I) v;
    gcn (CLNet): D^-1/2 (p p^T + I) D^-1/2 v with D the row sums of p p^T + I.
    Every kernel is low rank, so all are computed in O(N) without the N x N matrix.
    """
    if mask is not None:  # p = 0 removes a node from the gcn sums, phi = 0 from the others
        p = p * mask
    if kind == "gcn":  # (p p^T + I) u = p (p^T u) + u
        d = torch.rsqrt(p * p.sum(-1, keepdim=True) + 1)  # (B, N)
        u = v * d[:, None, :]
        return (((u @ p[..., None]) * p[:, None, :]) + u) * d[:, None, :]
    phi = exp_kernel_features(p)  # (B, N, R)
    if mask is not None:
        phi = phi * mask[..., None]
    # Z_j >= (valid nodes) >= 1 for a valid j; the clamp only keeps padded Z_j = 0 finite
    col_sum = (phi @ phi.sum(1)[..., None]).clamp(min=1)  # (B, N, 1): Z_j
    if kind == "gsda":
        degree = 1 + phi @ (phi.transpose(1, 2) @ (1 / col_sum))  # (B, N, 1)
        return v * degree.transpose(1, 2)
    attended = ((v / col_sum.transpose(1, 2)) @ phi) @ phi.transpose(1, 2)  # (A v)
    return attended + v if kind == "gaia" else attended


def global_edges_plain(v: torch.Tensor, p: torch.Tensor, kind: str, mask: torch.Tensor | None = None) -> torch.Tensor:
    """`global_edges` with the N x N adjacency built explicitly, as the paper writes it."""
    if mask is not None:
        p = p * mask
    eye = torch.eye(p.shape[1], device=p.device, dtype=p.dtype)
    outer = p[:, :, None] * p[:, None, :]  # (B, N, N)
    if kind == "gcn":
        adj = outer + eye
        d = adj.sum(-1).rsqrt()  # (B, N)
        return (v * d[:, None, :]) @ adj * d[:, None, :]
    if mask is not None:  # padded i out of the softmax, padded j out of the sums over j
        outer = outer.masked_fill(~mask[:, :, None], float("-inf"))
    adj = torch.softmax(outer, dim=1)  # A_ij = exp(p_i p_j) / sum_i' exp(p_i' p_j)
    if mask is not None:
        adj = adj * mask[:, None, :]
    if kind == "gsda":
        return v * (adj + eye).sum(-1)[:, None, :]
    if kind == "gaia":
        adj = adj + eye
    return v @ adj.transpose(1, 2)


class Iteration(nn.Module):
    """One f(C): perceptron, local graphs, local prediction, global graph, global prediction."""

    def __init__(self, conf: dict, in_channels: int, global_outputs: int):
        super().__init__()
        c = conf["channels"]
        self.global_graph = conf["global_graph"]
        self.plain = conf["implementation"] == "plain"
        self.perceptron = Conv1x1(in_channels, c)
        self.local_graphs = nn.ModuleList(
            ImplicitGraph(conf) if g == "implicit" else ExplicitGraph(conf) for g in conf["local_graphs"]
        )
        self.local_head = Conv1x1(c, 1)
        self.global_block = PointCN(2 * c, c, eps=conf["norm_eps"])
        self.global_head = Conv1x1(c, global_outputs)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        # (B, channels, N), mask (B, N) or None -> (B, N), (B, outputs, N)
        v = self.perceptron(x)  # (B, C, N)
        for graph in self.local_graphs:
            v = graph(v, mask)
        local_logits = self.local_head(v)[:, 0]  # (B, N)
        p = torch.relu(torch.tanh(local_logits))
        edges = (global_edges_plain if self.plain else global_edges)(v, p, self.global_graph, mask)  # (B, C, N)
        g = self.global_block(torch.cat([v, edges], 1), mask)
        return local_logits, self.global_head(g)


def weighted_eight_point(corr: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Essential matrices (B, 3, 3), unit Frobenius norm, with x1^T E x0 = 0.

    corr (B, N, >= 4) whose first 4 channels are normalized (x0, y0, x1, y1); weights (B, N)
    >= 0. E is the eigenvector of the smallest eigenvalue of X^T W X; its sign is fixed so the
    largest entry is positive.
    """
    x0, y0, x1, y1 = corr[..., :4].unbind(-1)
    ones = torch.ones_like(x0)
    X = torch.stack([x1 * x0, x1 * y0, x1, y1 * x0, y1 * y0, y1, x0, y0, ones], -1)  # (B, N, 9)
    w = weights / (weights.sum(-1, keepdim=True) + 1e-8)
    XwX = X.transpose(1, 2) @ (w[..., None] * X)  # (B, 9, 9)
    e = torch.linalg.eigh(XwX).eigenvectors[..., 0]  # (B, 9), eigenvalues ascending
    e = e / e.norm(dim=-1, keepdim=True)
    sign = torch.sign(e.gather(-1, e.abs().argmax(-1, keepdim=True)))
    return (e * sign).reshape(-1, 3, 3)


def checked_mask(mask: torch.Tensor | None, b: int, n: int, device: torch.device) -> torch.Tensor | None:
    """A padding mask (B, N) on `device`, None when nothing is padded; an error when it is
    not bool of that shape or leaves a pair without a valid correspondence."""
    if mask is None:
        return None
    mask = torch.as_tensor(mask, device=device)
    if mask.shape != (b, n) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be bool of shape {(b, n)}, got {mask.dtype} {tuple(mask.shape)}.")
    if not mask.any(1).all():
        raise ValueError("mask: every pair needs at least one valid correspondence.")
    return None if mask.all() else mask


class MGNet(nn.Module):
    default_conf = default_conf

    def __init__(self, conf: dict | None = None):
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        conf["local_graphs"] = tuple(conf["local_graphs"])
        if conf["global_graph"] not in GLOBAL_GRAPHS:
            raise ValueError(f"global_graph must be one of {GLOBAL_GRAPHS}, not {conf['global_graph']!r}")
        if not conf["local_graphs"] or any(g not in LOCAL_GRAPHS for g in conf["local_graphs"]):
            raise ValueError(f"local_graphs must be a sequence of {LOCAL_GRAPHS}, not {conf['local_graphs']!r}")
        if conf["implementation"] not in ("fast", "plain"):
            raise ValueError(f"implementation must be 'fast' or 'plain', not {conf['implementation']!r}")
        conf["side_information"] = tuple(conf["side_information"])
        if conf["keep_score"] not in KEEP_SCORES:
            raise ValueError(f"keep_score must be one of {KEEP_SCORES}, not {conf['keep_score']!r}")
        if conf["input_matches"] not in INPUT_MATCHES:
            raise ValueError(f"input_matches must be one of {INPUT_MATCHES}, not {conf['input_matches']!r}")
        if any(name not in SIDE_INFORMATION for name in conf["side_information"]) or len(
            set(conf["side_information"])
        ) != len(conf["side_information"]):
            raise ValueError(
                f"side_information must hold distinct names of {list(SIDE_INFORMATION)}, "
                f"not {conf['side_information']!r}"
            )
        n_it = conf["iterations"]
        self.input_channels = 4 + num_channels(conf["side_information"])
        # Iteration i > 1 sees the input and relu(tanh(P_g)) of the previous iteration; the
        # last iteration's global head also predicts the eight-point weights.
        self.iterations = nn.ModuleList(
            Iteration(conf, self.input_channels + (i > 0), 2 if i == n_it - 1 else 1) for i in range(n_it)
        )

    def forward(
        self, correspondences: torch.Tensor, mask: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor | list]:
        """correspondences (B, N, 4 + s): normalized (x0, y0, x1, y1), then the conf's
        side information (`model_input`) -> dict with scores (B, N) in [0, 1] (the
        conf's keep_score), logits [P_l^1, P_g^1, P_l^2, P_g^2] each (B, N), essential
        (B, 3, 3), probabilities (B, N) = sigmoid(P_g^2), verification (B, N) and
        epipolar_distance (B, N) to the estimated E.
        mask (B, N) bool, optional (None: all valid): False marks padding; each pair needs at
        least one valid correspondence. Padded entries get scores, probabilities and logits 0
        and distance inf. Outputs are fp32 (or fp64 for fp64 input), also under autocast."""
        b, n, c = correspondences.shape
        if c != self.input_channels:
            raise ValueError(
                f"MGNet with side information {self.conf['side_information']} takes "
                f"(B, N, {self.input_channels}) inputs, got {tuple(correspondences.shape)}"
            )
        inputs, corr = correspondences, correspondences[..., :4]
        if n == 0:
            empty = corr.new_zeros(b, 0)
            return {
                "scores": empty,
                "probabilities": empty,
                "verification": empty,
                "epipolar_distance": empty,
                "logits": [empty] * (2 * len(self.iterations)),
                "essential": corr.new_zeros(b, 3, 3),
            }
        mask = checked_mask(mask, b, n, corr.device)
        dtype = torch.promote_types(corr.dtype, torch.float32)  # of the outputs and the geometry
        x = inputs.transpose(1, 2)  # (B, 4 + s, N)
        logits = []
        for i, iteration in enumerate(self.iterations):
            local_logits, global_out = iteration(x, mask)
            global_logits = global_out[:, 0]
            logits += [local_logits.to(dtype), global_logits.to(dtype)]
            if i < len(self.iterations) - 1:
                prior = torch.relu(torch.tanh(global_logits)).detach()
                x = torch.cat([inputs.transpose(1, 2), prior[:, None].to(inputs.dtype)], 1)  # (B, 5 + s, N)
        valid = mask if mask is not None else torch.ones(b, n, dtype=torch.bool, device=corr.device)
        logits = [lg.masked_fill(~valid, 0) for lg in logits]
        with torch.autocast(corr.device.type, enabled=False):  # the geometry in fp64
            probabilities = torch.sigmoid(logits[-1]).masked_fill(~valid, 0)
            small = valid.sum(1) < 8  # (B,) pairs without an E: verification is the probability
            geometry = corr.double()
            weights = probabilities.double() * torch.exp(global_out[:, 1].double().clamp(max=10.0))
            essential = weighted_eight_point(geometry, weights).masked_fill(small[:, None, None], 0)
            distance = symmetric_epipolar_distance(geometry[..., :2], geometry[..., 2:], essential)
            distance = distance.masked_fill(small[:, None] | ~valid, float("inf"))
            verification = torch.exp(-math.log(2) * distance / self.conf["verification_threshold"])
            verification = torch.where(small[:, None], probabilities.double(), verification)
            essential, distance, verification = (t.to(dtype) for t in (essential, distance, verification))
            scores = keep_score(self.conf["keep_score"], verification, probabilities)
        return {
            "scores": scores,
            "probabilities": probabilities,
            "verification": verification,
            "epipolar_distance": distance,
            "logits": logits,
            "essential": essential,
        }
