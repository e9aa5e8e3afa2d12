"""benchmark --profile's pieces (mgnet_hloc.evaluation.profiling): exclusive region times that
add up to the whole, the network's blocks and operators, the stages of matching a pair."""

import types

import numpy as np
import pytest
import torch

from mgnet_hloc.evaluation import profiling
from mgnet_hloc.evaluation.benchmark import make_inputs, synthetic_features
from mgnet_hloc.matcher import MGNetMatcher
from mgnet_hloc.model import MGNet


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_region_times_are_exclusive_and_add_up(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(profiling.time, "perf_counter", clock)
    timer = profiling.RegionTimer()

    def inner():
        clock.now += 2.0

    owner = types.SimpleNamespace(inner=inner)

    def outer():
        clock.now += 1.0
        owner.inner()
        clock.now += 3.0

    owner.outer = outer
    with timer.patched([(owner, "inner", "inner"), (owner, "outer", "outer")]):
        with timer.region("all"):
            owner.outer()
            owner.inner()
    assert owner.inner is inner and owner.outer is outer  # unpatched on leaving
    assert dict(timer.seconds) == {"inner": 4.0, "outer": 4.0, "all": 0.0}
    assert dict(timer.calls) == {"inner": 2, "outer": 1, "all": 1}
    assert timer.milliseconds(10.0, repeats=2) == {"inner": 2000.0, "outer": 2000.0, "all": 0.0, "other": 1000.0}


def test_network_regions_add_up_to_the_forward():
    torch.manual_seed(0)
    model = MGNet({"side_information": ("ratio",)}).eval()
    x = make_inputs(300, channels=model.input_channels)
    with torch.no_grad():
        row = profiling.network_regions(model, x, None, repeats=1)
        operators = profiling.network_operators(model, x, None, top=5)
    regions = row["regions_ms"]
    assert {label for _, _, label in profiling.NETWORK_REGIONS} <= set(regions) | {"other"}
    assert regions["kNN graph (similarities, top-k)"] > 0 and regions["eight-point solve"] > 0
    assert sum(regions.values()) == pytest.approx(row["total_ms"])
    assert len(operators) == 5 and sum(o["share"] for o in operators) <= 1
    assert operators == sorted(operators, key=lambda o: -o["ms"])


def test_matching_stages_of_mgnet_on_a_pair():
    feats = synthetic_features(200)
    data = {f"{k}{i}": torch.from_numpy(np.asarray(f[k])) for i, f in enumerate(feats) for k in f}
    written = []
    stages = profiling.matching_stages(MGNetMatcher({"device": "cpu"}), [data, data], written.append)
    assert stages["pairs"] == 2 and len(written) == 2 and written[0]["matches0"].shape == (200,)
    for stage in (
        "nearest neighbours (mutual check, ratio)",
        "side inputs, normalization",
        "edge MLP (gather, 1x1, max)",
    ):
        assert stages["stages_ms"][stage] > 0
    assert sum(stages["stages_ms"].values()) == pytest.approx(stages["total_ms"])
