"""The README's Python examples run as pasted, in order, on the built-in demo scene.

Every ```python block of README.md is executed, one after the other in one namespace (a
later block may use what an earlier one defined), in a fresh interpreter whose working
directory holds what the README says is there: the demo's scene in outputs/demo/dataset
(pipelines.demo, its "tiny" variant to keep this quick). The HLoc block runs against the
real HLoc (`pip install --no-deps ../shared/hloc`, as .ci/run does); where it is not
installed the test is skipped.
"""

import importlib.util
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import pytest

from mgnet_hloc.io import names_to_pair, read_matches
from mgnet_hloc.pairs import parse_pairs
from pipelines import demo

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

RUNNER = textwrap.dedent(
    """
    import json, sys
    if not any(type(f).__name__ == "MGNetHlocFinder" for f in sys.meta_path):  # not pip-installed
        from mgnet_hloc import hloc_plugin
        hloc_plugin.register()
    blocks = json.loads(sys.stdin.read())
    namespace = {"__name__": "__main__"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md python block {i + 1}", "exec"), namespace)
    keep, matches, scores = namespace["keep"], namespace["matches"], namespace["scores"]
    print(json.dumps({
        "matches_file": str(namespace["matches_file"]) if "matches_file" in namespace else None,
        "keep": [str(keep.dtype), list(keep.shape)], "matches": list(matches.shape),
        "scores": list(scores.shape), "kept": int(keep.sum()), "inliers": list(namespace["inliers"].shape),
        "out": {k: list(v.shape) for k, v in namespace["out"].items() if k in ("scores", "essential")},
    }))
    """
)


def python_blocks(text: str) -> list[str]:
    """The bodies of the ```python fenced blocks, in order."""
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_readme_python_blocks_run_as_pasted(tmp_path):  # 4-10 s: not slow
    text = README.read_text(encoding="utf-8")
    blocks = python_blocks(text)
    assert len(blocks) >= 2 and any("from hloc import" in b for b in blocks), "the HLoc and Python API examples"
    if importlib.util.find_spec("hloc") is None:
        pytest.skip("the README's HLoc example needs the real HLoc (pip install --no-deps ../shared/hloc)")
    demo.main(tmp_path / "outputs" / "demo" / "dataset", "tiny")  # what the demo writes there
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    # the HLoc block's result is `matches`, which the API block reuses: keep it under another name
    blocks = [b + ("\nmatches_file = matches\n" if "from hloc import" in b else "") for b in blocks]
    result = subprocess.run(
        [sys.executable, "-c", RUNNER],
        input=json.dumps(blocks),
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-5000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])

    # every output file the examples name is where they say
    named = sorted(set(re.findall(r"outputs/example/[\w.\-]+\.h5", "".join(blocks))))
    assert "outputs/example/feats-sift.h5" in named and len(named) >= 2, named
    for name in named:
        assert (tmp_path / name).is_file(), f"the README says {name} is written; it is not"
    matches_file = tmp_path / "outputs/example/feats-sift_matches-mgnet_pairs-db.h5"
    assert out["matches_file"] is not None and (tmp_path / out["matches_file"]).resolve() == matches_file
    pairs = parse_pairs(tmp_path / "outputs/example/pairs-db.txt")
    assert pairs
    with h5py.File(matches_file, "r") as fd:  # HLoc's layout: one group per pair, as HLoc stores it
        for name0, name1 in pairs:
            assert fd[names_to_pair(name0, name1)]["matches0"].dtype == "int16"
            assert len(read_matches(fd, name0, name1)[0]) > 0, (name0, name1)

    # keep is a boolean mask over the rows of matches; scores one per match
    m = out["matches"][0]
    assert out["keep"] == ["bool", [m]] and out["scores"] == [m] and out["matches"] == [m, 2]
    assert 0 < out["kept"] < m and out["inliers"] == [out["kept"], 2]
    assert out["out"] == {"scores": [1, 2000], "essential": [1, 3, 3]}


def test_readme_python_blocks_are_found():
    blocks = python_blocks("text\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb = a\n```\n")
    assert blocks == ["a = 1\n", "b = a\n"]
