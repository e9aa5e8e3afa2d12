""" "mgnet" as an HLoc matcher: the .pth import hook, against the real HLoc.

Every check runs in a fresh interpreter, so that neither `hloc` nor the finder leaks into
this process. `_run(code, pth=True)` starts Python with -S (no site-packages processing, so
no installed copy of our .pth), gives it this interpreter's sys.path, and processes a
temporary site directory holding exactly PTH_LINE the way site.py does. With hloc=True the
code imports the HLoc installed here (`pip install --no-deps ../shared/hloc`, as .ci/run
does; the check is skipped without it); with hloc=False an installed HLoc is hidden from
the interpreter's path finder, as if it were not installed.
"""

import base64
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import shutil
import site
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

from mgnet_hloc import hloc_plugin

ROOT = Path(__file__).resolve().parents[1]
NO_HLOC = "the real HLoc is not installed (pip install --no-deps ../shared/hloc)"

# Run before the code when hloc=False: the path finder, wrapped so that it finds no `hloc`
# package or module (the wrapper imports nothing; its type is not named MGNetHlocFinder).
HIDE_HLOC = """
import sys
class HlocHidden:
    def __init__(self, finder):
        self.finder = finder
    def find_spec(self, name, path=None, target=None):
        if name == "hloc" or name.startswith("hloc."):
            return None
        return self.finder.find_spec(name, path, target)
    def __getattr__(self, name):
        return getattr(self.finder, name)
sys.meta_path[:] = [HlocHidden(f) if getattr(f, "__name__", "") == "PathFinder" else f for f in sys.meta_path]
"""


def _hloc_package() -> Path:
    """The folder of the installed `hloc` package; skips the test where there is none."""
    spec = importlib.util.find_spec("hloc")
    if spec is None or spec.origin is None:
        pytest.skip(NO_HLOC)
    return Path(spec.origin).parent


def _run(code, tmp_path, hloc=True, pth=True, flags=("-S",)):
    """Run `code` in a fresh interpreter; return its stdout parsed as JSON (last line)."""
    if hloc:
        _hloc_package()
    path = [str(ROOT)] + [p for p in sys.path if p and Path(p).is_dir()]
    prelude = "" if hloc else HIDE_HLOC
    if pth:
        site_dir = tmp_path / "site"
        site_dir.mkdir(exist_ok=True)
        (site_dir / hloc_plugin.PTH_NAME).write_text(hloc_plugin.PTH_LINE, encoding="utf-8")
        # Twice, as some site.py runs do: the finder must still be registered once.
        prelude += f"import site; site.addsitedir({str(site_dir)!r}); site.addsitedir({str(site_dir)!r})\n"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    result = subprocess.run(
        [sys.executable, *flags, "-c", prelude + textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1]), result.stderr


def test_pth_registers_one_finder_and_imports_nothing(tmp_path):
    out, stderr = _run(
        """
        import json, sys
        finders = [f for f in sys.meta_path if type(f).__name__ == "MGNetHlocFinder"]
        other = finders[0].find_spec("hloc.matchers.superglue", None)
        print(json.dumps({
            "finders": len(finders), "other": repr(other),
            "imported": sorted(m for m in ("torch", "mgnet_hloc", "hloc", "importlib.util")
                               if m in sys.modules),
        }))
        """,
        tmp_path,
        hloc=False,
    )
    assert out == {"finders": 1, "other": "None", "imported": []}
    assert stderr == ""


def test_without_hloc_the_module_is_missing_as_usual(tmp_path):
    out, _ = _run(
        """
        import json, sys
        try:
            import hloc.matchers.mgnet
        except ModuleNotFoundError as e:
            print(json.dumps({"missing": e.name, "torch": "torch" in sys.modules}))
        """,
        tmp_path,
        hloc=False,
    )
    assert out == {"missing": "hloc", "torch": False}


