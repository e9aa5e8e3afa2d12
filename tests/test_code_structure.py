"""The code's layers and sizes (issues 31 and 43): the library never imports the application,
its modules import each other without a cycle, and no function grows past MAX_LINES. The
core (what HLoc's "mgnet", filter_matches and colmap_db import) imports neither
mgnet_hloc.training nor mgnet_hloc.evaluation and stays within MAX_CORE_LINES; training never
imports evaluation, and evaluation imports training only where EVALUATION_USES_TRAINING says why.
No pipeline stage takes a whole options object (issue 43 item 7): only ORCHESTRATORS do.

Imports are read with `ast` from every module, those inside functions included (a lazy
import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "mgnet_hloc"
APPLICATION = "pipelines"
MAX_LINES = 80
# the plugin's core: the import closure of HLoc's "mgnet" (hloc_matcher), filter_matches and colmap_db
CORE = (f"{PACKAGE}.hloc_matcher", f"{PACKAGE}.filter", f"{PACKAGE}.colmap_db")
MAX_CORE_LINES = 3500
TRAINING = f"{PACKAGE}.training"
EVALUATION = f"{PACKAGE}.evaluation"
# (evaluation module, training module or package it may import): why. Any other import from
# evaluation into training fails, as does any from training into evaluation.
EVALUATION_USES_TRAINING = {
    (f"{EVALUATION}.eval_pose", f"{TRAINING}.data"): "the evaluation scenes (Strecha, COLMAP models, data "
    "manifests, photos reconstructed) read and their features cached by the readers that build the training data",
    (f"{EVALUATION}.eval_pose", f"{TRAINING}.night"): "day-night pairs (--night): the seeded night renderings "
    "that training augments with",
    (f"{EVALUATION}.benchmark", f"{TRAINING}.train"): "--training: the speed of training steps",
    (f"{EVALUATION}.benchmark", f"{TRAINING}.losses"): "--training: the loss of those steps",
    (f"{EVALUATION}.benchmark", f"{TRAINING}.data"): "--training: their batches of synthetic pairs",
}
# the functions of pipelines/ that may take a whole options object (a class of pipelines/ named *Options)
ORCHESTRATORS = {"run", "_checked", "options_from_arguments", "main", "cli"}


def module_files(package: str) -> dict[str, Path]:
    """{dotted module name: file} for every .py file of a package folder."""
    modules = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imported_modules(module: str, path: Path, known: set[str]) -> set[str]:
    """The absolute names of what `module` imports anywhere in its file: each imported
    module, its parent packages (Python runs them first), and for `from X import name`
    the submodule X.name where that is one of `known`; also constant-string
    importlib.import_module / __import__ calls."""
    is_package = path.name == "__init__.py"
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = resolve(module, is_package, node.level, node.module)
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known)
        elif isinstance(node, ast.Call) and dynamic_import(node):
            names.add(node.args[0].value)
    return {parent for name in names for parent in parents(name)}


def resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module of a (possibly relative) `from ... import`."""
    if not level:
        return name
    package = module.split(".") if is_package else module.split(".")[:-1]
    base = package[: len(package) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def dynamic_import(call: ast.Call) -> bool:
    """importlib.import_module("x") or __import__("x"), with a constant absolute name."""
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    return (
        name in ("import_module", "__import__")
        and bool(call.args)
        and isinstance(call.args[0], ast.Constant)
        and isinstance(call.args[0].value, str)
        and not call.args[0].value.startswith(".")
    )


def parents(name: str) -> list[str]:
    """a.b.c -> [a, a.b, a.b.c]."""
    parts = name.split(".")
    return [".".join(parts[: k + 1]) for k in range(len(parts))]


def import_graph() -> dict[str, set[str]]:
    """{module of the package: the modules of the package it imports}."""
    files = module_files(PACKAGE)
    graph = {}
    for module, path in files.items():
        graph[module] = {name for name in imported_modules(module, path, set(files)) if name in files} - {module}
    return graph


def import_closure(graph: dict[str, set[str]], roots: tuple[str, ...]) -> set[str]:
    """The roots and every module they import, directly or not."""
    found, stack = set(), list(roots)
    while stack:
        module = stack.pop()
        if module not in found:
            found.add(module)
            stack.extend(graph[module])
    return found


def within(module: str, package: str) -> bool:
    """module is the package or one of its submodules."""
    return module == package or module.startswith(package + ".")


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a path back to its start) per strongly connected set of modules."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in sorted(graph[node]):
            if succ not in index:
                connect(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = set()
            while node not in component:
                component.add(stack.pop())
            on_stack.difference_update(component)
            if len(component) > 1:
                cycles.append(cycle_through(node, component, graph))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return cycles


def cycle_through(start: str, component: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest import path from start back to start inside one strongly connected set."""
    previous, frontier = {}, [start]
    while frontier:
        following = []
        for node in frontier:
            for succ in sorted(graph[node] & component):
                if succ == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [*reversed(path), start]
                if succ not in previous:
                    previous[succ] = node
                    following.append(succ)
        frontier = following
    raise AssertionError(f"no cycle through {start}")


def long_functions(paths: list[Path], max_lines: int, root: Path = ROOT) -> list[str]:
    """`path:line name (N lines)` for every function or method (nested ones too) whose
    def line to the end of its body spans more than max_lines lines."""
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > max_lines:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({lines} lines)")
    return found


def options_classes(paths: list[Path]) -> set[str]:
    """The names of the classes defined in these files whose name ends in "Options"."""
    return {
        node.name
        for path in paths
        for node in ast.walk(ast.parse(path.read_text(), str(path)))
        if isinstance(node, ast.ClassDef) and node.name.endswith("Options")
    }


def annotation_names(annotation: ast.expr | None) -> set[str]:
    """The names an annotation mentions (`a.B` gives B; a string annotation is parsed)."""
    names = set()
    for node in ast.walk(annotation) if annotation is not None else ():
        if isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            try:
                names |= annotation_names(ast.parse(node.value, mode="eval").body)
            except SyntaxError:
                pass
    return names


def functions_taking(paths: list[Path], classes: set[str], allowed: set[str], root: Path = ROOT) -> list[str]:
    """`path:line name(parameter: Class)` for every function (nested ones and methods too),
    not named in `allowed`, with a parameter annotated with one of `classes`."""
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or node.name in allowed:
                continue
            a = node.args
            for arg in [*a.posonlyargs, *a.args, *a.kwonlyargs, *filter(None, (a.vararg, a.kwarg))]:
                for name in sorted(annotation_names(arg.annotation) & classes):
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name}({arg.arg}: {name})")
    return found


def test_the_package_never_imports_the_application():
    files = module_files(PACKAGE)
    offenders = [
        f"{module} imports {name}"
        for module, path in files.items()
        for name in sorted(imported_modules(module, path, set(files)))
        if name == APPLICATION
    ]
    assert not offenders, f"{PACKAGE} must not depend on {APPLICATION}:\n" + "\n".join(offenders)


def test_the_package_has_no_import_cycle():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(cycle) for cycle in cycles)


def test_the_core_imports_neither_training_nor_evaluation():
    graph = import_graph()
    core = import_closure(graph, CORE)
    leaked = {module for module in core if within(module, TRAINING) or within(module, EVALUATION)}
    offenders = [f"{m} imports {n}" for m in sorted(core - leaked) for n in sorted(graph[m] & leaked)]
    assert not leaked, f"the core imports {sorted(leaked)}:\n" + "\n".join(offenders)


def test_training_never_imports_evaluation():
    graph = import_graph()
    offenders = [
        f"{m} imports {n}"
        for m in sorted(graph)
        if within(m, TRAINING)
        for n in sorted(graph[m])
        if within(n, EVALUATION)
    ]
    assert not offenders, f"{TRAINING} must not depend on {EVALUATION}:\n" + "\n".join(offenders)


def test_evaluation_imports_training_only_where_allowed():
    graph = import_graph()

    def allowed(module: str, name: str) -> bool:  # the package itself: any of its modules runs it first
        return name == TRAINING or any(m == module and within(name, a) for m, a in EVALUATION_USES_TRAINING)

    offenders = [
        f"{m} imports {n}"
        for m in sorted(graph)
        if within(m, EVALUATION)
        for n in sorted(graph[m])
        if within(n, TRAINING) and not allowed(m, n)
    ]
    assert not offenders, "not in EVALUATION_USES_TRAINING (say why there, or import it otherwise):\n" + "\n".join(
        offenders
    )
    unused = [pair for pair in EVALUATION_USES_TRAINING if not any(within(n, pair[1]) for n in graph[pair[0]])]
    assert not unused, f"in EVALUATION_USES_TRAINING but no longer imported: {unused}"


def test_the_core_is_at_most_max_core_lines():
    files = module_files(PACKAGE)
    core = sorted(import_closure(import_graph(), CORE))
    lines = {module: len(files[module].read_text().splitlines()) for module in core}
    assert sum(lines.values()) <= MAX_CORE_LINES, (
        f"the core is {sum(lines.values())} lines in {len(core)} files (at most {MAX_CORE_LINES}): "
        + ", ".join(f"{module} {n}" for module, n in sorted(lines.items(), key=lambda item: -item[1]))
    )


def test_no_function_is_longer_than_the_limit():
    paths = [path for folder in (PACKAGE, APPLICATION) for path in sorted((ROOT / folder).rglob("*.py"))]
    found = long_functions(paths, MAX_LINES)
    assert not found, f"functions over {MAX_LINES} lines:\n" + "\n".join(found)


def test_no_pipeline_stage_takes_a_whole_options_object():
    """Issue 43 item 7: a stage takes its own arguments (or a small conf), not AachenOptions
    or ReconstructionOptions; only the orchestrators unpack those."""
    paths = sorted((ROOT / APPLICATION).rglob("*.py"))
    classes = options_classes(paths)
    assert {"AachenOptions", "ReconstructionOptions"} <= classes
    found = functions_taking(paths, classes, ORCHESTRATORS)
    assert not found, f"functions other than {sorted(ORCHESTRATORS)} taking a whole options object:\n" + "\n".join(
        found
    )


def test_the_checks_see_what_they_look_for(tmp_path):
    """The helpers find a cycle, a lazy relative import and a long function (def line to
    the end of the body, decorators aside)."""
    graph = {"p.a": {"p.b"}, "p.b": {"p.c"}, "p.c": {"p.a"}, "p.d": {"p.a"}}
    assert find_cycles(graph) == [["p.a", "p.b", "p.c", "p.a"]]
    assert find_cycles({"p.a": {"p.b"}, "p.b": set()}) == []
    assert import_closure(graph, ("p.b",)) == {"p.a", "p.b", "p.c"} and import_closure(graph, ("p.d",)) == set(graph)
    assert within("p.a", "p") and within("p", "p") and not within("pa", "p")
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from ..q import r\n    import importlib\n    importlib.import_module('x.y')\n")
    assert imported_modules("p.s.m", source, {"p.q.r"}) == {"p", "p.q", "p.q.r", "importlib", "x", "x.y"}
    assert resolve("p.s", True, 1, None) == "p.s" and resolve("p.s.m", False, 2, "t") == "p.t"
    source.write_text(
        "@decorator\n@decorator\ndef short():\n"
        + "    x = 1\n" * 4
        + "class C:\n    def long(self):\n"
        + "        x = 1\n" * 5
    )
    assert long_functions([source], 5, tmp_path) == ["m.py:9 long (6 lines)"]
    source.write_text(
        "class RunOptions:\n    pass\n"
        "def run(options: RunOptions): ...\n"
        "def stage(a: int, *, options: 'm.RunOptions | None' = None): ...\n"
        "class C:\n    def method(self, *more: list[RunOptions]): ...\n"
    )
    assert options_classes([source]) == {"RunOptions"}
    assert functions_taking([source], {"RunOptions"}, {"run"}, tmp_path) == [
        "m.py:4 stage(options: RunOptions)",
        "m.py:6 method(more: RunOptions)",
    ]
