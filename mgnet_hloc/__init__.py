"""MGNet (AAAI 2024) outlier filtering of SIFT + nearest-neighbour matches for HLoc and COLMAP."""

import importlib
import logging

__version__ = "0.1.0"

logger = logging.getLogger("mgnet_hloc")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False

# Imported on first use, so that `import mgnet_hloc.hloc_plugin` (run at interpreter start
# by the .start entry point) imports no torch.
_PUBLIC = {"MGNet": "model", "load_model": "checkpoint", "save_checkpoint": "checkpoint", "filter_matches": "filter"}
__all__ = ["logger", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
