"""Every command-line entry point (issue 31 item 5): `parser()` with `python -m` usage, one
spelling (underscores), help for every option, `cli(argv)` callable from tests; a user
error is one line `error: ...` naming the file at fault, exit status 1, and
MGNET_HLOC_TRACEBACK=1 shows the traceback instead; no `*.lock` file stays behind."""

import argparse
import importlib
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mgnet_hloc import cli as command_line, io

ROOT = Path(__file__).resolve().parent.parent
MODULES = sorted(
    ".".join(path.relative_to(ROOT).with_suffix("").parts)
    for folder in ("mgnet_hloc", "pipelines")
    for path in (ROOT / folder).rglob("*.py")
    if 'if __name__ == "__main__":' in path.read_text() and path.name != "cli.py"
)


def test_every_entry_module_is_found():
    assert len(MODULES) >= 18, MODULES
    for module in MODULES:
        source = (ROOT / Path(*module.split("."))).with_suffix(".py").read_text()
        assert source.rstrip().endswith('if __name__ == "__main__":\n    sys.exit(cli())'), module


@pytest.mark.parametrize("module", MODULES)
def test_parser_conventions(module, capsys):
    mod = importlib.import_module(module)
    parser = mod.parser()
    assert parser.prog == f"python -m {module}"
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for option in action.option_strings:
            assert option.startswith("--") and "-" not in option[2:], (module, option)
        assert action.help and action.help is not argparse.SUPPRESS, (module, action.option_strings)
    with pytest.raises(SystemExit) as exit:
        mod.cli(["--help"])
    assert exit.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: python -m {module}")


def test_unknown_option_is_one_line(capsys):
    from mgnet_hloc import match_features

    with pytest.raises(SystemExit) as exit:
        match_features.cli(["--pairs", "p.txt", "--bogus"])
    assert exit.value.code == 1  # as every user error (README)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: unrecognized arguments: --bogus")


def _features(path, names=("a.jpg", "b.jpg")):
    rs = np.random.RandomState(0)
    feats = {}
    for name in names:
        desc = rs.randn(32, 40)
        feats[name] = {
            "keypoints": (rs.rand(40, 2) * [640, 480]).astype(np.float32),
            "descriptors": (desc / np.linalg.norm(desc, axis=0)).astype(np.float32),
            "scores": np.zeros(40, np.float32),
            "image_size": np.array([640, 480]),
        }
    io.write_features(path, feats)
    return path


def _match(tmp_path, *extra, pairs=(("a.jpg", "b.jpg"),), features=None):
    from mgnet_hloc import match_features

    pairs_file = tmp_path / "pairs.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    features = features or _features(tmp_path / "feats.h5")
    args = ["--pairs", str(pairs_file), "--features", str(features), "--matches", str(tmp_path / "m.h5")]
    return match_features.cli(args + list(extra))


def _one_error_line(capsys, *names):
    err = capsys.readouterr().err.splitlines()
    errors = [line for line in err if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err), err
    for name in names:
        assert str(name) in errors[0], (name, errors[0])
    return errors[0]


def test_user_errors_are_one_line_naming_the_file(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(command_line.TRACEBACK_VARIABLE, raising=False)
    missing = tmp_path / "absent.pt"
    assert _match(tmp_path, "--weights", str(missing)) == 1
    _one_error_line(capsys, missing)
    text = tmp_path / "notes.pt"
    text.write_text("hello, not weights\n")
    assert _match(tmp_path, "--weights", str(text)) == 1
    line = _one_error_line(capsys, text, "not an MGNet checkpoint")
    assert not line.rstrip().endswith(": 101")
    assert _match(tmp_path, "--conf", "NN-ratio", pairs=[("a.jpg", "ghost.jpg")]) == 1
    _one_error_line(capsys, "ghost.jpg", "('a.jpg', 'ghost.jpg')", tmp_path / "feats.h5")
    whole = (tmp_path / "feats.h5").read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(whole[: len(whole) // 2])
    assert _match(tmp_path, "--conf", "NN-ratio", features=truncated) == 1
    _one_error_line(capsys, truncated)
    assert not list(tmp_path.rglob("*.lock"))


def test_traceback_variable_shows_the_exception(tmp_path, monkeypatch):
    monkeypatch.setenv(command_line.TRACEBACK_VARIABLE, "1")
    with pytest.raises(ValueError, match="not an MGNet checkpoint"):
        (tmp_path / "notes.pt").write_text("hello\n")
        _match(tmp_path, "--weights", str(tmp_path / "notes.pt"))


def test_no_lock_file_remains(tmp_path, capsys):
    assert _match(tmp_path, "--conf", "NN-ratio") == 0
    assert io.read_matches(tmp_path / "m.h5", "a.jpg", "b.jpg")[0].shape
    assert not list(tmp_path.rglob("*.lock"))
    assert _match(tmp_path, "--conf", "NN-ratio", pairs=[("a.jpg", "ghost.jpg")]) == 1
    assert not list(tmp_path.rglob("*.lock"))
    lock = tmp_path / "x.h5.lock"  # one a killed process left: removed by the next holder
    lock.write_text("")
    with io.exclusive_lock(lock):
        assert lock.exists()
    assert not lock.exists()


def test_module_runs_as_python_m(tmp_path):
    result = subprocess.run(
        ["python", "-m", "pipelines.pairs", "--output", str(tmp_path / "p.txt"), "--num_matched", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 1 and result.stderr.strip().splitlines() == [
        "error: give --model (covisibility) or --features (retrieval)"
    ]
