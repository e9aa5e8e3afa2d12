"""Localization accuracy against ground-truth poses, per condition (day / night).

Position error = ||c_est - c_gt|| (camera centers), rotation error = angle of R_est R_gt^T.
A query is a failure when it is missing from the results file or its localization log says
it failed (HLoc then writes a stand-in pose, which must not count as a success).
Reports the percentage of queries within each (metres, degrees) threshold, the median errors
of the localized queries and the failures, as markdown, JSON and cumulative error curves.
Several localizations of the same queries (other RANSAC seeds) pool: each query counts once
per localization. Given each run's 2D-3D correspondences (`correspondence_accuracy`), the
report also says how many of them the ground-truth pose reprojects within the localization's
RANSAC threshold: what a matcher handed the absolute pose solver.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mgnet_hloc import logger
from mgnet_hloc.atomic import atomic_path
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.poses import rotation_angle_deg
from mgnet_hloc.io import open_h5

from .localization import correspondences_2d3d, query_keypoints, retrieved_images
from .models import atomic_write_text, read_intrinsics
from .results import read_log, read_poses

# The benchmark's three thresholds and the paper's (1 m, 10 deg), in increasing order.
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (1.0, 10.0), (5.0, 10.0))


def threshold_name(threshold: tuple[float, float]) -> str:
    return f"{threshold[0]:g}m,{threshold[1]:g}deg"


def pose_errors(results: dict, gt: dict, failed: set[str] = frozenset()) -> dict[str, tuple[float, float]]:
    """{name: (position error m, rotation error deg)} for each ground-truth query; inf
    for those missing from `results` or in `failed`."""
    errors = {}
    for name, gt_pose in gt.items():
        if name not in results or name in failed:
            errors[name] = (np.inf, np.inf)
            continue
        est = results[name]
        c_est = -est.rotation.matrix().T @ est.translation
        c_gt = -gt_pose.rotation.matrix().T @ gt_pose.translation
        errors[name] = (
            float(np.linalg.norm(c_est - c_gt)),
            rotation_angle_deg(est.rotation.matrix(), gt_pose.rotation.matrix()),
        )
    return errors


def summarize(errors: list[tuple[float, float]], thresholds=THRESHOLDS) -> dict:
    """Recall (%) within each threshold, median errors of the localized ones, failures."""
    e = np.asarray(errors, np.float64).reshape(-1, 2)
    localized = np.isfinite(e[:, 0])
    n = len(e)
    return {
        "num_queries": n,
        "failures": int(n - localized.sum()),
        "recall": {
            threshold_name(t): (100.0 * float(np.mean((e[:, 0] <= t[0]) & (e[:, 1] <= t[1]))) if n else 0.0)
            for t in thresholds
        },
        "median_position_m": float(np.median(e[localized, 0])) if localized.any() else None,
        "median_rotation_deg": float(np.median(e[localized, 1])) if localized.any() else None,
    }


def conditions_from_query_lists(query_lists: list[Path]) -> dict[str, str]:
    """{file name: condition} from query lists whose names read `query/CONDITION/...`."""
    conditions = {}
    for path in query_lists:
        for name in read_intrinsics(path):
            parts = name.split("/")
            condition = parts[1] if len(parts) > 2 and parts[0] == "query" else "all"
            conditions[parts[-1]] = condition
    return conditions


def evaluate(
    results: Path | list[Path], gt: dict, conditions: dict[str, str] | None = None
) -> tuple[dict, list[tuple[str, tuple[float, float]]]]:
    """(summary per condition, [(query, errors)]) of one results file, or of several
    localizations of the same queries (RANSAC seeds) pooled: each query counts once per file."""
    conditions = conditions or {}
    errors, groups = [], {}
    for path in [results] if isinstance(results, (str, Path)) else results:
        log = read_log(path) or {}
        failed = {name for name, entry in log.items() if not entry.get("success", True)}
        for name, err in pose_errors(read_poses(path), gt, failed).items():
            errors.append((name, err))
            groups.setdefault(conditions.get(name, "all"), []).append(err)
    summary = {cond: summarize(errs) for cond, errs in sorted(groups.items())}
    return summary, errors


def correspondence_accuracy(
    sfm, queries: dict, retrieval: Path, features: Path, matches: Path, gt: dict, max_error_px: float
) -> dict[str, tuple[int, int]]:
    """{query: (2D-3D correspondences, correct ones)} for each query of `queries` ({name:
    pycolmap.Camera}) with a ground-truth pose in `gt` (by file name): its correspondences as
    localization makes them from all retrieved images together (pipelines.localization without
    covisibility clustering), correct where the ground-truth pose projects the 3D point within
    max_error_px of the keypoint."""
    retrieved = retrieved_images(retrieval)
    ids = {im.name: im.image_id for im in sfm.images.values()}
    counts, cache = {}, {}
    with open_h5(features) as ffd, open_h5(matches) as mfd:
        for name, camera in queries.items():
            pose = gt.get(name.split("/")[-1])
            if pose is None:
                continue
            db_ids = [ids[n] for n in retrieved.get(name, []) if n in ids]
            kp_idx, point_ids, _ = correspondences_2d3d(sfm, db_ids, name, ffd, mfd, cache)
            if not len(kp_idx):
                counts[name] = (0, 0)
                continue
            keypoints = query_keypoints(ffd, name)[kp_idx]
            xyz = np.array([sfm.points3D[int(i)].xyz for i in point_ids])
            in_camera = pose * xyz
            error = np.full(len(xyz), np.inf)
            ahead = in_camera[:, 2] > 0
            if ahead.any():
                error[ahead] = np.linalg.norm(camera.img_from_cam(in_camera[ahead]) - keypoints[ahead], axis=1)
            counts[name] = (len(xyz), int((error <= max_error_px).sum()))
    return counts


def summarize_correspondences(counts: dict[str, tuple[int, int]], conditions: dict[str, str]) -> dict:
    """Per condition: queries, correspondences and correct ones in all, their share, and the
    median number of correct correspondences per query."""
    groups: dict[str, list] = {}
    for name, count in counts.items():
        groups.setdefault(conditions.get(name.split("/")[-1], "all"), []).append(count)
    summary = {}
    for cond, values in sorted(groups.items()):
        v = np.asarray(values, np.int64).reshape(-1, 2)
        total, correct = int(v[:, 0].sum()), int(v[:, 1].sum())
        summary[cond] = {
            "num_queries": len(v),
            "correspondences": total,
            "correct": correct,
            "precision": correct / total if total else 0.0,
            "median_correct": float(np.median(v[:, 1])),
        }
    return summary


def format_correspondence_table(summaries: dict[str, dict], max_error_px: float) -> str:
    """Markdown table: per run and condition, correct / all 2D-3D correspondences, their share and
    the median number of correct ones per query."""
    conds = sorted({c for s in summaries.values() for c in s}, key=lambda c: (c != "day", c))
    header = ["run"] + [f"{c}: correct / 2D-3D (share), median correct per query" for c in conds]
    rows = [
        f"2D-3D correspondences the ground-truth poses reproject within {max_error_px:g} px:",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for run, summary in summaries.items():
        cells = [run]
        for c in conds:
            s = summary.get(c)
            cells.append(
                f"{s['correct']} / {s['correspondences']} ({s['precision']:.2f}), {s['median_correct']:g}" if s else "-"
            )
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def condition_label(condition: str, query_counts: dict[str, int] | None = None) -> str:
    """A condition as the reports name it: "day (3 queries)" where its query count is known."""
    n = (query_counts or {}).get(condition)
    return condition if n is None else f"{condition} ({n} {'query' if n == 1 else 'queries'})"


def format_table(summaries: dict[str, dict], thresholds=THRESHOLDS, query_counts: dict[str, int] | None = None) -> str:
    """Markdown table, one row per run, one column group per condition (with its number of
    queries where `query_counts` gives it)."""
    conds = sorted({c for s in summaries.values() for c in s}, key=lambda c: (c != "day", c))
    head = "/".join(f"({t[0]:g}m,{t[1]:g}°)" for t in thresholds)
    header = (
        ["run"]
        + [f"{condition_label(c, query_counts)} % {head}" for c in conds]
        + [f"{c} median (m, °)" for c in conds]
        + [f"{c} failed" for c in conds]
    )
    rows = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run, summary in summaries.items():
        cells = [run]
        for c in conds:
            s = summary.get(c)
            cells.append("/".join(f"{s['recall'][threshold_name(t)]:.1f}" for t in thresholds) if s else "-")
        for c in conds:
            s = summary.get(c)
            if s and s["median_position_m"] is not None:
                cells.append(f"{s['median_position_m']:.3f}, {s['median_rotation_deg']:.2f}")
            else:
                cells.append("-")
        for c in conds:
            s = summary.get(c)
            cells.append(f"{s['failures']}/{s['num_queries']}" if s else "-")
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def plot_curves(
    errors: dict[str, list],
    conditions: dict[str, str],
    path: Path,
    query_counts: dict[str, int] | None = None,
    note: str | None = None,
) -> None:
    """Cumulative position and rotation error curves, per condition (with its number of
    queries where `query_counts` gives it), one line per run (errors: {run: [(query,
    errors)]}, as `evaluate` returns them); `note` as the figure's title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = sorted(
        {conditions.get(n, "all") for errs in errors.values() for n, _ in errs}, key=lambda c: (c != "day", c)
    )
    fig, axes = plt.subplots(len(conds), 2, figsize=(10, 3.5 * len(conds)), squeeze=False)
    limits = ((1e-3, 10.0), (1e-2, 10.0))  # log axes: metres, degrees
    for row, cond in zip(axes, conds):
        for run, errs in errors.items():
            e = np.array([v for n, v in errs if conditions.get(n, "all") == cond]).reshape(-1, 2)
            for col, (low, high) in enumerate(limits):
                x = np.clip(np.sort(e[:, col]), low, high * 10)  # failures (inf) off the right edge
                y = 100.0 * np.arange(1, len(x) + 1) / max(len(x), 1)
                row[col].step(np.r_[low, x], np.r_[0.0, y], where="post", label=run)
        for col, (ax, label) in enumerate(zip(row, ("position error (m)", "rotation error (deg)"))):
            for t in {t[col] for t in THRESHOLDS}:
                ax.axvline(t, color="grey", linestyle=":", linewidth=0.8)
            ax.set(xscale="log", xlim=limits[col], ylim=(0, 100), xlabel=label)
            ax.grid(alpha=0.3)
            ax.legend(loc="lower right")
        row[0].set_ylabel(f"{condition_label(cond, query_counts)}: % of queries")
    if note:
        fig.suptitle(note, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, keep_extension=True) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def main(
    results: dict[str, Path | list[Path]],
    gt: Path,
    output_dir: Path,
    query_lists: list[Path] | None = None,
    name: str = "report",
    correspondences: dict[str, dict] | None = None,
    max_error_px: float | None = None,
    note: str | None = None,
) -> dict[str, dict]:
    """Evaluate one or several results files ({run label: path, or a list of paths: the
    same queries localized with several RANSAC seeds, pooled}) against `gt`; writes
    NAME.md, NAME.json and NAME.png in `output_dir` and returns the summaries. Both name
    each condition with its number of ground-truth queries; `note` (e.g. that the scene is
    synthetic) opens NAME.md and titles NAME.png. With `correspondences` ({run label:
    correspondence_accuracy}, computed at max_error_px), NAME.md also holds their table
    and each summary their summarize_correspondences."""
    gt_poses = read_poses(gt)
    if not gt_poses:
        raise ValueError(f"{gt}: no ground-truth poses")
    conditions = conditions_from_query_lists(query_lists or [])
    query_counts: dict[str, int] = {}
    for query in gt_poses:
        query_counts[conditions.get(query, "all")] = query_counts.get(conditions.get(query, "all"), 0) + 1
    summaries, errors = {}, {}
    for run, path in results.items():
        summaries[run], errors[run] = evaluate(path, gt_poses, conditions)
    output_dir = Path(output_dir)
    table = (f"{note}\n\n" if note else "") + format_table(summaries, query_counts=query_counts)
    if correspondences:
        found = {run: summarize_correspondences(counts, conditions) for run, counts in correspondences.items()}
        for run, summary in found.items():
            for cond, values in summary.items():
                summaries[run].setdefault(cond, {})["correspondences"] = values
        table += "\n" + format_correspondence_table(found, max_error_px)
    atomic_write_text(output_dir / f"{name}.md", table)
    atomic_write_text(output_dir / f"{name}.json", json.dumps(summaries, indent=2) + "\n")
    plot_curves(errors, conditions, output_dir / f"{name}.png", query_counts, note)
    logger.info("Localization accuracy (%s):\n%s", output_dir / f"{name}.md", table)
    return summaries


