"""Homography benchmark of the match filters: NN-ratio, NN-mutual, AdaLAM, MGNet, the ceiling.

The paper's Table 4 protocol (HPatches, SIFT 4,000 + NN, DLT) on planar sequences:
Oxford-layout folders (img1 ... imgN with the ground truth H1to2p ... H1toNp, as the
Oxford affine sequences graf and boat) and HPatches-layout ones (1.ppm ... 6.ppm with
H_1_2 ... H_1_6); a folder of such folders (HPatches' root) is each of them. Image 1 is
paired with every other image. Features: an extraction conf of mgnet_hloc.extract_features
(SIFT by default, max_keypoints 4,000 as in the paper; "orb-4000" for binary ORB), stored
as HLoc stores them (float16 where as_half). Per method, the kept matches:
  NN-ratio, NN-mutual   match_features' settings (mutual, ratio 0.8), Hamming distances for
                        binary descriptors (mgnet_hloc.nearest_neighbor);
  AdaLAM                HLoc's settings on the nearest neighbours of every keypoint of image 0
                        (mgnet_hloc.adalam.filter_nearest_neighbors, the keypoints' scales and
                        orientations);
  MGNet                 MGNetMatcher's own steps (mgnet_hloc.evaluation.eval_pose.run_mgnet: prepare_pair,
                        the weights' putative matches and keep rule), keypoints normalized with
                        the guessed pinhole (no K), as inside HLoc;
  MGNet-probability     match_features' "mgnet-planar" conf through MGNetMatcher (keep_score
                        "probability", threshold 0.5, or probability_threshold where given): the
                        network's matches kept by its probability alone, without the verification
                        by its own essential matrix, which a plane leaves ill-posed;
  NN-mutual+GT          the mutual matches the true H maps within inlier_threshold_px (the
                        ceiling of any filter of them).
Estimators on the kept matches: "dlt", the normalized direct linear transform on all of
them (the paper's); "ransac" and "magsac", OpenCV's findHomography (RANSAC, USAC_MAGSAC)
with ransac_threshold_px. Reported per estimator: the share of pairs whose mean corner
error (the four image corners of image 0 mapped by the estimate and by the truth) is below
1 / 3 / 5 / 10 px (the paper's metric, fewer than 4 matches a failure), the mean corner error
(capped at ERROR_CAP px), and the precision / recall of the kept matches (correct: the true H
maps the keypoint of image 0 within inlier_threshold_px of its match; recall over the
correct nearest neighbours of all keypoints of image 0, as eval_pose). Written: results.json,
results.md (the tables) and cumulative_error.png (share of pairs below each error).
"""

from __future__ import annotations

import argparse
import json
import pprint
import re
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import torch

from .. import extract_features, logger
from ..adalam import filter_nearest_neighbors, hloc_filter
from ..atomic import atomic_write_text
from ..cli import entry_point, make_parser
from .eval_pose import mgnet_matcher, mgnet_pair_data, run_mgnet
from ..model import KEEP_SCORES, keep_score
from ..nearest_neighbor import (
    is_binary,
    matches0_to_pairs,
    nearest_neighbor_matches0,
    nearest_neighbors_with_side_information,
)

METHODS = ("NN-ratio", "NN-mutual", "AdaLAM", "MGNet", "MGNet-probability", "NN-mutual+GT")
ESTIMATORS = ("dlt", "ransac", "magsac")
METHOD_CONFS = {"MGNet": "mgnet", "MGNet-probability": "mgnet-planar"}  # the match_features conf each runs
# --matchers: match_features' (HLoc's) conf names, and the ceiling -> the method names that
# results.json, the tables and docs/results keep (the one place the two are mapped)
MATCHERS = dict(zip(("NN-ratio", "NN-mutual", "AdaLAM", "mgnet", "mgnet-planar", "NN-mutual+GT"), METHODS))
assert all(MATCHERS[conf] == method for method, conf in METHOD_CONFS.items())
CORNER_THRESHOLDS = (1, 3, 5, 10)
ERROR_CAP = 100.0  # px: a failure or a wild estimate counts as this in the mean corner error
SWEEP_THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
IMAGE_SUFFIXES = (".png", ".ppm", ".pgm", ".jpg", ".jpeg", ".JPG", ".PNG")

