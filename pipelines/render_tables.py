"""Markdown tables rendered from committed results files, never typed.

    python -m pipelines.render_tables           # rewrite every marked table
    python -m pipelines.render_tables --check   # exit 1, naming each table that differs

A markdown file marks a table with

    <!-- table: docs/results/benchmark.json mgnet -->
    ...what the renderer wrote...
    <!-- end table -->

The path (relative to the repository root) is a results file that a measuring command wrote:
`mgnet_hloc.evaluation.eval_pose` (results.json), `mgnet_hloc.evaluation.benchmark` (results.json,
compare_plain.json, training_speed.json, memory.json, profile.json; with --colmap_images),
`pipelines.scale` (scale.json; its `--compare_scheduler` run's report.json), `pipelines.aachen` (report_full.json) or
`pipelines.reconstruction` (report.json), or the
folder `training`, whose runs' log.jsonl and config.json make the table of training runs.
Several eval_pose results files joined by `+` make one table of their means, a row per file.
The words after the path select what the table shows (per kind, below). Each table ends with
a line naming the machine, torch, commit, weights and command of its results file. A region
whose results file is not committed yet renders one line saying so, and is not an error.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from mgnet_hloc.cli import entry_point, make_parser

ROOT = Path(__file__).resolve().parent.parent
MARKED_FILES = ("README.md", "docs/*.md", "mgnet_hloc/weights/README.md", "training/README.md")
REGION = re.compile(r"(<!-- table: (?P<spec>[^>]*?) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table(head, rows) -> str:
    return "\n".join([_row(head), "|" + "---|" * len(head), *(_row(r) for r in rows)])


def _options(words: list[str]) -> tuple[list[str], dict[str, str]]:
    """Selector words: plain words and key=value options."""
    plain = [w for w in words if "=" not in w]
    return plain, dict(w.split("=", 1) for w in words if "=" in w)


def provenance_line(results: dict) -> str:
    """One line: where and with what the results were measured."""
    p = results.get("provenance")
    if not p:
        return "*No provenance recorded in the results file.*"
    weights = ", ".join(
        f"{Path(k).name} {v[:12] if v else '(missing)'}" for k, v in p.get("weights_sha256", {}).items()
    )
    commit = (p.get("commit") or "outside git")[:12] + ("-dirty" if str(p.get("commit")).endswith("-dirty") else "")
    threads = p.get("omp_num_threads") or p.get("torch_threads")
    return (
        f"*Measured {p.get('date', '?')[:10]} on {p.get('cpu')} ({p.get('cores')} cores, {threads} threads"
        + (f", load {p['load_average']:.1f}" if p.get("load_average") is not None else "")
        + (f", {p['cuda_device']}" if p.get("cuda_device") else "")
        + f"), torch {p.get('torch')}, commit {commit}"
        + (f", weights {weights}" if weights else "")
        + f": `{' '.join(p.get('command', []))}`*"
    )


def _f(value, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _short(value: float) -> str:
    """0.97 -> .97 (precision and recall in table cells)."""
    return f"{value:.2f}".lstrip("0") if value < 1 else f"{value:.2f}"


def _difference_columns(results: dict) -> list[tuple[str, dict[str, str], str | None]]:
    """Each MGNet method minus a baseline in eval_pose's results: (column head, each scene's
    cell, the mean's cell or None for one scene), cells "difference [95 % interval]"."""
    from mgnet_hloc.evaluation.eval_pose import difference_text  # brings torch: imported for these tables only

    if not results.get("differences"):
        raise ValueError("These eval_pose results hold no AUC differences (written before eval_pose computed them).")
    return [
        (
            f"{d['method']} - {d['baseline']}",
            {name: difference_text(value) for name, value in d["sets"].items()},
            difference_text(d["mean"]) if d["mean"] else None,
        )
        for d in results["differences"]
    ]


def _setting_label(results: dict) -> str:
    """An eval_pose results file's row label: its settings (setting_of) and its pairs."""
    return f"{setting_of(results.get('conf', {}))} ({sum(e['num_pairs'] for e in results['evaluations'])})"


