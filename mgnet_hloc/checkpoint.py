"""MGNet checkpoints: the configuration, the state dict and how they were made.

Checkpoints are read with torch.load(..., weights_only=True), so an untrusted file cannot
execute code; anything wrong with a file is reported with its path.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .atomic import atomic_path
from .model import MGNet
from .validation import model_conf_problems

FORMAT = "mgnet-hloc/checkpoint-v1"
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "mgnet_default.pt"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used, with the file named in the message."""


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """`device`, or CUDA when available and else the CPU for None. A CUDA device that this
    torch cannot use is an error naming it (instead of torch's assertion deep in a run), and
    so is MPS, which has no float64 for MGNet's eight-point solve."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "mps":
        raise ValueError("device 'mps' has no float64, which MGNet's eight-point solve needs: use 'cpu'.")
    if device.type == "cuda" and not torch.cuda.is_available():
        build = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"device {str(device)!r} was asked for, but torch {torch.__version__} ({build}) sees no GPU.")
    return device


def save_checkpoint(path: Path, model: MGNet, metadata: dict | None = None, **extra) -> Path:
    """Write {format, conf, state_dict, metadata, **extra} atomically to path.

    extra holds training state (optimizer, step, ...): tensors, numbers, strings, lists and
    dicts only, so that the file stays loadable with weights_only=True.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    conf = {k: list(v) if isinstance(v, tuple) else v for k, v in model.conf.items()}
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "conf": conf, "state_dict": state, "metadata": metadata or {}, **extra}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_checkpoint(path: Path) -> dict:
    """Load and validate a checkpoint dict (no code execution)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(
            f"MGNet checkpoint {path} is a directory, not a checkpoint file: pass the .pt file in it."
        )
    if not path.is_file():
        raise CheckpointError(f"MGNet checkpoint {path} does not exist.")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic[:2] != b"PK" and magic[:1] != b"\x80":  # torch's zip format, or a legacy pickle
        raise CheckpointError(
            f"{path} is not an MGNet checkpoint: not a torch file "
            f"({'it is empty' if not magic else f'it starts with {magic!r}'}; "
            "checkpoints are written by mgnet_hloc.training.train and mgnet_hloc.training.export)."
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, or holds pickled code
        raise CheckpointError(
            f"MGNet checkpoint {path} cannot be read safely (truncated, not a torch file, "
            f"or it contains objects other than tensors and plain data): {e}"
        ) from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path} is not an mgnet-hloc checkpoint (expected format {FORMAT!r}, found {found!r}).")
    for key in ("conf", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise CheckpointError(f"MGNet checkpoint {path} has no {key!r} dictionary.")
    return ckpt


def model_from_checkpoint(path: Path) -> tuple[MGNet, dict]:
    """Build the network a checkpoint describes and load its weights."""
    ckpt = read_checkpoint(path)
    problems = model_conf_problems({**MGNet.default_conf, **ckpt["conf"]})
    if problems:
        raise CheckpointError(
            f"MGNet checkpoint {path} has an invalid configuration: {'; '.join(problems)}. "
            "It was not written by mgnet_hloc.training.train or was edited: use another checkpoint."
        )
    try:
        model = MGNet(ckpt["conf"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"MGNet checkpoint {path} has an invalid configuration: {e}") from e
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as e:
        raise CheckpointError(f"MGNet checkpoint {path} does not match its configuration: {e}") from e
    return model, ckpt


def load_model(weights: str | Path | None = "default", device: str | torch.device | None = None) -> MGNet:
    """MGNet in eval mode on `device` (CUDA when available, else CPU).

    weights: "default" (the package's own weights), a checkpoint path, or None for a
    randomly initialised network.
    """
    if weights is None:
        model = MGNet()
    else:
        if weights == "default":
            if not DEFAULT_WEIGHTS.is_file():
                raise CheckpointError(
                    f"The default MGNet weights ({DEFAULT_WEIGHTS}) are not part of this "
                    "installation. Pass a checkpoint path (weights=...) or train one with "
                    "`python -m mgnet_hloc.training.train`; weights=None gives an untrained network."
                )
            weights = DEFAULT_WEIGHTS
        model, _ = model_from_checkpoint(Path(weights))
    return model.eval().to(resolve_device(device))