confs = {
    "default": {
        "features": "sift-4096",  # an extract_features conf
        "max_keypoints": 4000,  # the paper's 4,000 (None: the conf's own)
        "ratio_threshold": 0.8,  # NN-ratio's (match_features' "NN-ratio")
        "inlier_threshold_px": 3.0,  # a correct match, and the ceiling's
        "ransac_threshold_px": 3.0,
        "ransac_confidence": 0.999,
        "ransac_max_iters": 10000,
        "mgnet_threshold": None,  # MGNet's keep threshold (None: the weights' keep_threshold)
        "mgnet_precision": "fp32",
        "probability_threshold": None,  # MGNet-probability: keep probability > this (None: mgnet-planar's 0.5)
        "sweep": False,  # also sweep MGNet's keep score and threshold (DLT, < 3 px)
        "seed": 0,  # OpenCV's RANSAC sampling
    },
}


def _image(folder: Path, stem: str) -> Optional[Path]:
    for suffix in IMAGE_SUFFIXES:
        if (folder / f"{stem}{suffix}").is_file():
            return folder / f"{stem}{suffix}"
    return None


def read_homography(path: Path) -> np.ndarray:
    """A 3x3 ground-truth homography from a text file (9 numbers); ValueError naming it."""
    try:
        H = np.array([float(v) for v in Path(path).read_text().split()], np.float64)
    except ValueError:
        raise ValueError(f"Homography file {path} holds a non-number.") from None
    if H.size != 9 or not np.all(np.isfinite(H)) or abs(np.linalg.det(H.reshape(3, 3))) < 1e-12:
        raise ValueError(f"Homography file {path} must hold 9 finite numbers of an invertible 3x3 matrix.")
    return H.reshape(3, 3)


def read_sequence(folder: Path) -> list[tuple[Path, Path, np.ndarray]]:
    """(image 1, image k, H 1 -> k) of an Oxford-layout (imgK.*, H1toKp) or HPatches-layout
    (K.ppm, H_1_K) sequence folder; [] where the folder is neither."""
    folder = Path(folder)
    pairs = []
    for first, h_pattern, stem in (("img1", r"H1to(\d+)p", "img{}"), ("1", r"H_1_(\d+)", "{}")):
        image0 = _image(folder, first)
        if image0 is None:
            continue
        for h_path in sorted(folder.iterdir()):
            match = re.fullmatch(h_pattern, h_path.name)
            if match is None or match.group(1) == "1":
                continue
            name1 = stem.format(match.group(1))
            image1 = _image(folder, name1)
            if image1 is None:
                raise FileNotFoundError(f"Sequence {folder}: {h_path.name} has no image {name1}.*")
            pairs.append((image0, image1, read_homography(h_path)))
    return sorted(pairs, key=lambda p: (len(p[1].stem), p[1].stem))


def find_sequences(folders: Sequence[Path]) -> dict[str, list]:
    """{name: pairs} of each folder that is a sequence, or of each sequence folder in it."""
    sequences = {}
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"Sequence folder {folder} does not exist.")
        pairs = read_sequence(folder)
        if pairs:
            sequences[folder.name] = pairs
            continue
        inner = {f.name: read_sequence(f) for f in sorted(folder.iterdir()) if f.is_dir()}
        inner = {k: v for k, v in inner.items() if v}
        if not inner:
            raise ValueError(f"{folder} is no sequence (img1 + H1toKp, or 1.ppm + H_1_K) nor a folder of sequences.")
        sequences.update(inner)
    return sequences


