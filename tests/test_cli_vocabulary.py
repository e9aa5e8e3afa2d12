"""One vocabulary (issue 43 item 5): an option means the same thing in every command.

Every module of mgnet_hloc and pipelines with a `parser()` is read: its options, their help,
defaults and choices. Two names for one thing fail (SYNONYMS: the names a newcomer met beside
the one kept), as do matcher names other than HLoc's conf names, two `--device` defaults or
helps, and a required option whose help shows a default. A bad argument is one line `error:`
on stderr, nothing on stdout, exit status 1 (as every other user error, README).
"""

from __future__ import annotations

import argparse
import importlib
import io
import logging
import re
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from mgnet_hloc import cli as command_line
from mgnet_hloc.match_features import confs as match_confs
from test_cli import _features  # a features file of two images

ROOT = Path(__file__).resolve().parent.parent
PARSER_MODULES = sorted(
    ".".join(path.relative_to(ROOT).with_suffix("").parts)
    for folder in ("mgnet_hloc", "pipelines")
    for path in (ROOT / folder).rglob("*.py")
    if "\ndef parser(" in path.read_text()
)

# a name met in some command -> the name every command uses for that thing
SYNONYMS = {
    "--methods": "--matchers",  # the matchers compared, by their HLoc conf names
    "--filters": "--matchers",
    "--mgnet_precision": "--precision",  # MGNet's matrix products: auto | fp32 | bf16 | fp16
    "--dtype": "--precision",
    "--results_path": "--output",  # one file written
    "--output_path": "--output",
    "--out": "--output",
    "--output_dir": "--export_dir",  # the output folder
    "--out_dir": "--export_dir",
    "--outdir": "--export_dir",
    "--checkpoint_path": "--weights",
    "--gpu": "--device",
    "--demo": "--demo_conf",  # a pipeline's conf of another module is --<module>_conf
    "--cuda": "--device",
}
# matcher names that are no conf of match_features: the ceilings and variants that only the
# evaluations compute (their help says what each is)
EVALUATION_ONLY = {"mgnet+ransac", "NN-mutual+GT", "NN+GT", "colmap"}


def _options() -> dict[str, list[tuple[str, argparse.Action]]]:
    """{option string: [(module, action), ...]} over every parser."""
    found: dict[str, list] = {}
    for module in PARSER_MODULES:
        for action in importlib.import_module(module).parser()._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for option in action.option_strings:
                found.setdefault(option, []).append((module, action))
    return found


def test_every_parser_module_is_read():
    assert len(PARSER_MODULES) >= 20 and "mgnet_hloc.evaluation.eval_pose" in PARSER_MODULES, PARSER_MODULES
    assert "pipelines.aachen" in PARSER_MODULES and "mgnet_hloc.match_features" in PARSER_MODULES


def test_no_two_names_for_one_thing():
    assert command_line.RENAMED.items() <= SYNONYMS.items()
    options = _options()
    met = {option: sorted(m for m, _ in options[option]) for option in SYNONYMS if option in options}
    assert not met, f"say {', '.join(f'{SYNONYMS[o]} (not {o}: {m})' for o, m in met.items())}"


def test_weights_is_one_checkpoint_everywhere():
    """--weights names MGNet's weights ("default", a path or "none"), one value in every
    command; extra checkpoints compared beside them are --other_weights."""
    takes_many = [m for m, action in _options()["--weights"] if action.nargs not in (None, "?")]
    assert not takes_many, takes_many


def test_matchers_are_named_as_hloc_confs():
    """Every option that takes matchers is --matchers and its names are match_features' confs
    (HLoc's names: mgnet, mgnet+adalam, NN-ratio, NN-mutual, AdaLAM, ...), or evaluation-only ones."""
    known = set(match_confs) | EVALUATION_ONLY
    for option, uses in _options().items():
        for module, action in uses:
            choices = set(action.choices or ())
            if choices & {"mgnet", "NN-ratio", "MGNet", "MGNet+RANSAC", "AdaLAM"} and option != "--conf":
                assert option == "--matchers", (module, option)
                assert choices <= known, (module, sorted(choices - known))


def test_one_precision_option():
    """MGNet's precision is --precision, with the same choices everywhere."""
    uses = _options()["--precision"]
    assert {m for m, _ in uses} >= {"mgnet_hloc.match_features", "mgnet_hloc.evaluation.eval_pose"}
    for module, action in uses:
        assert list(action.choices) == ["auto", "fp32", "bf16", "fp16"], module
        assert action.default is None, module