def test_importing_our_package_does_not_import_hloc(tmp_path):
    out, _ = _run(
        """
        import json, sys
        import mgnet_hloc, mgnet_hloc.hloc_plugin
        print(json.dumps(sorted(m for m in sys.modules if m == "hloc" or m.startswith("hloc."))))
        """,
        tmp_path,
    )
    assert out == []


def test_dynamic_load_finds_exactly_one_basemodel(tmp_path):
    out, stderr = _run(
        """
        import json, sys
        from hloc import matchers
        from hloc.utils.base_model import BaseModel, dynamic_load
        Model = dynamic_load(matchers, "mgnet")
        module = sys.modules["hloc.matchers.mgnet"]
        print(json.dumps({
            "name": Model.__name__, "module": Model.__module__,
            "basemodel": issubclass(Model, BaseModel), "file": module.__file__,
            "attr": matchers.mgnet is module,
        }))
        """,
        tmp_path,
    )
    assert out == {
        "name": "MGNet",
        "module": "hloc.matchers.mgnet",
        "basemodel": True,
        "file": str(ROOT / "mgnet_hloc" / "hloc_matcher.py"),
        "attr": True,
    }
    assert stderr == ""


FORWARD = """
import json, torch
from hloc import matchers
from hloc.utils.base_model import dynamic_load
from mgnet_hloc import load_model, save_checkpoint
from mgnet_hloc.matcher import MGNetMatcher
from mgnet_hloc.nearest_neighbor import match_nearest_neighbor

torch.manual_seed(0)
torch.set_num_threads(1)
unit = lambda d: d / d.norm(dim=0, keepdim=True)
desc1 = unit(torch.randn(128, 60))
# 40 noisy copies of image-1 descriptors and 20 unrelated ones, as HLoc reads them
desc0 = unit(torch.cat([desc1[:, torch.randperm(60)[:40]] + 0.3 * torch.randn(128, 40),
                        torch.randn(128, 20)], 1))
data = {}
for i, desc in enumerate((desc0, desc1)):
    n = desc.shape[1]
    data.update({f"keypoints{i}": torch.rand(1, n, 2) * torch.tensor([640.0, 480.0]),
                 f"descriptors{i}": desc[None], f"scores{i}": torch.rand(1, n),
                 f"image_size{i}": torch.tensor([[640.0, 480.0]]),
                 f"image{i}": torch.empty((1, 480, 640))})
ckpt, ckpt_all = "ckpt.pt", "ckpt_all.pt"
save_checkpoint(ckpt, load_model(None, "cpu"))
from mgnet_hloc.model import MGNet
save_checkpoint(ckpt_all, MGNet({"input_matches": "all"}))  # weights for all nearest neighbours
Model = dynamic_load(matchers, "mgnet")

@torch.no_grad()
def run(**opts):  # as HLoc's match_features sets the model up and calls it
    model = Model({"name": "mgnet", **opts}).eval().to("cpu")
    return model(data)

out = {}
pred = run(weights=None)
m, s = pred["matches0"], pred["matching_scores0"]
out["random_init"] = [list(m.shape), str(m.dtype), list(s.shape), str(s.dtype),
                      bool(((m >= -1) & (m < 60)).all()), bool(((s >= 0) & (s <= 1)).all())]


def pairs(pred):  # (M, 2) index pairs of matches0
    m = pred["matches0"][0]
    i = torch.nonzero(m > -1)[:, 0]
    return torch.stack([i, m[i]], -1)

nn_mutual = match_nearest_neighbor(desc0, desc1)
nn_ratio = match_nearest_neighbor(desc0, desc1, ratio_threshold=0.9, mutual_check=False)
out["nn_differ"] = nn_mutual.shape != nn_ratio.shape or not torch.equal(nn_mutual, nn_ratio)
keep_all = run(weights=ckpt, threshold=-1.0)
out["keep_all_is_nn"] = torch.equal(pairs(keep_all), nn_mutual)
out["keep_all_nn_options"] = torch.equal(
    pairs(run(weights=ckpt_all, threshold=-1.0, do_mutual_check=False, ratio_threshold=0.9)), nn_ratio)
none = run(weights=ckpt, threshold=1.0)
out["keep_none"] = [int((none["matches0"] > -1).sum()), float(none["matching_scores0"].abs().sum())]
scores = keep_all["matching_scores0"][0][pairs(keep_all)[:, 0]]
threshold = float(scores.median())
via_hloc = run(weights=ckpt, threshold=threshold)
out["threshold_keeps_above"] = torch.equal(pairs(via_hloc), pairs(keep_all)[scores > threshold])
direct = MGNetMatcher({"weights": ckpt, "threshold": threshold})(data)
out["same_as_matcher"] = all(torch.equal(direct[k], via_hloc[k]) for k in direct)
on = lambda model: str(next(model.parameters()).device)
out["device"] = [on(Model({"name": "mgnet", "weights": None}).to("meta")),
                 on(Model({"name": "mgnet", "weights": None, "device": "cpu"}).to("meta"))]
try:
    Model({"name": "mgnet", "weights": None, "treshold": 0.3})
except ValueError as e:
    out["unknown_option"] = "treshold" in str(e)
print(json.dumps(out))
"""


