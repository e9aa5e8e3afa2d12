"""Checkpoints with a nonsense configuration, or a folder instead of a file, are refused
by name before anything runs (issue 10 case 9)."""

import pytest
import torch

from mgnet_hloc import MGNet, load_model, save_checkpoint
from mgnet_hloc.checkpoint import CheckpointError


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    conf = {
        "channels": 16,
        "clusters": 4,
        "knn": 4,
        "blocks_pre_pool": 1,
        "oa_filters": 1,
        "blocks_implicit": 1,
        "blocks_explicit": 1,
    }
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "small.pt", MGNet(conf))


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("knn", 0, "knn must be an integer >= 1, not 0"),
        ("knn", -3, "knn must be an integer >= 1, not -3"),
        ("knn", 2.5, "knn must be an integer >= 1, not 2.5"),
        ("iterations", 0, "iterations must be an integer >= 1"),
        ("verification_threshold", -1e-4, "verification_threshold must be a finite number > 0"),
        ("verification_threshold", float("nan"), "verification_threshold must be a finite number > 0"),
        ("norm_eps", 0.0, "norm_eps must be a finite number > 0"),
        ("keep_threshold", 1.5, r"keep_threshold must be in \[0, 1\), not 1.5"),
    ],
)
def test_nonsense_configuration_is_refused_naming_the_file(tmp_path, small_checkpoint, key, value, message):
    ckpt = torch.load(small_checkpoint, weights_only=True)
    ckpt["conf"][key] = value
    path = tmp_path / "edited.pt"
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match=f"{path}.*invalid configuration.*{message}"):
        load_model(path, device="cpu")
    assert load_model(small_checkpoint, device="cpu").conf["knn"] == 4  # the unedited one loads


def test_directory_is_called_a_directory(tmp_path):
    with pytest.raises(CheckpointError, match=f"{tmp_path} is a directory, not a checkpoint file"):
        load_model(tmp_path, device="cpu")
    with pytest.raises(CheckpointError, match="absent.pt does not exist"):
        load_model(tmp_path / "absent.pt", device="cpu")


def test_a_cuda_device_without_a_gpu_is_named(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"device 'cuda:1' was asked for, but torch .* sees no GPU"):
        load_model(None, "cuda:1")
    assert next(load_model(None, "cpu").parameters()).device.type == "cpu"
    assert next(load_model(None).parameters()).device.type == "cpu"  # None: CUDA only when available
    with pytest.raises(ValueError, match="device 'mps' has no float64"):
        load_model(None, "mps")