def test_one_device_default():
    """--device: the same default (None: CUDA when available) and help in every command, and
    match_features has one."""
    uses = _options()["--device"]
    assert "mgnet_hloc.match_features" in {m for m, _ in uses}
    differ = [
        (module, action.default, action.help)
        for module, action in uses
        if action.default is not None or action.help != command_line.DEVICE_HELP or action.choices
    ]
    assert not differ, f"--device differs from default None, {command_line.DEVICE_HELP!r}: {differ}"


def test_same_name_same_kind():
    """An option taking one value in one command and a list or a flag in another means two things."""
    kinds: dict[str, set] = {}
    for option, uses in _options().items():
        for _, action in uses:
            flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
            kinds.setdefault(option, set()).add("flag" if flag else "value")
    assert not [o for o, k in kinds.items() if len(k) > 1]


def test_output_is_a_file_and_export_dir_a_folder():
    for module, action in _options().get("--export_dir", []):
        assert "folder" in action.help, (module, action.help)
    for module, action in _options().get("--output", []):  # one path: a file (or a COLMAP model)
        assert action.nargs is None and "output folder" not in action.help, (module, action.help)


@pytest.mark.parametrize("module", PARSER_MODULES)
def test_required_options_show_no_default(module):
    parser = importlib.import_module(module).parser()
    text = " ".join(parser.format_help().split())
    for action in parser._actions:
        if action.required and action.option_strings:
            help = " ".join(action.help.split())
            assert f"{help} (default: " not in text, (module, action.option_strings)


@pytest.mark.parametrize("module", PARSER_MODULES)
def test_bad_argument_is_one_line_exit_1(module):
    """An unknown option (or the required ones missing): exit status 1, one `error:` line on
    stderr, nothing on stdout (no usage printed before it)."""
    mod = importlib.import_module(module)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err), pytest.raises(SystemExit) as exit:
        mod.cli(["--no_such_option"])
    assert exit.value.code == 1, (module, exit.value.code)
    assert out.getvalue() == "", module
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert "--no_such_option" in lines[0] or "arguments are required" in lines[0], lines


def test_bad_choice_is_one_line_exit_1(tmp_path):
    from mgnet_hloc import match_features

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err), pytest.raises(SystemExit) as exit:
        match_features.cli(["--pairs", str(tmp_path / "p.txt"), "--conf", "MGNet"])
    assert exit.value.code == 1 and out.getvalue() == ""
    assert re.fullmatch(r"error: argument --conf: invalid choice: 'MGNet' .*\n", err.getvalue())


def _run(cli, argv):
    """(exit status, stdout, stderr) of cli(argv), the mgnet_hloc logger's output included."""
    from mgnet_hloc import logger

    out, err = io.StringIO(), io.StringIO()
    streams = [(h, h.setStream(err)) for h in logger.handlers if isinstance(h, logging.StreamHandler)]
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                status = cli(argv)
            except SystemExit as exit:
                status = exit.code
    finally:
        for handler, stream in streams:
            handler.setStream(stream)
    return status, out.getvalue(), err.getvalue()


def test_eval_pose_matchers_by_hloc_names(monkeypatch):
    """--matchers mgnet mgnet+adalam ... (not --methods MGNet MGNet+AdaLAM), --precision (not
    --mgnet_precision): mapped to the method names and conf key that results files keep."""
    from mgnet_hloc.evaluation import eval_pose

    calls = []
    monkeypatch.setattr(eval_pose, "main", lambda *args: calls.append(args))
    argv = ["--export_dir", "out", "--matchers", "mgnet", "mgnet+adalam", "NN-ratio", "AdaLAM", "NN+GT"]
    assert eval_pose.cli(argv + ["--precision", "fp32"]) == 0
    assert calls[0][5] == ["MGNet", "MGNet+AdaLAM", "NN-ratio", "AdaLAM", "NN+GT"]
    assert calls[0][6]["mgnet_precision"] == "fp32"
    for old in (["--methods", "MGNet"], ["--matchers", "MGNet"], ["--mgnet_precision", "fp32"]):
        status, out, err = _run(eval_pose.cli, ["--export_dir", "out", *old])
        assert status == 1 and out == "" and len(err.splitlines()) == 1, (old, err)
        assert old[0] == "--matchers" or f"{old[0]} is {command_line.RENAMED[old[0]]} now" in err, err
    assert eval_pose.methods_of(eval_pose.DEFAULT_MATCHERS) == list(eval_pose.DEFAULT_METHODS)
    assert set(eval_pose.MATCHERS.values()) == set(eval_pose.METHODS)