def test_forward_and_options_pass_through(tmp_path):
    """HLoc's conf["model"] reaches MGNetMatcher: weights, threshold, NN settings, device;
    outputs in HLoc's shapes and dtypes."""
    out, _ = _run(FORWARD, tmp_path)
    assert out == {
        "random_init": [[1, 60], "torch.int64", [1, 60], "torch.float32", True, True],
        "nn_differ": True,
        "keep_all_is_nn": True,
        "keep_all_nn_options": True,
        "keep_none": [0, 0.0],
        "threshold_keeps_above": True,
        "same_as_matcher": True,
        "device": ["meta", "cpu"],
        "unknown_option": True,
    }


def test_register_by_hand(tmp_path):
    """Without any .pth processing (python -S), register() makes the matcher importable."""
    out, _ = _run(
        """
        import json, sys
        from mgnet_hloc import hloc_plugin
        from hloc import matchers
        from hloc.utils.base_model import dynamic_load
        hloc_plugin.register(); hloc_plugin.register()
        print(json.dumps([sum(type(f).__name__ == "MGNetHlocFinder" for f in sys.meta_path),
                          dynamic_load(matchers, "mgnet").__module__]))
        """,
        tmp_path,
        pth=False,
    )
    assert out == [1, "hloc.matchers.mgnet"]


def test_hloc_own_matcher_module_wins(tmp_path):
    """A `hloc/matchers/mgnet.py` inside HLoc is found before ours (the finder comes last):
    a copy of the installed HLoc (it is not ours to write into) with such a file, first on
    sys.path."""
    copy = tmp_path / "hloc_copy"
    shutil.copytree(_hloc_package(), copy / "hloc", ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "hloc" / "matchers" / "mgnet.py").write_text("OWN = True\n")
    code = (
        f"import sys; sys.path.insert(0, {str(copy)!r}); import json, hloc.matchers.mgnet as m; "
        "print(json.dumps([hasattr(m, 'OWN'), m.__file__]))"
    )
    out, _ = _run(code, tmp_path)
    assert out == [True, str(copy / "hloc" / "matchers" / "mgnet.py")]


def _installed_distribution():
    """mgnet-hloc as pip installed it into a site directory (not a stray egg-info in the repo)."""
    site_dirs = [*site.getsitepackages(), site.getusersitepackages()]
    return next(iter(importlib.metadata.distributions(name="mgnet-hloc", path=site_dirs)), None)