def extraction_conf(conf: dict) -> dict:
    """The extract_features conf of the evaluation, with its max_keypoints."""
    extraction = extract_features.confs[conf["features"]]
    if conf["max_keypoints"] is None:
        return extraction
    return {**extraction, "model": {**extraction["model"], "max_keypoints": int(conf["max_keypoints"])}}


def image_features(path: Path, extraction: dict) -> dict:
    """One image's features as HLoc stores them in features.h5 (float16 where as_half)."""
    datasets, _ = extract_features.features_for_file(extract_features.read_image(path), extraction)
    return datasets


def apply_homography(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 2) points mapped by a 3x3 homography."""
    y = np.asarray(x, np.float64) @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return y[:, :2] / y[:, 2:]


def dlt_homography(x0: np.ndarray, x1: np.ndarray) -> Optional[np.ndarray]:
    """The normalized direct linear transform (Hartley) on all (N, 2) matches, N >= 4: the H
    of the least-squares algebraic error (x1 ~ H x0); None where fewer or degenerate."""
    if len(x0) < 4:
        return None
    transforms, points = [], []
    for x in (np.asarray(x0, np.float64), np.asarray(x1, np.float64)):
        center, spread = x.mean(0), np.sqrt(2) / max(np.linalg.norm(x - x.mean(0), axis=1).mean(), 1e-12)
        T = np.array([[spread, 0, -spread * center[0]], [0, spread, -spread * center[1]], [0, 0, 1]])
        transforms.append(T)
        points.append((x - center) * spread)
    (u, v), (p, q) = points[0].T, points[1].T
    zero, one = np.zeros_like(u), np.ones_like(u)
    A = np.concatenate(
        [
            np.stack([u, v, one, zero, zero, zero, -p * u, -p * v, -p], 1),
            np.stack([zero, zero, zero, u, v, one, -q * u, -q * v, -q], 1),
        ]
    )
    _, singular, vt = np.linalg.svd(A)
    if singular[-2] < 1e-12 * singular[0]:  # a null space of two or more: degenerate
        return None
    H = np.linalg.inv(transforms[1]) @ vt[-1].reshape(3, 3) @ transforms[0]
    return H / H[2, 2] if abs(H[2, 2]) > 1e-15 else H


def estimate_homography(x0: np.ndarray, x1: np.ndarray, estimator: str, conf: dict) -> Optional[np.ndarray]:
    """H of the kept matches by an estimator of ESTIMATORS; None where it fails."""
    if estimator == "dlt":
        return dlt_homography(x0, x1)
    if len(x0) < 4:
        return None
    method = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}[estimator]
    cv2.setRNGSeed(conf["seed"])
    H, _ = cv2.findHomography(
        x0.astype(np.float64),
        x1.astype(np.float64),
        method,
        conf["ransac_threshold_px"],
        maxIters=conf["ransac_max_iters"],
        confidence=conf["ransac_confidence"],
    )
    return None if H is None or not np.all(np.isfinite(H)) else H


def corner_error(H: Optional[np.ndarray], H_gt: np.ndarray, size: Sequence[float]) -> float:
    """Mean distance (px) of image 0's four corners mapped by H and by H_gt; inf for None."""
    if H is None:
        return float("inf")
    w, h = float(size[0]), float(size[1])
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
    error = np.linalg.norm(apply_homography(H, corners) - apply_homography(H_gt, corners), axis=1).mean()
    return float(error) if np.isfinite(error) else float("inf")


def nearest_neighbors(desc0: torch.Tensor, desc1: torch.Tensor):
    """(nn, ratio, mutual) of every keypoint of image 0: L2 for float descriptors, Hamming for
    packed binary ones (mgnet_hloc.nearest_neighbor dispatches on the dtype)."""
    return nearest_neighbors_with_side_information(desc0, desc1)


