"""The forward passes create every tensor on their input's device, so that the first CUDA run
does not fail on a stray CPU tensor: each factory call (torch.zeros, arange, ...) made while
the network, the matcher or filter_matches run names its device (`*_like` and `Tensor.new_*`
take their tensor's; torch.as_tensor converts what the caller gave, moved on with .to).
Checked on the CPU by intercepting the calls (TorchFunctionMode)."""

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from mgnet_hloc import filter_matches
from mgnet_hloc.evaluation.benchmark import make_inputs, synthetic_features
from mgnet_hloc.matcher import MGNetMatcher, mgnet_outputs
from mgnet_hloc.model import MGNet
from mgnet_hloc.nearest_neighbor import match_nearest_neighbor

FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.empty,
    torch.full,
    torch.arange,
    torch.eye,
    torch.tensor,
    torch.rand,
    torch.randn,
    torch.randint,
    torch.linspace,
}


class FactoryCalls(TorchFunctionMode):
    """Records each factory call that names no device, with the line that made it."""

    def __init__(self):
        super().__init__()
        self.without_device = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and kwargs.get("device") is None:
            import traceback

            caller = next(f for f in reversed(traceback.extract_stack()[:-1]) if "torch" not in f.filename)
            self.without_device.append(f"{func.__name__} at {caller.filename}:{caller.lineno}")
        return func(*args, **kwargs)


def test_the_network_names_the_device_of_every_tensor_it_creates():
    torch.manual_seed(0)
    model = MGNet({"side_information": ("ratio", "mutual")}).eval()
    x = make_inputs(300, 2, channels=model.input_channels)
    small = make_inputs(5, 1, channels=model.input_channels)[0]  # N < 8: the fallback path
    with FactoryCalls() as calls, torch.no_grad():
        mgnet_outputs(model, [x[0], x[1][:200], small])  # padded batch with a mask
        model(x)
    assert calls.without_device == []


def test_the_matcher_and_filter_matches_name_the_device_of_every_tensor_they_create():
    feats = synthetic_features(400)
    matcher = MGNetMatcher({"device": "cpu", "weights": "default"})
    data = {f"{k}{i}": torch.from_numpy(np.asarray(f[k]))[None] for i, f in enumerate(feats) for k in f}
    matches = match_nearest_neighbor(feats[0]["descriptors"], feats[1]["descriptors"], mutual_check=True)
    with FactoryCalls() as calls:
        matcher(data)
        filter_matches(feats[0], feats[1], matches, None, None, model=matcher.model)
    assert calls.without_device == []