def test_installed_pth_is_current_and_active(tmp_path):
    """The environment's install (CI: pip install -e .) put PTH_LINE into site-packages."""
    dist = _installed_distribution()
    if dist is None:
        pytest.skip("mgnet-hloc is not installed (pip install -e .); the hook is not active")
    listed = [f for f in dist.files or [] if f.name == hloc_plugin.PTH_NAME]
    assert listed, f"{hloc_plugin.PTH_NAME} missing from the install: reinstall with pip install -e ."
    assert Path(dist.locate_file(listed[0])).read_text(encoding="utf-8") == hloc_plugin.PTH_LINE, (
        f"{hloc_plugin.PTH_NAME} is stale: reinstall with pip install -e ."
    )
    out, stderr = _run(
        """
        import json, sys
        print(json.dumps({
            "finders": sum(type(f).__name__ == "MGNetHlocFinder" for f in sys.meta_path),
            "torch": "torch" in sys.modules, "mgnet_hloc": "mgnet_hloc" in sys.modules,
        }))
        """,
        tmp_path,
        hloc=False,
        pth=False,
        flags=(),
    )
    assert out == {"finders": 1, "torch": False, "mgnet_hloc": False}
    assert stderr == ""


def test_startup_files_are_current():
    """The files the build puts at the wheel root hold exactly PTH_LINE and START_LINE."""
    startup = ROOT / "mgnet_hloc" / "startup"
    assert (startup / hloc_plugin.PTH_NAME).read_text(encoding="utf-8") == hloc_plugin.PTH_LINE
    assert (startup / hloc_plugin.START_NAME).read_text(encoding="utf-8") == hloc_plugin.START_LINE


def test_start_entry_point_registers_the_finder(tmp_path):
    """The .start entry point (PEP 829) resolved and called as site.py does it."""
    out, _ = _run(
        f"""
        import json, pkgutil, sys
        pkgutil.resolve_name({hloc_plugin.START_LINE.strip()!r})()
        no_torch = "torch" not in sys.modules
        import hloc.matchers.mgnet as m
        print(json.dumps([no_torch, m.__name__, sum(type(f).__name__ == "MGNetHlocFinder" for f in sys.meta_path)]))
        """,
        tmp_path,
        pth=False,
    )
    assert out == [True, "hloc.matchers.mgnet", 1]


def _project_copy(tmp_path):
    """The files a build reads, copied so that the build leaves the checkout untouched."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src)
    for name in ("mgnet_hloc", "pipelines"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    return src


@pytest.mark.parametrize("hook", ["build_wheel", "build_editable"])
def test_wheels_ship_the_startup_files(tmp_path, hook):
    """Both the wheel (pip install .) and the editable wheel (pip install -e .) carry the
    .pth and the .start at their root, listed with their hashes in RECORD; the wheel also
    the weights and the subpackages (training, training.data, evaluation)."""
    missing = [m for m in ("hatchling", "editables") if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} (the build backend's) not installed here; .ci/run installs both ways")
    src = _project_copy(tmp_path)
    out_dir = tmp_path / "dist"
    result = subprocess.run(
        [sys.executable, "-c", f"import hatchling.build as b; print(b.{hook}({str(out_dir)!r}))"],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    wheel = out_dir / result.stdout.strip().splitlines()[-1]
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        record = next(n for n in names if n.endswith(".dist-info/RECORD"))
        rows = [line.split(",") for line in zf.read(record).decode().splitlines()]
        for name, line in (
            (hloc_plugin.PTH_NAME, hloc_plugin.PTH_LINE),
            (hloc_plugin.START_NAME, hloc_plugin.START_LINE),
        ):
            data = zf.read(name)
            assert data.decode("utf-8") == line
            digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            assert [name, f"sha256={digest}", str(len(data))] in rows
    if hook == "build_wheel":
        assert "mgnet_hloc/weights/mgnet_default.pt" in names
        for package in ("training", "training/data", "evaluation"):
            assert f"mgnet_hloc/{package}/__init__.py" in names, package
        assert not any(n.startswith("mgnet_hloc/startup/") for n in names)