def nn_matches(desc0: torch.Tensor, desc1: torch.Tensor, ratio_threshold=None) -> np.ndarray:
    """(M, 2) mutual nearest-neighbour matches, with the ratio test in both directions where
    given (match_features' NN-mutual and NN-ratio)."""
    matches0, _ = nearest_neighbor_matches0(desc0, desc1, ratio_threshold, True)
    return matches0_to_pairs(matches0).numpy()


def adalam_matches(feats0: dict, feats1: dict, neighbors) -> np.ndarray:
    """(M, 2) the nearest neighbours of image 0's keypoints that AdaLAM (HLoc's settings) accepts."""
    nn, ratio, mutual = neighbors
    f = [{k: np.asarray(v, np.float32) for k, v in x.items() if k != "descriptors"} for x in (feats0, feats1)]
    accepted, _ = filter_nearest_neighbors(
        hloc_filter("cpu"),
        f[0]["keypoints"],
        f[1]["keypoints"],
        nn,
        ratio,
        mutual,
        f[0]["scales"],
        f[1]["scales"],
        f[0]["oris"],
        f[1]["oris"],
        f[0]["image_size"],
        f[1]["image_size"],
    )
    idx = torch.nonzero(accepted)[:, 0]
    return torch.stack([idx, nn[idx]], -1).numpy()


def _kept_matches(method, feats0, feats1, desc, neighbors, mgnet, conf, correct_of) -> tuple[np.ndarray, float]:
    """(M, 2) the matches a method keeps, and the extra time of a shared MGNet run."""
    if method == "NN-ratio":
        return nn_matches(*desc, conf["ratio_threshold"]), 0.0
    if method in ("NN-mutual", "NN-mutual+GT"):
        mutual = nn_matches(*desc)
        return (mutual[correct_of(mutual)] if method == "NN-mutual+GT" else mutual), 0.0
    if method == "AdaLAM":
        return adalam_matches(feats0, feats1, neighbors), 0.0
    run = mgnet(method)  # MGNet, MGNet-probability: their match_features conf (METHOD_CONFS)
    return run.kept, run.time


def evaluate_pair(
    feats0: dict, feats1: dict, H_gt: np.ndarray, methods: Sequence[str], matcher, conf: dict, estimators
) -> dict:
    """Per method: the corner error of each estimator, kept / correct counts, time; the
    number of correct nearest neighbours (recall's denominator); MGNet's outputs. matcher:
    {MGNet method: its MGNetMatcher} (_mgnet), or None without MGNet methods."""
    kpts0, kpts1 = (np.asarray(f["keypoints"], np.float64) for f in (feats0, feats1))
    binary = is_binary(np.asarray(feats0["descriptors"]))
    dtype = np.uint8 if binary else np.float32
    desc = [torch.from_numpy(np.asarray(f["descriptors"], dtype)) for f in (feats0, feats1)]

    def correct_of(matches):
        if not len(matches):
            return np.zeros(0, bool)
        error = np.linalg.norm(apply_homography(H_gt, kpts0[matches[:, 0]]) - kpts1[matches[:, 1]], axis=1)
        return error < conf["inlier_threshold_px"]

    neighbors = nearest_neighbors(*desc)
    all_nn = np.stack([np.arange(len(kpts0)), neighbors[0].numpy()], -1) if len(kpts0) else np.zeros((0, 2), int)
    result = {"gt_inliers": int(correct_of(all_nn).sum()), "methods": {}}
    runs = {}

    def mgnet(method):
        if method not in runs:
            data, _ = mgnet_pair_data(feats0, feats1, None, None, "guessed")
            runs[method] = run_mgnet(matcher[method], data)
        return runs[method]

    for method in methods:
        start = time.perf_counter()
        kept, extra = _kept_matches(method, feats0, feats1, desc, neighbors, mgnet, conf, correct_of)
        x0, x1 = kpts0[kept[:, 0]], kpts1[kept[:, 1]]
        errors = {e: corner_error(estimate_homography(x0, x1, e, conf), H_gt, feats0["image_size"]) for e in estimators}
        result["methods"][method] = {
            "corner_error": errors,
            "kept": int(len(kept)),
            "correct": int(correct_of(kept).sum()),
            "time": time.perf_counter() - start + extra,
        }
    if runs:  # the network's outputs, the same under either conf
        run = runs.get("MGNet", next(iter(runs.values())))
        result["mgnet"] = {
            "pairs": run.pairs,
            "correct": correct_of(run.pairs),
            "verification": run.outputs["verification"],
            "probability": run.outputs["probabilities"],
        }
    return result