def runs_from_arguments(items: list[str]) -> dict[str, Path | list[Path]]:
    """{run label: results file} from LABEL=PATH or PATH (labelled by its stem); a label
    given several times pools its files (the same queries localized with other RANSAC seeds)."""
    runs: dict[str, list[Path]] = {}
    for item in map(str, items):
        label, _, path = item.rpartition("=")
        runs.setdefault(label or Path(path).stem, []).append(Path(path))
    return {label: paths[0] if len(paths) == 1 else paths for label, paths in runs.items()}


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.evaluation", __doc__)
    parser.add_argument(
        "--results",
        type=Path,
        nargs="+",
        required=True,
        help="results files; LABEL=PATH to name a run (a label given again pools its files)",
    )
    parser.add_argument("--gt", type=Path, required=True, help="ground-truth poses in the results format")
    parser.add_argument("--export_dir", type=Path, required=True, help="output folder (NAME.md, NAME.json, NAME.png)")
    parser.add_argument(
        "--query_lists", type=Path, nargs="*", help="queries/*_with_intrinsics.txt, for the day / night split"
    )
    parser.add_argument("--name", default="report", help="the report files' stem")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.evaluation` with these arguments."""
    args = parser().parse_args(argv)
    main(runs_from_arguments(args.results), args.gt, args.export_dir, args.query_lists, args.name)


if __name__ == "__main__":
    sys.exit(cli())