def format_eval_pose_differences(results: dict) -> str:
    """eval_pose's AUC@5 differences: a row per scene and the mean, a column per MGNet method
    minus baseline, cells the difference and its 95 % paired bootstrap interval."""
    columns = _difference_columns(results)
    evaluations = results["evaluations"]
    rows = [[f"{e['name']} ({e['num_pairs']})"] + [cells[e["name"]] for _, cells, _ in columns] for e in evaluations]
    if columns[0][2] is not None:
        rows.append([f"mean over {len(evaluations)} scenes"] + [mean for _, _, mean in columns])
    return _table(["AUC@5 difference [95 % interval]"] + [head for head, _, _ in columns], rows)


def format_eval_pose(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.eval_pose: a row per scene (pairs), a column per method (`methods=A,B`, in
    that order; default all), cells AUC@5/10/20 and (P, R) of the kept matches (`pr=none`: no
    P, R; `pr=A,B`: only these methods); `mean`: a last row, the mean over the scenes;
    `differences`: instead, each MGNet method's AUC@5 minus each baseline's with its 95 %
    interval (format_eval_pose_differences)."""
    plain, opts = _options(words)
    if "differences" in plain:
        return format_eval_pose_differences(results)
    evaluations = results["evaluations"]
    methods = opts["methods"].split(",") if "methods" in opts else list(evaluations[0]["table"])
    with_pr = methods if "pr" not in opts else [] if opts["pr"] == "none" else opts["pr"].split(",")
    labelled = [(f"{e['name']} ({e['num_pairs']})", e["table"]) for e in evaluations]
    if "mean" in plain:
        pairs = sum(e["num_pairs"] for e in evaluations)
        labelled.append((f"mean over {len(evaluations)} scenes ({pairs})", results["mean"]))
    rows = []
    for label, table in labelled:
        cells = [label]
        for m in methods:
            row = table.get(m)
            if row is None:
                cells.append("-")
                continue
            cell = "/".join(f"{v:.3f}" for v in row["auc"])
            if m in with_pr:
                cell += f" ({_short(row['precision'])}, {_short(row['recall'])})"
            cells.append(cell)
        rows.append(cells)
    conf = results.get("conf", {})
    head = [f"scene (pairs), {conf.get('estimator', 'opencv')}, {conf.get('ransac_runs', 1)} runs"] + methods
    return _table(head, rows)


def setting_of(conf: dict) -> str:
    """eval_pose's settings in words: estimator, the K MGNet normalizes with, day or night."""
    k = "inside HLoc" if conf.get("mgnet_intrinsics") == "guessed" else "true K"
    pairs = f"day-night ({conf['night']})" if conf.get("night") else "day"
    return f"{conf.get('estimator', 'opencv')}, {k}, {pairs}"


def format_eval_pose_means(results: list[dict], words: list[str]) -> str:
    """Several mgnet_hloc.evaluation.eval_pose results files: a row per file (its settings), a column per
    method (`methods=A,B`; default the first file's), cells the mean AUC@5 over its scenes;
    `differences`: instead, columns of each MGNet method minus baseline (the first file's),
    cells the mean difference over the scenes and its 95 % interval."""
    plain, opts = _options(words)
    if "differences" in plain:
        heads = [head for head, _, _ in _difference_columns(results[0])]
        rows = []
        for r in results:
            means = {head: mean for head, _, mean in _difference_columns(r)}  # None: one scene only
            rows.append([_setting_label(r)] + [means.get(h) or "-" for h in heads])
        return _table(["setting (pairs): mean AUC@5 difference [95 % interval]"] + heads, rows)
    methods = opts["methods"].split(",") if "methods" in opts else list(results[0]["mean"])
    rows = []
    for r in results:
        means = r["mean"]
        rows.append([_setting_label(r)] + [f"{means[m]['auc'][0]:.3f}" if m in means else "-" for m in methods])
    return _table(["setting (pairs): mean AUC@5 over the scenes"] + methods, rows)


def format_benchmark(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark: `mgnet` (default): ms per pair (pairs/s) per N and case;
    `end_to_end`: match_features per matcher on the scene; `yardstick`: the matrix products;
    `agreement`: share of keep / reject decisions equal to fp32 alone."""
    plain, _ = _options(words)
    what = plain[0] if plain else "mgnet"
    if what == "yardstick":
        return _table(["10-GFLOP matrix product", "ms"], [[k, f"{v:.1f}"] for k, v in results["yardstick_ms"].items()])
    if what == "end_to_end":
        e = results["end_to_end"]
        rows = [[k, f"{v:.1f}", f"{1000 / v:.1f}"] for k, v in e["ms_per_pair"].items()]
        return _table([f"match_features, {e['scene']} ({e['pairs']} pairs)", "ms/pair", "pairs/s"], rows)
    if what == "agreement":
        e = results["end_to_end"]
        rows = [[k, f"{100 * v:.2f} %"] for k, v in e["same_as_fp32"].items()]
        return _table([f"{e['scene']}, {e['matches']} mutual matches", "kept / rejected as fp32 alone"], rows)
    # results files before NN-mutual stood beside MGNet name no matcher
    cases = list(dict.fromkeys((r.get("matcher", "MGNet"), r["precision"], r["B"]) for r in results["mgnet"]))
    by_n = {}
    for r in results["mgnet"]:
        by_n.setdefault(r["N"], {})[(r.get("matcher", "MGNet"), r["precision"], r["B"])] = r["ms_per_pair"]
    rows = [
        [n] + [f"{ms[c]:.1f} ms ({1000 / ms[c]:.1f}/s)" if c in ms else "-" for c in cases] for n, ms in by_n.items()
    ]
    head = [f"{p}, B = {b}" if m == "MGNet" else f"{m}, N keypoints per image" for m, p, b in cases]
    return _table(["N", *head], rows)


def format_compare_plain(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark --compare_plain: per device and N, the fast and the plain network."""
    rows = [
        [
            r["device"],
            r["N"],
            f"{r['fast_ms']:.1f}",
            f"{r['plain_ms']:.1f}",
            f"{r['plain_ms'] / r['fast_ms']:.2f}x",
            f"{r['fast_peak_mb']:.0f}",
            f"{r['plain_peak_mb']:.0f}",
            f"{r['max_logit_diff']:.1e} / {r['max_score_diff']:.1e}",
        ]
        for r in results["rows"]
    ]
    head = ["device", "N", "fast ms", "plain ms", "speed-up", "fast MiB", "plain MiB", "max diff logit / score"]
    return _table(head, rows)


def format_colmap_db_benchmark(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark --colmap_images: COLMAP's matching and verification beside each
    colmap_db conf's filter of the same matches and the verification of what it kept."""
    c, pairs = results["colmap"], results["pairs"]
    head = [
        f"{results['images']} images, {pairs} pairs, {results['threads']} threads",
        "s",
        "ms/pair",
        "x COLMAP's verification",
        "verified pairs",
        "inlier matches",
    ]

    def row(what, seconds, verified="", inliers=""):
        share = f"{seconds / c['verification_s']:.2f}"
        return [what, f"{seconds:.1f}", f"{1000 * seconds / pairs:.1f}", share, verified, inliers]

    rows = [
        row(f"COLMAP matching ({c['matches']} matches)", c["matching_s"]),
        row("COLMAP verification of its matches", c["verification_s"], c["verified_pairs"], c["inlier_matches"]),
    ]
    for name, f in results["filters"].items():
        same = f", {100 * f['same_as_fp32']:.2f} % of the decisions as fp32" if "same_as_fp32" in f else ""
        rows.append(row(f"{name}: filter ({f['kept_matches']} kept{same})", f["filter_seconds"]))
        verified = (f["verified_pairs"], f["inlier_matches"])
        rows.append(row(f"{name}: COLMAP verification of the kept", f["verification_seconds"], *verified))
    return _table(head, rows)


def format_training_speed(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark --training CONFIG: steps per second per precision."""
    rows = [[k, f"{v['steps_per_s']:.2f}", f"{v['loss']:.4f}"] for k, v in results["precisions"].items()]
    return _table([f"training, {Path(results['config']).name}", "steps/s", "loss"], rows)


def format_memory(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark --memory: per N and entry point, the kept matches, the peak resident
    memory with the model loaded and after the pair, and the seconds."""
    rows = [
        [r["N"], r["entry"], r["kept"], f"{r['base_mb']:.0f}", f"{r['peak_mb']:.0f}", f"{r['seconds']:.1f}"]
        for r in results["memory"]
    ]
    return _table(["N", "features to kept matches", "kept", "MB, model loaded", "peak MB", "s"], rows)


def format_profile(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.benchmark --profile: `network` (default): ms per forward of each block in fp32
    and in the reduced precision, with each one's share and the whole against the fp32
    matrix-product yardstick; `operators PRECISION` (fp32 or reduced): the torch operators by self
    time; `stages`: ms per pair of each stage of matching the scene's pairs, per matcher."""
    plain, _ = _options(words)
    what = plain[0] if plain else "network"
    if what == "operators":
        run = results["network"][plain[1] if len(plain) > 1 else "fp32"]
        rows = [[o["operator"], f"{o['ms']:.1f}", f"{100 * o['share']:.0f} %", o["calls"]] for o in run["operators"]]
        return _table([f"operator, {run['dtype']}, N = {results['N']}", "ms", "share", "calls"], rows)
    if what == "stages":
        stages = results["match_features"]["stages"]
        # rows in the order of the matcher with the most stages (largest first), then the others'
        ordered = sorted(stages.values(), key=lambda s: -len(s["stages_ms"]))
        labels = list(dict.fromkeys(label for s in ordered for label in s["stages_ms"]))
        rows = [[label] + [_ms(s["stages_ms"].get(label)) for s in stages.values()] for label in labels]
        rows.append(["**per pair**"] + [f"**{s['total_ms']:.1f}**" for s in stages.values()])
        head = f"{results['match_features']['scene']} ({results['match_features']['pairs']} pairs), ms per pair"
        return _table([head, *stages], rows)
    runs = results["network"]
    labels = list(dict.fromkeys(label for r in runs.values() for label in r["regions_ms"]))
    rows = [
        [label]
        + [
            f"{_ms(r['regions_ms'].get(label))} ({_share(r['regions_ms'].get(label), r['total_ms'])})"
            for r in runs.values()
        ]
        for label in labels
    ]
    yardstick = results["yardstick_ms"]["float32"]
    rows.append(
        ["**forward**"] + [f"**{r['total_ms']:.1f}** ({r['total_ms'] / yardstick:.2f}x)" for r in runs.values()]
    )
    head = [f"MGNet, N = {results['N']}, ms (share)"] + [f"{name} ({r['dtype']})" for name, r in runs.items()]
    work = f"; the forward is {results['gflop']:.1f} GFLOP" if "gflop" in results else ""
    return _table(head, rows) + f"\n\n(x: the forward against a 10-GFLOP fp32 matrix product, {yardstick:.1f} ms{work})"


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _share(value: float | None, total: float) -> str:
    return "-" if value is None else f"{100 * value / total:.0f} %"


def format_scale(results: dict, words: list[str]) -> str:
    """pipelines.scale's scale.json: its own report (every size, exponents, Aachen)."""
    from .scale import format_report

    return format_report(results["measured"], results["extrapolated"], results["calibration"]).rstrip("\n")


def format_compare_scheduler(results: dict, words: list[str]) -> str:
    """pipelines.scale --compare_scheduler's report.json: one process against the scheduler."""
    label = results["label"]
    rows = [
        [stage, f"{s['one_process_s']:.1f}", f"{s['scheduler_s']:.1f}", f"{s['one_process_s'] / s['scheduler_s']:.2f}x"]
        + [f"{s['equal']} of {s['items']}"]
        for stage, s in results["stages"].items()
    ]
    head = [
        f"stage ({results['images']} images, {results['pairs']} pairs)",
        "one process s",
        f"`{label}` s",
        "speed-up",
        "equal items",
    ]
    return _table(head, rows)


def format_aachen(results: dict, words: list[str]) -> str:
    """pipelines.aachen's report_full.json: its accuracy table (pipelines.evaluation), then the
    share of correct 2D-3D correspondences per matcher where the report has them."""
    from .evaluation import format_correspondence_table, format_table

    accuracy = results["accuracy"]
    text = format_table(accuracy).rstrip("\n")
    found = {
        run: {cond: s["correspondences"] for cond, s in summary.items() if "correspondences" in s}
        for run, summary in accuracy.items()
    }
    if any(found.values()):
        max_error = results.get("max_error_px")
        text += "\n\n" + format_correspondence_table(found, max_error if max_error is not None else float("nan"))
    return text.rstrip("\n")


def format_reconstruction(results: dict, words: list[str]) -> str:
    """pipelines.reconstruction's report.json: its table (registered images, points, ..., pose AUC)."""
    from .reconstruction import format_table

    return format_table(results).rstrip("\n")


def shipped_run(weights: Path | None = None) -> str | None:
    """The training run whose checkpoint the default weights were exported from (their
    metadata's `exported_from`: .../<run>/best.pt)."""
    from mgnet_hloc.checkpoint import DEFAULT_WEIGHTS, read_checkpoint

    source = read_checkpoint(weights or DEFAULT_WEIGHTS).get("metadata", {}).get("exported_from")
    return Path(source).parent.name if source else None


def training_run(log: Path) -> dict:
    """Steps, hours and the best selection score of one training log: the last training
    step, the trainer's clock there (it resumes with a checkpoint's), the best score."""
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    train = [r for r in records if r.get("kind") == "train"]
    selections = [r for r in records if r.get("kind") == "selection"]
    best = max(selections, key=lambda r: r["score"]) if selections else None
    validation = next((r for r in records if r.get("kind") == "validation"), None)
    return {
        "validation_pairs": validation and validation.get("pairs"),
        "steps": train[-1]["step"] if train else None,
        "hours": train[-1]["elapsed_s"] / 3600 if train else None,
        "validations": len(selections),
        "best": best and {"step": best["step"], "score": best["score"]},
        "scores": [r["score"] for r in selections],
    }


def format_training(folder: Path, words: list[str]) -> str:
    """The runs under `training/`: what each started from (training/runs.json), steps and hours
    from its log, its best selection score (range over its validations) and whether the
    default weights come from it (their checkpoint's metadata)."""
    notes = json.loads((folder / "runs.json").read_text())
    shipped = shipped_run()
    rows = []
    runs = sorted(p.name for p in folder.iterdir() if p.is_dir())
    for run in [r for r in notes if r in runs] + [r for r in runs if r not in notes]:  # runs.json's order first
        note = notes.get(run, {})
        log = folder / run / "log.jsonl"
        stats = training_run(log) if log.exists() else None
        config = f"`training/{run}/config.json`" if (folder / run / "config.json").exists() else note.get("config", "-")
        if stats is None:
            numbers = ["no log", "-", "-", "-", "-"]
        else:
            best = stats["best"]
            numbers = [
                f"{stats['steps']:,}",
                f"{stats['hours']:.2f}",
                f"{best['score']:.3f} (step {best['step']:,})" if best else "-",
                f"{min(stats['scores']):.3f}-{max(stats['scores']):.3f} ({stats['validations']})" if best else "-",
                stats["validation_pairs"] or "-",
            ]
        status = "**the default weights**" if run == shipped else note.get("status", "not shipped")
        rows.append([f"`{run}/`", note.get("init", "-"), note.get("what", "-"), config] + numbers + [status])
    head = ["run", "from", "what", "config", "steps", "hours", "best selection (step)", "range (validations)"]
    head += ["validation pairs", "became"]
    return _table(head, rows)


def format_eval_homography(results: dict, words: list[str]) -> str:
    """mgnet_hloc.evaluation.eval_homography: a row per method (`methods=A,B`; default all), per estimator
    (`estimators=dlt,ransac`; default all) the share of pairs whose mean corner error is below
    1/3/5/10 px and the mean error (capped), then P, R and matches per pair; `set=NAME` one
    sequence (default: all of them together)."""
    _, opts = _options(words)
    name = opts.get("set", "all")
    evaluation = results["all"] if name == "all" else next(e for e in results["evaluations"] if e["name"] == name)
    table = evaluation["table"]
    methods = opts["methods"].split(",") if "methods" in opts else list(table)
    estimators = opts["estimators"].split(",") if "estimators" in opts else results["estimators"]
    rows = []
    for m in methods:
        row = table[m]
        cells = [m] + [
            "/".join(f"{v:.2f}" for v in row[e]["below"]) + f" ({row[e]['mean_error']:.1f})" for e in estimators
        ]
        rows.append(cells + [_short(row["precision"]), _short(row["recall"]), f"{row['matches_per_pair']:.0f}"])
    head = [f"{evaluation['name']} ({evaluation['num_pairs']} pairs), {results['conf']['features']}"]
    head += [f"{e}: <1/3/5/10 px (mean px)" for e in estimators] + ["P", "R", "matches"]
    return _table(head, rows)


def kind_of(results: dict) -> str:
    if "evaluations" in results and "kind" not in results:  # eval_homography's names its kind
        return "eval_pose"
    if "measured" in results and "extrapolated" in results:
        return "scale"
    if "accuracy" in results:
        return "aachen"
    if "label" in results and "stages" in results:
        return "compare_scheduler"
    return results.get("kind", "unknown")


FORMATTERS = {
    "eval_pose": format_eval_pose,
    "benchmark": format_benchmark,
    "compare_plain": format_compare_plain,
    "training_speed": format_training_speed,
    "colmap_db_benchmark": format_colmap_db_benchmark,
    "memory": format_memory,
    "profile": format_profile,
    "scale": format_scale,
    "compare_scheduler": format_compare_scheduler,
    "aachen": format_aachen,
    "eval_homography": format_eval_homography,
    "reconstruction": format_reconstruction,
}


def render(spec: str, root: Path | None = None) -> str:
    """The body of the region `<!-- table: spec -->`: the table, then its provenance line."""
    root = Path(root or ROOT)
    path, *words = spec.split()
    source = root / path
    if path.rstrip("/") == "training" and source.is_dir():
        return format_training(source, words) + "\n\n*Rendered from `training/*/log.jsonl` and `training/runs.json`.*\n"
    missing = [p for p in path.split("+") if not (root / p).exists()]
    if missing:
        return f"*Not measured yet: `{missing[0]}` is not committed; the command named above writes it.*\n"
    if "+" in path:  # several eval_pose results files: a row each
        results = [json.loads((root / p).read_text()) for p in path.split("+")]
        digests = sorted({d[:12] for r in results for d in r.get("provenance", {}).get("weights_sha256", {}).values()})
        footer = f"*The means of {len(results)} results files, weights {', '.join(digests)}: each file's table below.*"
        return format_eval_pose_means(results, words) + "\n\n" + footer + "\n"
    results = json.loads(source.read_text())
    kind = kind_of(results)
    if kind not in FORMATTERS:
        raise ValueError(f"{path}: no table for results of kind {kind!r} (known: {', '.join(FORMATTERS)})")
    return FORMATTERS[kind](results, words) + "\n\n" + provenance_line(results) + "\n"


def render_text(text: str, root: Path | None = None) -> str:
    """`text` with every marked region rewritten."""
    return REGION.sub(lambda m: m.group(1) + render(m.group("spec"), root) + m.group(4), text)


def marked_files(root: Path | None = None) -> list[Path]:
    root = Path(root or ROOT)
    return sorted({p for pattern in MARKED_FILES for p in root.glob(pattern) if p.is_file()})


def differences(root: Path | None = None) -> list[str]:
    """'file: table spec' for each marked table whose committed text is not its rendering."""
    root = Path(root or ROOT)
    out = []
    for path in marked_files(root):
        text = path.read_text()
        for m in REGION.finditer(text):
            if m.group("body") != render(m.group("spec"), root):
                out.append(f"{path.relative_to(root)}: <!-- table: {m.group('spec')} -->")
    return out


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.render_tables", __doc__)
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table differs")
    return parser


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.check:
        stale = differences()
        for line in stale:
            print(f"differs from its results file: {line}")
        if stale:
            print("Run python -m pipelines.render_tables to render them.")
        return 1 if stale else 0
    for path in marked_files():
        text = path.read_text()
        new = render_text(text)
        if new != text:
            path.write_text(new)
            print(f"rendered {path.relative_to(ROOT)}")
    print("Tables rendered; python -m pipelines.render_tables --check compares them.")
    return 0


@entry_point
def cli(argv: list[str] | None = None) -> int:
    """`python -m pipelines.render_tables` with these arguments (exit status 1: a table differs)."""
    return main(argv)


if __name__ == "__main__":
    sys.exit(cli())