def summarize(results: list[dict], methods: Sequence[str], estimators: Sequence[str]) -> dict:
    """Per method: per estimator the share of pairs below each CORNER_THRESHOLDS, the mean
    (capped) and median corner error; precision / recall (pooled), matches and ms per pair."""
    table = {}
    gt_total = sum(r["gt_inliers"] for r in results)
    for method in methods:
        rows = [r["methods"][method] for r in results]
        kept, correct = sum(row["kept"] for row in rows), sum(row["correct"] for row in rows)
        entry = {}
        for e in estimators:
            errors = np.array([row["corner_error"][e] for row in rows])
            entry[e] = {
                "below": [float(np.mean(errors < t)) for t in CORNER_THRESHOLDS],
                "pairs_below": [int(np.sum(errors < t)) for t in CORNER_THRESHOLDS],
                "mean_error": float(np.minimum(errors, ERROR_CAP).mean()),
                "median_error": float(np.median(errors)),
            }
        entry["precision"] = correct / kept if kept else 0.0
        entry["recall"] = correct / gt_total if gt_total else 0.0
        entry["matches_per_pair"] = kept / max(len(rows), 1)
        entry["time_per_pair_ms"] = 1000 * float(np.mean([row["time"] for row in rows]))
        table[method] = entry
    return table


def sweep_keep_rules(results: list[dict], pairs: list, conf: dict, feats: dict) -> dict:
    """For each keep score of MGNet (KEEP_SCORES) and threshold: pairs below 3 px with the
    DLT on the kept matches, precision and recall (which rule to offer for planes)."""
    sweep = {}
    gt_total = sum(r["gt_inliers"] for r in results)
    for kind in KEEP_SCORES:
        rows = []
        for t in SWEEP_THRESHOLDS:
            below, kept, correct = 0, 0, 0
            for (path0, path1, H_gt), r in zip(pairs, results):
                m = r["mgnet"]
                keep = keep_score(kind, m["verification"], m["probability"]) > t
                matches = m["pairs"][keep]
                x0, x1 = (np.asarray(feats[p]["keypoints"], np.float64) for p in (path0, path1))
                H = dlt_homography(x0[matches[:, 0]], x1[matches[:, 1]])
                below += corner_error(H, H_gt, feats[path0]["image_size"]) < 3
                kept, correct = kept + int(keep.sum()), correct + int(m["correct"][keep].sum())
            precision = correct / kept if kept else 0.0
            rows.append({"threshold": t, "pairs_below_3px": int(below), "precision": precision})
            rows[-1]["recall"] = correct / gt_total if gt_total else 0.0
        sweep[kind] = rows
    return sweep


def evaluate_sequence(name: str, pairs: list, methods, matcher, conf: dict, estimators) -> dict:
    """Features of the sequence's images, every pair (image 1, image k), the summary table."""
    extraction = extraction_conf(conf)
    paths = sorted({p for pair in pairs for p in pair[:2]})
    feats = {p: image_features(p, extraction) for p in paths}
    results = []
    for path0, path1, H_gt in pairs:
        result = evaluate_pair(feats[path0], feats[path1], H_gt, methods, matcher, conf, estimators)
        result["pair"] = f"{path0.name} {path1.name}"
        results.append(result)
        errors = ", ".join(f"{m} {r['corner_error'][estimators[0]]:.2f}" for m, r in result["methods"].items())
        logger.info(f"{name} {result['pair']}: {estimators[0]} corner error (px) {errors}")
    sweep = sweep_keep_rules(results, pairs, conf, feats) if conf["sweep"] and matcher is not None else None
    for r in results:
        r.pop("mgnet", None)
    evaluation = {"name": name, "num_pairs": len(pairs), "table": summarize(results, methods, estimators)}
    evaluation["pairs"] = results
    if sweep is not None:
        evaluation["sweep"] = sweep
    return evaluation


