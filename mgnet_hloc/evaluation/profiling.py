"""Where MGNet's time goes: per block of the network, per torch operator, and per stage of
matching a pair from its features (`python -m mgnet_hloc.evaluation.benchmark --profile` runs them).

Blocks and stages are timed by wrapping the functions that compute them (RegionTimer): each
region's time is exclusive, the regions it calls subtracted, so the regions and "other" add
up to the whole. Operators come from torch.profiler (self time per aten operator).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Callable, Iterator, Sequence

import torch

from .. import matcher as matcher_module
from .. import model as model_module
from ..model import MGNet, ExplicitGraph, ImplicitGraph, Iteration, OAFilter, PointCN
from ..nearest_neighbor import NearestNeighborMatcher

# (owner, attribute, region): the network's blocks, in the order of a forward pass. The
# implicit graph's own time is DiffPool / DiffUnpool (its PointCN blocks and OA filters are
# regions of their own); Iteration's and MGNet's own time is the perceptron, the heads and
# the glue between iterations.
NETWORK_REGIONS = (
    (ExplicitGraph, "edges_folded", "edge MLP (gather, 1x1, max)"),
    (model_module, "knn_indices", "kNN graph (similarities, top-k)"),
    (model_module, "context_norm_bn_relu", "context norm + batch norm + ReLU"),
    (PointCN, "forward", "ResNet blocks (1x1 convs, residuals)"),
    (OAFilter, "forward", "OA filtering"),
    (ImplicitGraph, "forward", "DiffPool / DiffUnpool"),
    (model_module, "global_edges", "global graph (GSDA)"),
    (model_module, "weighted_eight_point", "eight-point solve"),
    (model_module, "symmetric_epipolar_distance", "verification"),
    (Iteration, "forward", "perceptron, heads, glue"),
    (MGNet, "forward", "perceptron, heads, glue"),
)
# The stages of MGNetMatcher and of the nearest-neighbour matcher on a pair's features, beside
# NETWORK_REGIONS (mgnet_outputs' own time: padding the batch, taking the outputs apart).
MATCHER_REGIONS = (
    (matcher_module, "putative_matches", "nearest neighbours (mutual check, ratio)"),
    (NearestNeighborMatcher, "forward", "nearest neighbours (mutual check, ratio)"),
    (matcher_module, "mgnet_input", "side inputs, normalization"),
    (matcher_module, "mgnet_outputs", "network: padding, outputs"),
)


class RegionTimer:
    """Exclusive seconds and calls of labelled regions; a region nested in another (also
    through wrapped functions) is subtracted from its caller. One stack per thread.
    synchronize: called as each region starts and ends (torch.cuda.synchronize on a GPU, so
    that a region's time is its kernels', not their launches')."""

    def __init__(self, synchronize: Callable[[], None] | None = None):
        self.synchronize = synchronize or (lambda: None)
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._local = threading.local()

    @contextmanager
    def region(self, label: str) -> Iterator[None]:
        stack = self._local.__dict__.setdefault("stack", [])
        stack.append(0.0)  # time spent in regions nested in this one
        self.synchronize()
        start = time.perf_counter()
        try:
            yield
        finally:
            self.synchronize()
            elapsed = time.perf_counter() - start
            nested = stack.pop()
            self.seconds[label] += elapsed - nested
            self.calls[label] += 1
            if stack:
                stack[-1] += elapsed

    def wrap(self, fn: Callable, label: str) -> Callable:
        def timed(*args, **kwargs):
            with self.region(label):
                return fn(*args, **kwargs)

        return timed

    @contextmanager
    def patched(self, targets: Sequence[tuple[object, str, str]]) -> Iterator["RegionTimer"]:
        """Each (owner, attribute, label): owner.attribute timed as region label while inside."""
        originals = [(owner, name, owner.__dict__[name]) for owner, name, _ in targets]
        try:
            for (owner, name, original), (_, _, label) in zip(originals, targets):
                setattr(owner, name, self.wrap(original, label))
            yield self
        finally:
            for owner, name, original in originals:
                setattr(owner, name, original)

    def milliseconds(self, total_seconds: float, repeats: int = 1) -> dict[str, float]:
        """Each region's ms per repeat, largest first, and "other": total minus the regions."""
        rows = dict(sorted(self.seconds.items(), key=lambda kv: -kv[1]))
        rows["other"] = total_seconds - sum(rows.values())
        return {k: 1000 * v / repeats for k, v in rows.items()}


def network_regions(model: MGNet, x: torch.Tensor, dtype: torch.dtype | None, repeats: int) -> dict:
    """ms per forward of each block (NETWORK_REGIONS) of MGNet on x (1, N, C), after a
    warm-up; dtype: autocast dtype (None: fp32)."""
    from ..matcher import mgnet_outputs

    inputs = list(x.unbind(0))
    mgnet_outputs(model, inputs, dtype)
    timer = RegionTimer(torch.cuda.synchronize if x.is_cuda else None)
    with timer.patched(NETWORK_REGIONS):
        start = time.perf_counter()
        for _ in range(repeats):
            mgnet_outputs(model, inputs, dtype)
        total = time.perf_counter() - start
    return {"total_ms": 1000 * total / repeats, "regions_ms": timer.milliseconds(total, repeats)}


def network_operators(model: MGNet, x: torch.Tensor, dtype: torch.dtype | None, top: int = 12) -> list[dict]:
    """The `top` torch operators by self time in one forward of MGNet on x (1, N, C): CPU time on
    the CPU, kernel time on CUDA."""
    from torch.profiler import ProfilerActivity, profile

    from ..matcher import mgnet_outputs

    def self_us(event) -> float:
        return event.self_device_time_total if x.is_cuda else event.self_cpu_time_total

    inputs = list(x.unbind(0))
    mgnet_outputs(model, inputs, dtype)
    with profile(activities=[ProfilerActivity.CPU, *([ProfilerActivity.CUDA] if x.is_cuda else [])]) as prof:
        mgnet_outputs(model, inputs, dtype)
    events = sorted(prof.key_averages(), key=lambda e: -self_us(e))
    total = sum(self_us(e) for e in events)
    return [
        {"operator": e.key, "ms": self_us(e) / 1e3, "share": self_us(e) / total, "calls": e.count} for e in events[:top]
    ]


def matching_stages(matcher, dataset, write: Callable[[dict], None] | None = None) -> dict:
    """ms per pair of each stage of MGNetMatcher (or any HLoc-shaped matcher) on every pair of
    `dataset` (match_features.FeaturePairsDataset), one pair at a time: reading the features,
    the matcher's stages (MATCHER_REGIONS, the network's blocks), and `write` of the output."""
    device = next(matcher.parameters(), torch.zeros(0)).device
    timer = RegionTimer(torch.cuda.synchronize if device.type == "cuda" else None)
    with timer.patched((*MATCHER_REGIONS, *NETWORK_REGIONS)):
        start = time.perf_counter()
        for i in range(len(dataset)):
            with timer.region("read features (HDF5)"):
                data = {k: v[None] for k, v in dataset[i].items()}
            with timer.region("matcher, outside the regions"):
                pred = matcher(data)
            if write is not None:
                with timer.region("write matches (HDF5)"):
                    write({k: v[0] for k, v in pred.items()})
        total = time.perf_counter() - start
    n = len(dataset)
    return {"pairs": n, "total_ms": 1000 * total / n, "stages_ms": timer.milliseconds(total, n)}
