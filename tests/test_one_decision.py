"""One decision function (issue 43): every entry point that turns MGNet's input into kept
matches (MGNetMatcher.forward, match_features, filter_matches, colmap_db, eval_pose, the
benchmark's agreement) calls MGNetMatcher.decide; none runs the network and a keep rule of its
own. Read with `ast` from every module of the package and the pipelines (fast, no data)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The pieces of the chain: the network on padded pairs, the keep scores, the keep rule.
CHAIN = {"mgnet_outputs", "keep_mask", "keep_score"}
# Where they may be named, (module file, function), and why.
ALLOWED = {
    ("mgnet_hloc/matcher.py", "mgnet_outputs"),  # its definition
    ("mgnet_hloc/matcher.py", "keep_mask"),
    ("mgnet_hloc/matcher.py", "MGNetMatcher.decide"),  # the one decision function
    ("mgnet_hloc/model.py", "keep_score"),  # its definition
    ("mgnet_hloc/model.py", "MGNet.forward"),  # the network's own "scores" output
    ("mgnet_hloc/evaluation/benchmark.py", "speed"),  # times the network alone
    ("mgnet_hloc/evaluation/benchmark.py", "compiled_speed"),  # times the network alone (decisions: decide)
    ("mgnet_hloc/evaluation/profiling.py", "network_regions"),  # times the network's blocks
    ("mgnet_hloc/evaluation/profiling.py", "network_operators"),
    ("mgnet_hloc/evaluation/eval_pose.py", "sweep_keep_rules"),  # other keep rules than the conf's, for the sweep
    ("mgnet_hloc/evaluation/eval_homography.py", "sweep_keep_rules"),
    ("mgnet_hloc/training/train.py", "validate"),  # training batches (padded, labelled), not pairs of features
}


def chain_uses(path: Path, root: Path = ROOT) -> set[tuple[str, str]]:
    """(file, enclosing Class.function) of every call of a function of CHAIN, and its definition."""
    uses = set()
    tree = ast.parse(path.read_text(), str(path))

    def visit(node: ast.AST, scope: list[str]):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                if isinstance(child, ast.FunctionDef) and child.name in CHAIN:
                    uses.add((path.relative_to(root).as_posix(), child.name))
                visit(child, [*scope, child.name])
                continue
            func = child.func if isinstance(child, ast.Call) else None
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
            if name in CHAIN:
                uses.add((path.relative_to(root).as_posix(), ".".join(scope) or "<module>"))
            visit(child, scope)

    visit(tree, [])
    return uses


def all_uses() -> set[tuple[str, str]]:
    files = [*sorted((ROOT / "mgnet_hloc").rglob("*.py")), *sorted((ROOT / "pipelines").rglob("*.py"))]
    return set().union(*(chain_uses(f) for f in files))


def test_no_entry_point_runs_the_decision_chain_itself():
    assert all_uses() - ALLOWED == set()


def test_the_check_sees_a_bypass(tmp_path):
    module = ROOT / "mgnet_hloc" / "matcher.py"
    bypass = "def kept(model, matcher, p):\n    return keep_mask(mgnet_outputs(model, [p.corr])[0]['scores'], 0.5)\n"
    copy = tmp_path / "mgnet_hloc" / "bypass.py"
    copy.parent.mkdir()
    copy.write_text(module.read_text() + "\n\n" + bypass)
    assert ("mgnet_hloc/bypass.py", "kept") in chain_uses(copy, tmp_path)


def test_every_allowed_place_still_exists():
    """An entry of ALLOWED that nothing uses any more is stale: remove it."""
    assert ALLOWED - all_uses() == set()