def format_table(name: str, num_pairs: int, table: dict, estimators: Sequence[str]) -> str:
    """A markdown table: per method the share of pairs below 1/3/5/10 px and the mean
    corner error of each estimator, precision, recall and matches per pair."""
    head = [f"{name} ({num_pairs} pairs)"]
    head += [f"{e} <1/3/5/10 px, mean px" for e in estimators] + ["P", "R", "matches"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, row in table.items():
        cells = [method]
        cells += ["/".join(f"{v:.2f}" for v in row[e]["below"]) + f", {row[e]['mean_error']:.1f}" for e in estimators]
        cells += [f"{row['precision']:.2f}", f"{row['recall']:.2f}", f"{row['matches_per_pair']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_cumulative(path: Path, evaluations: list[dict], estimators: Sequence[str], title: str) -> None:
    """Per estimator: the share of all pairs whose corner error is below each value, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(estimators), figsize=(5 * len(estimators), 4), squeeze=False)
    grid = np.linspace(0, 10, 201)
    methods = list(evaluations[0]["table"])
    for ax, e in zip(axes[0], estimators):
        for method in methods:
            errors = np.array([p["methods"][method]["corner_error"][e] for ev in evaluations for p in ev["pairs"]])
            ax.plot(grid, [np.mean(errors < g) for g in grid], label=method)
        ax.set(xlabel="mean corner error (px)", ylabel="share of pairs", title=f"{title}: {e}", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _mgnet(methods, weights, conf):
    """{method: MGNetMatcher of its match_features conf (METHOD_CONFS) around the weights} of
    the MGNet methods (None without them); MGNet-probability's threshold probability_threshold
    where given."""
    if not any(m in METHOD_CONFS for m in methods):
        return None
    from ..checkpoint import load_model

    model = load_model(weights)
    planar = {**conf, "mgnet_threshold": conf["probability_threshold"]}
    return {
        m: mgnet_matcher(model, planar if m == "MGNet-probability" else conf, METHOD_CONFS[m])
        for m in methods
        if m in METHOD_CONFS
    }


def main(
    sequences: Sequence[Path],
    export_dir: Path,
    weights: Optional[str] = "default",
    methods: Sequence[str] = METHODS,
    conf: Optional[dict] = None,
    estimators: Sequence[str] = ESTIMATORS,
    results_path: Optional[Path] = None,
) -> dict:
    """Evaluate each sequence (find_sequences) and all of them together; write
    export_dir/results.json (and results_path where given, its plot beside it),
    results.md and cumulative_error.png; return the report. methods: METHODS or their
    matcher names (MATCHERS)."""
    conf = {**confs["default"], **(conf or {})}
    methods = [MATCHERS.get(m, m) for m in methods]
    for what, given, known in (("methods", methods, METHODS), ("estimators", estimators, ESTIMATORS)):
        unknown = [m for m in given if m not in known]
        if unknown:
            raise ValueError(f"Unknown {what} {unknown}; known: {list(known)}")
    if conf["features"] not in extract_features.confs:
        raise ValueError(f"Unknown feature conf {conf['features']!r}; known: {list(extract_features.confs)}")
    found = find_sequences(sequences)
    matcher = _mgnet(methods, weights, conf)
    logger.info(f"Homography evaluation with configuration:\n{pprint.pformat(conf)}")
    export_dir = Path(export_dir)
    export_dir.mkdir(parents=True, exist_ok=True)
    from ..provenance import run_record

    provenance = run_record(weights if matcher else None)  # the commit as the run starts
    evaluations = [evaluate_sequence(n, p, methods, matcher, conf, estimators) for n, p in found.items()]
    all_results = [p for e in evaluations for p in e["pairs"]]
    overall = {"name": "all", "num_pairs": len(all_results), "table": summarize(all_results, methods, estimators)}
    tables = [format_table(e["name"], e["num_pairs"], e["table"], estimators) for e in [*evaluations, overall]]
    print("\n\n".join(tables))
    report = {"kind": "eval_homography", "conf": conf, "weights": str(weights), "estimators": list(estimators)}
    report.update(evaluations=evaluations, all=overall, provenance=provenance)
    text = json.dumps(report, indent=1, default=_json_default)
    atomic_write_text(export_dir / "results.json", text)
    atomic_write_text(export_dir / "results.md", "\n\n".join(tables) + "\n")
    plot_cumulative(export_dir / "cumulative_error.png", evaluations, estimators, conf["features"])
    if results_path is not None:
        atomic_write_text(Path(results_path), text)
        plot_cumulative(Path(results_path).with_suffix(".png"), evaluations, estimators, conf["features"])
    logger.info(f"Wrote {export_dir / 'results.json'}, results.md and cumulative_error.png.")
    return report


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    return float(value)


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.evaluation.eval_homography", __doc__)
    parser.add_argument(
        "--sequences", nargs="+", type=Path, required=True, help="sequence folders, or folders of them (HPatches)"
    )
    parser.add_argument("--export_dir", type=Path, required=True, help="output folder (results.json, .md, plot)")
    parser.add_argument("--output", type=Path, help="also write results.json to this file (its plot beside it)")
    parser.add_argument("--weights", default="default", help="'default', a checkpoint path, or 'none' (untrained)")
    parser.add_argument(
        "--matchers",
        nargs="+",
        default=list(MATCHERS),
        choices=list(MATCHERS),
        help="the matchers compared, by match_features' (HLoc's) conf names (NN-mutual+GT: the ceiling); "
        "results.json names mgnet MGNet, mgnet-planar MGNet-probability",
    )
    parser.add_argument(
        "--estimators", nargs="+", default=list(ESTIMATORS), choices=list(ESTIMATORS), help="homography estimators"
    )
    parser.add_argument(
        "--feature_conf", choices=list(extract_features.confs), help="extraction conf (default sift-4096)"
    )
    parser.add_argument(
        "--max_keypoints", type=int, help="keypoints per image (default 4000, the paper's; -1: the conf's own)"
    )
    parser.add_argument("--mgnet_threshold", type=float, help="MGNet's keep threshold (default: the weights')")
    parser.add_argument(
        "--probability_threshold", type=float, help="MGNet-probability's threshold (default: mgnet-planar's 0.5)"
    )
    parser.add_argument("--sweep", action="store_true", help="sweep MGNet's keep score and threshold (DLT, < 3 px)")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.evaluation.eval_homography` with these arguments."""
    args = parser().parse_args(argv)
    overrides = {
        k: v
        for k, v in (
            ("features", args.feature_conf),
            ("max_keypoints", None if args.max_keypoints == -1 else args.max_keypoints),
            ("mgnet_threshold", args.mgnet_threshold),
            ("probability_threshold", args.probability_threshold),
        )
        if v is not None or (k == "max_keypoints" and args.max_keypoints == -1)
    }
    if args.sweep:
        overrides["sweep"] = True
    weights = None if args.weights.lower() == "none" else args.weights
    matchers = [MATCHERS[m] for m in args.matchers]
    main(args.sequences, args.export_dir, weights, matchers, overrides, args.estimators, args.output)


if __name__ == "__main__":
    sys.exit(cli())