def test_eval_homography_matchers_by_hloc_names(monkeypatch):
    from mgnet_hloc.evaluation import eval_homography

    calls = []
    monkeypatch.setattr(eval_homography, "main", lambda *args: calls.append(args))
    argv = ["--sequences", "s", "--export_dir", "out", "--matchers", "mgnet", "mgnet-planar", "--output", "r.json"]
    assert eval_homography.cli(argv) == 0
    assert calls[0][3] == ["MGNet", "MGNet-probability"] and calls[0][6] == Path("r.json")
    assert set(eval_homography.MATCHERS.values()) == set(eval_homography.METHODS)


def test_match_features_device(monkeypatch):
    from mgnet_hloc import match_features

    calls = []
    monkeypatch.setattr(match_features, "main", lambda conf, *args, **kwargs: calls.append(conf))
    assert match_features.cli(["--pairs", "p.txt", "--device", "cpu"]) == 0
    assert calls[0]["model"]["device"] == "cpu" and match_features.confs["mgnet"]["model"].get("device") is None


def test_eval_pose_user_error_prints_one_line_and_leaves_nothing(tmp_path):
    """A missing scene: one line naming it (no PosixPath(...)), no config dump before it, no
    empty export folder left behind."""
    from mgnet_hloc.evaluation import eval_pose

    export = tmp_path / "new" / "eval"
    argv = ["--strecha", str(tmp_path / "absent"), "--export_dir", str(export), "--matchers", "NN-ratio"]
    status, out, err = _run(eval_pose.cli, argv)
    assert status == 1 and out == "", (status, out)
    assert err.splitlines() == [
        f"error: Strecha scene {tmp_path / 'absent'} not found: not a directory and no --strecha_dir is given"
    ]
    assert not (tmp_path / "new").exists()
    status, out, err = _run(
        eval_pose.cli,
        ["--pairs", str(tmp_path / "absent.txt"), "--image_dir", str(tmp_path), "--export_dir", str(export)],
    )
    assert status == 1 and out == "" and len(err.splitlines()) == 1 and "absent.txt" in err, err
    assert not (tmp_path / "new").exists()


def test_extract_features_user_error_prints_one_line(tmp_path):
    from mgnet_hloc import extract_features

    status, out, err = _run(
        extract_features.cli, ["--image_dir", str(tmp_path / "absent"), "--export_dir", str(tmp_path / "out")]
    )
    assert (
        status == 1 and out == "" and err.splitlines() == [f"error: Image folder {tmp_path / 'absent'} does not exist."]
    )
    assert not (tmp_path / "out").exists()


def test_misspelt_option_is_an_error_also_where_the_output_exists(tmp_path):
    """match_features and extract_features check the conf before deciding that nothing is
    left to do: a misspelt HLoc option is not ignored on a re-run."""
    from mgnet_hloc import extract_features, match_features

    features = _features(tmp_path / "feats.h5")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.jpg b.jpg\n")
    matches = tmp_path / "m.h5"
    match_features.main(match_features.confs["NN-ratio"], pairs, features, matches=matches)
    misspelt = {"output": "x", "model": {"name": "nearest_neighbor", "ratio_treshold": 0.8}}
    with pytest.raises(ValueError, match="ratio_treshold"):
        match_features.main(misspelt, pairs, features, matches=matches)
    mgnet = {**match_features.confs["mgnet"], "model": {**match_features.confs["mgnet"]["model"], "treshold": 0.5}}
    with pytest.raises(ValueError, match="treshold"):
        match_features.main(mgnet, pairs, features, matches=matches)

    (tmp_path / "images").mkdir()
    conf = extract_features.confs["sift-4096"]
    misspelt = {**conf, "model": {**conf["model"], "max_keypoint": 512}}
    with pytest.raises(ValueError, match="max_keypoint"):  # every image is in feats.h5 already
        extract_features.main(misspelt, tmp_path / "images", feature_path=features, image_list=["a.jpg", "b.jpg"])
    for bad in ({**conf, "preprocesing": {}}, {**conf, "model": {**conf["model"], "name": "superpoint"}}):
        with pytest.raises(ValueError, match="preprocesing|superpoint"):
            extract_features.main(bad, tmp_path / "images", feature_path=features, image_list=["a.jpg"])
    for name in extract_features.confs:
        extract_features.check_conf(extract_features.confs[name])
