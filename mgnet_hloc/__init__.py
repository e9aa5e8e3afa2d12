"""MGNet (AAAI 2024) outlier filtering of SIFT + nearest-neighbour matches for HLoc and COLMAP.

Its modules are what the plugin's users import: the network and its weights (model,
checkpoint), the matcher HLoc loads as "mgnet" (hloc_matcher, matcher, matchers),
filter_matches, colmap_db, and the HLoc-style commands extract_features and match_features
with their files (io, pairs). Making weights is mgnet_hloc.training, measuring them
mgnet_hloc.evaluation: what HLoc's "mgnet", filter_matches and colmap_db import never imports
either (tests/test_code_structure.py).
"""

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
