"""Where the tests find ../shared/data (the project's read-only data, beside the checkout).

Only tests and dev tools look there; the installed package takes explicit folders.
"""

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
STRECHA = SHARED_DATA / "strecha"


def strecha_scene(name: str) -> Path:
    """The folder of Strecha scene `name` (images/, gt_dense_cameras/); skips the test when absent."""
    scene = STRECHA / name
    if not scene.is_dir():
        pytest.skip(f"Strecha scene {name} not found at {scene} (../shared/data/strecha)")
    return scene
