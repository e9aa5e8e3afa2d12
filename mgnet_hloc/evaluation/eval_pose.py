"""Relative-pose benchmark of the match filters: NN-ratio, NN-mutual, AdaLAM, MGNet, MGNet+RANSAC.

Input: a Strecha-format scene (SCENE/images + SCENE/gt_dense_cameras; the pairs whose
relative rotation is at most max_rotation_deg) or a pairs file in SuperGlue's
pairs_with_gt format (`name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`) with its image folder.
SIFT (mgnet_hloc.extract_features), nearest neighbours (mgnet_hloc.match_features'
settings of each baseline), then per method:
  NN-ratio, NN-mutual   pose by RANSAC on the essential matrix of the matches;
  AdaLAM                RANSAC on the matches AdaLAM keeps (match_features' "AdaLAM"
                        conf: HLoc's settings, the SIFT scales and orientations);
  MGNet                 the weights' putative matches (their input_matches) scored by MGNet,
                        pose from MGNet's own essential matrix (cheirality on the kept
                        matches), no RANSAC;
  MGNet+RANSAC          RANSAC on the matches MGNet keeps;
  MGNet+AdaLAM          RANSAC on the matches match_features' "mgnet+adalam" keeps: MGNet's,
                        and those AdaLAM accepts from its lower adalam_threshold up (AdaLAM
                        on our nearest neighbours, as MGNetMatcher runs it; not in the
                        default methods);
  NN-mutual+GT          RANSAC on the mutual NN matches that are ground-truth inliers
                        (a perfect classifier of the default weights' input: the
                        ceiling of any filter of those matches under this protocol;
                        not in the default methods);
  NN+GT                 the same of all nearest neighbours (one per keypoint of image 0):
                        the ceiling of any filter of them (not in the default methods).
Day-night pairs (conf "night", --night): the second image of each pair is replaced by its
night rendering (mgnet_hloc.training.night, seeded by night_seed and the image's name), written
under the output folder; the first image stays as it is.
RANSAC (estimator): "opencv", OpenCV's five-point on normalized coordinates (SuperGlue's
evaluation), or "lo-ransac", pycolmap's LO-RANSAC on the relative pose refined on its
inliers (poses.estimate_pose_lo_ransac); threshold ransac_threshold_px divided by the
mean focal length; ransac_runs runs per pair, each a new random sample.
Reported: AUC@5/10/20 of the pose error max(rotation error, translation angle) (failures
count as infinite), OANet's mAP@5/10/20, precision and recall of the kept matches against
ground-truth inliers (symmetric epipolar distance in pixels below inlier_threshold_px;
recall over the GT inliers among all nearest-neighbour matches, one per keypoint of
image 0), and the time per pair (matching + filtering + pose); for each MGNet method, its
AUC@5 minus NN-ratio's and AdaLAM's (where they ran) per set and over the sets, with a 95 %
paired bootstrap interval over the pairs (poses.paired_auc_difference): how far apart
two methods must be before these pairs tell them apart. Also a picture of the matches kept
and rejected for a few pairs.

SuperGlue's rot0/rot1 (EXIF rotations) are read and not applied: SIFT is rotation
invariant and K0, K1, T_0to1 describe the images as stored.
"""

from __future__ import annotations

import argparse
import json
import pprint
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from .. import extract_features, logger
from ..atomic import atomic_write_text
from ..cli import entry_point, make_parser
from ..geometry import guess_intrinsics, normalize_keypoints, pixel_epipolar_distance, relative_pose
from ..poses import (
    POSE_ESTIMATORS,
    mean_focal,
    paired_auc_difference,
    pose_auc,
    pose_map,
    ransac_pose_errors,
    recover_pose,
    relative_pose_error,
)
from ..io import open_h5, read_features
from ..match_features import build_matcher, confs as match_confs, matcher_feature_keys
from ..matcher import MGNetMatcher
from ..model import KEEP_SCORES, keep_score
from ..nearest_neighbor import is_binary, match_nearest_neighbor, matches0_to_pairs
from ..side_information import KEYPOINT_FEATURES
from ..training import night
from ..training.data import reconstruct
from ..training.data.build import feature_cache_path, read_manifest, resolve_strecha_scene, scene_features
from ..training.data.scenes import load_colmap_scene, load_strecha_scene, select_pairs, without_views

METHODS = ("NN-ratio", "NN-mutual", "AdaLAM", "MGNet", "MGNet+RANSAC", "MGNet+AdaLAM", "NN-mutual+GT", "NN+GT")
DEFAULT_METHODS = METHODS[:5]
# --matchers: match_features' (HLoc's) conf names, and the ceilings -> the method names that
# results.json, the tables and docs/results keep (the one place the two are mapped)
MATCHERS = dict(
    zip(("NN-ratio", "NN-mutual", "AdaLAM", "mgnet", "mgnet+ransac", "mgnet+adalam", "NN-mutual+GT", "NN+GT"), METHODS)
)
DEFAULT_MATCHERS = tuple(m for m, method in MATCHERS.items() if method in DEFAULT_METHODS)


def methods_of(names: Sequence[str]) -> list[str]:
    """The method names of matcher names (MATCHERS: mgnet -> MGNet, ...); method names pass as they are."""
    return [MATCHERS.get(name, name) for name in names]


SWEEP_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)
THRESHOLDS = (5, 10, 20)
PLOT_LINES = 400  # matches drawn per picture (a random subset)

confs = {
    "default": {
        "features": "sift-4096",
        "max_rotation_deg": 60.0,
        "ransac_threshold_px": 1.0,
        "ransac_confidence": 0.99999,
        "estimator": "opencv",  # or "lo-ransac" (poses.ransac_pose_errors)
        # RANSAC runs per pair, each a new random sample of the pose error
        # (poses.ransac_pose_errors): more runs, less noise in AUC
        "ransac_runs": 1,
        "inlier_threshold_px": 4.0,
        "mgnet_threshold": None,  # keep score > this; None: the weights' keep_threshold
        "mgnet_precision": "auto",  # MGNetMatcher's precision option (auto: as the matcher runs)
        # MGNet's input normalized with the true K, or with geometry.guess_intrinsics as
        # inside HLoc (which passes no intrinsics); the pose always uses the true K.
        "mgnet_intrinsics": "true",
        "num_plots": 3,
        "sweep": False,  # also sweep the keep score and threshold (sweep_keep_rules)
        "seed": 0,  # of the RANSAC runs' orders
        "night": None,  # a conf of mgnet_hloc.training.night: day-night pairs, the second image rendered so
        "night_seed": 0,
    },
}


@dataclass
class PosedPair:
    name0: str
    name1: str
    K0: np.ndarray
    K1: np.ndarray
    R: np.ndarray  # x1 = R x0 + t
    t: np.ndarray
    # pixels -> normalized coordinates through each camera's own model (distortion
    # included); None: K alone
    normalize0: Optional[Callable] = None
    normalize1: Optional[Callable] = None


def pairs_from_strecha(scene_dir: Path, max_rotation_deg: float) -> list[PosedPair]:
    """Pairs (i < j) of a Strecha scene within the rotation limit, with their GT pose."""
    views = load_strecha_scene(scene_dir)
    pairs = []
    for i, j in select_pairs(views, max_rotation_deg):
        v0, v1 = views[i], views[j]
        pairs.append(PosedPair(v0.name, v1.name, v0.K, v1.K, *relative_pose(v0.R, v0.t, v1.R, v1.t)))
    return pairs


def pairs_from_colmap(
    model_dir: Path, image_dir: Path, max_rotation_deg: float, exclude: Sequence[str] = ()
) -> list[PosedPair]:
    """Pairs (i < j) of a COLMAP model's registered images within the rotation limit (and
    sharing 3D points where the model has them), normalized through each camera's model."""
    views, covisible = without_views(*load_colmap_scene(model_dir, image_dir), exclude, f"model {model_dir}")
    pairs = []
    for i, j in select_pairs(views, max_rotation_deg, covisible, 1 if covisible else 0):
        v0, v1 = views[i], views[j]
        pairs.append(
            PosedPair(v0.name, v1.name, v0.K, v1.K, *relative_pose(v0.R, v0.t, v1.R, v1.t), v0.normalize, v1.normalize)
        )
    return pairs


def pairs_from_gt_file(path: Path) -> list[PosedPair]:
    """Pairs of a SuperGlue pairs_with_gt file (38 numbers after the two names)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Pairs file {path} does not exist.")
    pairs = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 2 + 2 + 9 + 9 + 16:
            raise ValueError(
                f"{path}:{lineno}: expected 'name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)' "
                f"(38 numbers), got {len(fields) - 2}"
            )
        try:
            values = np.array([float(v) for v in fields[2:]])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
        T = values[20:36].reshape(4, 4)
        pairs.append(
            PosedPair(
                fields[0], fields[1], values[2:11].reshape(3, 3), values[11:20].reshape(3, 3), T[:3, :3], T[:3, 3]
            )
        )
    if not pairs:
        raise ValueError(f"Pairs file {path} holds no pair.")
    return pairs


def descriptor_tensor(feats: dict) -> torch.Tensor:
    """An image's descriptors (D, N) as the matchers take them: float32, or uint8 where they
    are packed binary ones (ORB), which mgnet_hloc.nearest_neighbor matches by Hamming distance."""
    desc = np.asarray(feats["descriptors"])
    return torch.from_numpy(np.asarray(desc, np.uint8 if is_binary(desc) else np.float32))


def _nn(desc0, desc1, model_conf: dict) -> np.ndarray:
    return match_nearest_neighbor(
        desc0,
        desc1,
        model_conf.get("ratio_threshold"),
        model_conf.get("do_mutual_check", True),
        model_conf.get("distance_threshold"),
    )


def undistorted_pixels(kpts: np.ndarray, K: np.ndarray, normalize) -> np.ndarray:
    """Keypoints as a pinhole camera K would see them: K applied to the camera's own
    normalization (the keypoints themselves when the camera has no distortion)."""
    if normalize is None:
        return kpts
    x = normalize(kpts)
    return x @ K[:2, :2].T + K[:2, 2]


def adalam_matches0(feats0: dict, feats1: dict, pair: PosedPair) -> torch.Tensor:
    """(N0,) matches0 of match_features' "AdaLAM" conf on two images' features (with scales
    and oris); ValueError naming the pair where they lack them."""
    matcher = build_matcher(match_confs["AdaLAM"]["model"])
    data = {}
    for i, feats in enumerate((feats0, feats1)):
        missing = [k for k in matcher_feature_keys(matcher) if k not in feats]
        if missing:
            raise ValueError(
                f"AdaLAM needs the keypoints' {' and '.join(missing)}, which the features of "
                f"{(pair.name0, pair.name1)[i]!r} (pair {pair.name0} {pair.name1}) lack."
            )
        for key in matcher_feature_keys(matcher):
            data[f"{key}{i}"] = torch.from_numpy(np.asarray(feats[key], np.float32))[None]
        data[f"descriptors{i}"] = descriptor_tensor(feats)[None]  # uint8 (ORB): Hamming neighbours
    return matcher(data)["matches0"][0]


# The matcher conf of match_features that each MGNet method runs (MGNetMatcher around the
# evaluated model): its nearest neighbours, side inputs, AdaLAM options and keep rule.
MGNET_METHOD_CONFS = {"MGNet": "mgnet", "MGNet+RANSAC": "mgnet", "MGNet+AdaLAM": "mgnet+adalam"}


def mgnet_matcher(model: torch.nn.Module, conf: dict, conf_name: str) -> MGNetMatcher:
    """match_features' conf `conf_name` around `model`, with the evaluation's threshold (where
    given: mgnet_threshold None keeps the conf's) and precision (mgnet_precision: "auto" is the
    matcher's default)."""
    options = {k: v for k, v in match_confs[conf_name]["model"].items() if k not in ("name", "weights")}
    options.update(precision=conf["mgnet_precision"], weights="evaluated")
    if conf["mgnet_threshold"] is not None:
        options["threshold"] = conf["mgnet_threshold"]
    return MGNetMatcher(options, model=model)


@dataclass
class MGNetRun:
    """One MGNet conf on a pair: pairs (M, 2) its putative matches, keep (M,) MGNet's decision
    on them, kept (K, 2) the matches the matcher outputs (AdaLAM's additions included), the
    network's outputs (numpy) and the time of nearest neighbours, network and selection."""

    pairs: np.ndarray
    keep: np.ndarray
    kept: np.ndarray
    outputs: dict
    time: float


def run_mgnet(matcher: MGNetMatcher, data: dict) -> MGNetRun:
    """MGNetMatcher's own steps on one pair (forward without the batch axis), timed."""
    start = time.perf_counter()
    prepared = matcher.correspondences(data)
    decision = matcher.decide([prepared])[0]
    kept = matches0_to_pairs(matcher.select(prepared, decision)["matches0"])
    elapsed = time.perf_counter() - start
    outputs = {
        k: v.double().cpu().numpy() if k == "essential" else v.float().cpu().numpy()
        for k, v in decision.outputs.items()
    }
    return MGNetRun(prepared.pairs.cpu().numpy(), decision.keep.cpu().numpy(), kept.cpu().numpy(), outputs, elapsed)


def mgnet_pair_data(feats0: dict, feats1: dict, kpts: tuple, pair: PosedPair, mgnet_intrinsics: str):
    """MGNetMatcher's input of the pair (features without the batch axis) and the intrinsics
    its coordinates are normalized with: the undistorted keypoints and the true K, or ("guessed",
    as inside HLoc) the stored keypoints and the pinhole guessed from the image size."""
    if mgnet_intrinsics not in ("true", "guessed"):
        raise ValueError(f"mgnet_intrinsics must be 'true' or 'guessed', got {mgnet_intrinsics!r}")
    data = {}
    for i, f in enumerate((feats0, feats1)):
        keys = ["descriptors", "image_size", *(k for k in KEYPOINT_FEATURES if k in f)]
        data.update({f"{k}{i}": torch.from_numpy(np.asarray(f[k], np.float32)) for k in keys})
        data[f"descriptors{i}"] = descriptor_tensor(f)  # uint8 (ORB): Hamming nearest neighbours
        data[f"keypoints{i}"] = torch.from_numpy(np.asarray(f["keypoints"], np.float64))
    if mgnet_intrinsics == "guessed":
        return data, [guess_intrinsics(*np.asarray(f["image_size"], np.float64)) for f in (feats0, feats1)]
    for i, (kp, K) in enumerate(zip(kpts, (pair.K0, pair.K1))):
        data[f"keypoints{i}"], data[f"intrinsics{i}"] = torch.from_numpy(kp), torch.from_numpy(np.asarray(K))
    return data, [np.asarray(pair.K0, np.float64), np.asarray(pair.K1, np.float64)]


def _pose_errors(method: str, x0, x1, pair: PosedPair, conf: dict, E_cam=None) -> list:
    """[(rotation, translation) error] of each RANSAC run on the kept normalized matches; for
    "MGNet" the pose from the network's own E (brought to the true cameras, E_cam)."""
    if method == "MGNet":
        pose = recover_pose(E_cam, x0, x1)
        return [(np.inf, np.inf) if pose is None else relative_pose_error(*pose, pair.R, pair.t)]
    threshold = conf["ransac_threshold_px"] / mean_focal(pair.K0, pair.K1)
    return ransac_pose_errors(
        x0,
        x1,
        pair.R,
        pair.t,
        threshold,
        conf["ransac_confidence"],
        conf["ransac_runs"],
        conf["seed"],
        conf["estimator"],
    )


def evaluate_pair(
    pair: PosedPair, feats0: dict, feats1: dict, methods: Sequence[str], model: Optional[torch.nn.Module], conf: dict
) -> dict:
    """Per method: pose errors, kept / correct counts, time; plus the GT-inlier count. The
    MGNet methods run MGNetMatcher with match_features' confs (MGNET_METHOD_CONFS)."""
    K0, K1 = np.asarray(pair.K0, np.float64), np.asarray(pair.K1, np.float64)
    kpts0 = undistorted_pixels(np.asarray(feats0["keypoints"], np.float64), K0, pair.normalize0)
    kpts1 = undistorted_pixels(np.asarray(feats1["keypoints"], np.float64), K1, pair.normalize1)
    desc0, desc1 = descriptor_tensor(feats0), descriptor_tensor(feats1)  # uint8 (ORB): by Hamming distance

    def is_inlier(matches):
        if not len(matches):
            return np.zeros(0, bool)
        return (
            pixel_epipolar_distance(kpts0[matches[:, 0]], kpts1[matches[:, 1]], K0, K1, pair.R, pair.t)
            < conf["inlier_threshold_px"]
        )

    all_nn = _nn(desc0, desc1, {"do_mutual_check": False}).numpy()
    result = {"pair": f"{pair.name0} {pair.name1}", "gt_inliers": int(is_inlier(all_nn).sum()), "methods": {}}
    runs: dict[str, MGNetRun] = {}  # per MGNet conf, run once
    mgnet_input = None
    for method in methods:
        start, extra_time, E_cam = time.perf_counter(), 0.0, None
        if method in ("NN-ratio", "NN-mutual"):
            kept = _nn(desc0, desc1, match_confs[method]["model"]).numpy()
        elif method == "AdaLAM":  # on the keypoints as stored, as in match_features
            kept = matches0_to_pairs(adalam_matches0(feats0, feats1, pair).numpy())
        elif method == "NN-mutual+GT":
            mutual = _nn(desc0, desc1, match_confs["NN-mutual"]["model"]).numpy()
            kept = mutual[is_inlier(mutual)] if len(mutual) else mutual
        elif method == "NN+GT":
            kept = all_nn[is_inlier(all_nn)] if len(all_nn) else all_nn
        else:
            if model is None:
                raise ValueError(f"Method {method} needs an MGNet model.")
            if mgnet_input is None:  # the pair's features as MGNetMatcher takes them, once for all MGNet methods
                mgnet_input = mgnet_pair_data(feats0, feats1, (kpts0, kpts1), pair, conf["mgnet_intrinsics"])
            data, net_K = mgnet_input
            name = MGNET_METHOD_CONFS[method]
            if name not in runs:
                runs[name] = run_mgnet(mgnet_matcher(model, conf, name), data)
            run, start = runs[name], time.perf_counter()
            kept, extra_time = run.kept, run.time
            # MGNet's E relates its own input coordinates: bring it to the true cameras.
            E_cam = K1.T @ np.linalg.inv(net_K[1]).T @ run.outputs["essential"] @ np.linalg.inv(net_K[0]) @ K0
        x0, x1 = normalize_keypoints(kpts0[kept[:, 0]], K0), normalize_keypoints(kpts1[kept[:, 1]], K1)
        errors = _pose_errors(method, x0, x1, pair, conf, E_cam)
        result["methods"][method] = {
            "error_R": errors[0][0],
            "error_t": errors[0][1],
            "errors": [max(e) for e in errors],
            "kept": int(len(kept)),
            "correct": int(is_inlier(kept).sum()),
            "time": time.perf_counter() - start + extra_time,
        }
    if runs:  # the scores of the putative matches, for the keep-rule sweep and the pictures
        run = runs.get("mgnet", next(iter(runs.values())))
        result["mgnet_matches"] = (run.pairs, run.keep)
        result["mgnet_scores"] = {
            "verification": run.outputs["verification"],
            "probability": run.outputs["probabilities"],
            "correct": is_inlier(run.pairs),
            "matches": run.pairs,
            "kpts0": kpts0,
            "kpts1": kpts1,
        }
    return result


def sweep_keep_rules(
    results: list[dict], pairs: list[PosedPair], conf: dict, thresholds: Sequence[float] = SWEEP_THRESHOLDS
) -> dict:
    """For each keep score and threshold: precision and recall of the kept matches (over
    the GT inliers among all nearest neighbours, as in the table) and AUC@5/10/20 of the
    pose from RANSAC on them."""
    sweep = {}
    for rule in KEEP_SCORES:
        rows = []
        for threshold in thresholds:
            errors, tp, kept_total = [], 0, 0
            for result, pair in zip(results, pairs):
                s = result["mgnet_scores"]
                keep = keep_score(rule, s["verification"], s["probability"]) > threshold
                kept = s["matches"][keep]
                tp += int((keep & s["correct"]).sum())
                kept_total += int(keep.sum())
                K0, K1 = np.asarray(pair.K0, np.float64), np.asarray(pair.K1, np.float64)
                x0 = normalize_keypoints(s["kpts0"][kept[:, 0]], K0)
                x1 = normalize_keypoints(s["kpts1"][kept[:, 1]], K1)
                errors += [
                    max(e)
                    for e in ransac_pose_errors(
                        x0,
                        x1,
                        pair.R,
                        pair.t,
                        conf["ransac_threshold_px"] / mean_focal(K0, K1),
                        conf["ransac_confidence"],
                        conf["ransac_runs"],
                        conf["seed"],
                        conf["estimator"],
                    )
                ]
            gt = sum(r["gt_inliers"] for r in results)
            rows.append(
                {
                    "threshold": threshold,
                    "precision": tp / max(kept_total, 1),
                    "recall": tp / max(gt, 1),
                    **{f"AUC{t}": a for t, a in zip(THRESHOLDS, pose_auc(errors, THRESHOLDS))},
                }
            )
        sweep[rule] = rows
    return sweep


def plot_sweep(path: Path, sweeps: dict[str, dict]) -> None:
    """Precision against recall, and RANSAC AUC@5 against the threshold, per keep score
    and evaluated set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, (name, sweep) in enumerate(sweeps.items()):
        for rule, style in zip(KEEP_SCORES, ("-", "--", ":", "-.")):
            rows = sweep[rule]
            ax0.plot(
                [r["recall"] for r in rows],
                [r["precision"] for r in rows],
                style,
                marker=".",
                color=f"C{k}",
                label=f"{name} {rule}",
            )
            ax1.plot(
                [r["threshold"] for r in rows],
                [r["AUC5"] for r in rows],
                style,
                marker=".",
                color=f"C{k}",
                label=f"{name} {rule}",
            )
    ax0.set_xlabel("recall of GT inliers")
    ax0.set_ylabel("precision of kept matches")
    ax0.grid(alpha=0.3)
    ax1.set_xlabel("keep threshold")
    ax1.set_ylabel("AUC@5 (RANSAC on kept matches)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_sweep(name: str, sweep: dict) -> str:
    lines = [
        f"{name}: keep rule sweep (precision / recall / AUC@5 after RANSAC)",
        "| threshold | " + " | ".join(KEEP_SCORES) + " |",
        "|---" * (len(KEEP_SCORES) + 1) + "|",
    ]
    for k, threshold in enumerate(sweep[KEEP_SCORES[0]]):
        cells = [
            f"{sweep[r][k]['precision']:.3f} / {sweep[r][k]['recall']:.3f} / {sweep[r][k]['AUC5']:.3f}"
            for r in KEEP_SCORES
        ]
        lines.append(f"| {threshold['threshold']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summarize(results: list[dict], methods: Sequence[str]) -> dict:
    """Per method: AUC, mAP (over every RANSAC run of every pair), precision / recall
    (pooled over pairs), time per pair."""
    table = {}
    gt_total = sum(r["gt_inliers"] for r in results)
    for method in methods:
        rows = [r["methods"][method] for r in results]
        errors = [e for row in rows for e in row["errors"]]
        kept = sum(row["kept"] for row in rows)
        correct = sum(row["correct"] for row in rows)
        table[method] = {
            "auc": pose_auc(errors, THRESHOLDS),
            "map": pose_map(errors, THRESHOLDS),
            "precision": correct / kept if kept else 0.0,
            "recall": correct / gt_total if gt_total else 0.0,
            "mean_precision": float(np.mean([row["correct"] / row["kept"] if row["kept"] else 0.0 for row in rows])),
            "mean_recall": float(
                np.mean([row["correct"] / r["gt_inliers"] if r["gt_inliers"] else 0.0 for row, r in zip(rows, results)])
            ),
            "matches_per_pair": kept / max(len(rows), 1),
            "time_per_pair_ms": 1000 * float(np.mean([row["time"] for row in rows])),
            "failures": int(sum(not np.isfinite(e) for e in errors)),
        }
    return table


def format_table(name: str, num_pairs: int, table: dict) -> str:
    head = f"{name} ({num_pairs} pairs)"
    lines = [head, f"{'method':<14}{'AUC@5/10/20':<22}{'mAP@5/10/20':<22}{'P':>6}{'R':>6}{'matches':>9}{'ms/pair':>9}"]
    for method, row in table.items():
        auc = "/".join(f"{v:.3f}" for v in row["auc"])
        mAP = "/".join(f"{v:.3f}" for v in row["map"])
        lines.append(
            f"{method:<14}{auc:<22}{mAP:<22}{row['precision']:>6.2f}{row['recall']:>6.2f}"
            f"{row['matches_per_pair']:>9.0f}{row['time_per_pair_ms']:>9.1f}"
        )
    return "\n".join(lines)


def plot_matches(
    path: Path,
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0,
    kpts1,
    matches,
    keep,
    correct,
    title: str,
    max_lines: int = PLOT_LINES,
):
    """Both images side by side: kept matches green (correct) / red (wrong), rejected
    ones thin blue (wrong) / yellow (correct); a random `max_lines` of them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = max(image0.shape[0], image1.shape[0])
    canvas = np.zeros((h, image0.shape[1] + image1.shape[1]), np.uint8)
    canvas[: image0.shape[0], : image0.shape[1]] = image0
    canvas[: image1.shape[0], image0.shape[1] :] = image1
    fig = plt.figure(figsize=(canvas.shape[1] / 200, canvas.shape[0] / 200 + 0.6), dpi=100)
    ax = fig.add_axes([0, 0, 1, canvas.shape[0] / 200 / (canvas.shape[0] / 200 + 0.6)])
    ax.imshow(canvas, cmap="gray", vmin=0, vmax=255)
    ax.set_axis_off()
    if len(matches) > max_lines:
        shown = np.random.default_rng(0).choice(len(matches), max_lines, replace=False)
        matches, keep, correct = matches[shown], keep[shown], correct[shown]
    p0, p1 = kpts0[matches[:, 0]], kpts1[matches[:, 1]] + np.array([image0.shape[1], 0])
    for selection, color, width in (
        (~keep & ~correct, (0.2, 0.45, 1.0, 0.45), 0.4),
        (~keep & correct, (0.8, 0.7, 0.0, 0.6), 0.4),
        (keep & ~correct, (1.0, 0.1, 0.1, 0.9), 0.6),
        (keep & correct, (0.1, 0.9, 0.1, 0.8), 0.5),
    ):
        for a, b in zip(p0[selection], p1[selection]):
            ax.plot([a[0], b[0]], [a[1], b[1]], color=color, linewidth=width)
    fig.suptitle(title, fontsize=6)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluate_set(
    name: str,
    pairs: list[PosedPair],
    image_dir: Path,
    output: Path,
    methods: Sequence[str],
    model: Optional[torch.nn.Module],
    conf: dict,
) -> dict:
    """Features (cached in output), every pair, the summary table and the pictures. With
    conf["night"], the second images are night renderings and the set is named
    "NAME-night-CONF"."""
    image_dir = Path(image_dir)
    names = sorted({p.name0 for p in pairs} | {p.name1 for p in pairs})
    for n in names:
        if not (image_dir / n).exists():
            raise FileNotFoundError(f"Image {n} of {name} not found in {image_dir}")
    feature_path = scene_features(image_dir, names, feature_cache_path(output, name, conf), conf)
    with open_h5(feature_path) as features:
        cache = {n: read_features(features, n) for n in names}
    cache1, image_dir1 = cache, image_dir
    if conf["night"]:
        names1 = sorted({p.name1 for p in pairs})
        image_dir1 = night.render_images(image_dir, names1, output, conf["night"], conf["night_seed"])
        night_path = feature_cache_path(output, f"{name}-{image_dir1.name}", conf)
        name = f"{name}-night-{conf['night']}"
        with open_h5(scene_features(image_dir1, names1, night_path, conf)) as features:
            cache1 = {n: read_features(features, n) for n in names1}
    results = []
    for pair in tqdm(pairs, desc=name):
        results.append(evaluate_pair(pair, cache[pair.name0], cache1[pair.name1], methods, model, conf))
    table = summarize(results, methods)
    sweep = (
        sweep_keep_rules(results, pairs, conf)
        if conf["sweep"] and any(m.startswith("MGNet") for m in methods)
        else None
    )
    if any(m.startswith("MGNet") for m in methods):
        for pair, result in list(zip(pairs, results))[: conf["num_plots"]]:
            matches, keep = result["mgnet_matches"]
            k0, k1 = cache[pair.name0]["keypoints"], cache1[pair.name1]["keypoints"]
            correct = result["mgnet_scores"]["correct"]
            title = (
                f"{name}: {pair.name0} - {pair.name1} ({min(len(matches), PLOT_LINES)} lines shown)\n"
                f"MGNet keeps {keep.sum()} of {len(matches)} input matches ({(keep & correct).sum()} correct: green, "
                f"{(keep & ~correct).sum()} wrong: red),\n"
                f"rejects {(~keep & correct).sum()} correct (yellow), {(~keep & ~correct).sum()} wrong (blue)"
            )
            stem = f"{pair.name0}-{pair.name1}".replace("/", "-")
            plot_matches(
                output / "plots" / f"{name}-{stem}.png",
                extract_features.read_image(image_dir / pair.name0),
                extract_features.read_image(image_dir1 / pair.name1),
                k0,
                k1,
                matches,
                keep,
                correct,
                title,
            )
    for r in results:
        r.pop("mgnet_matches", None)
        r.pop("mgnet_scores", None)
    evaluation = {"name": name, "num_pairs": len(pairs), "table": table, "pairs": results}
    if sweep is not None:
        evaluation["sweep"] = sweep
    return evaluation


def evaluation_sources(strecha: Sequence[Path], colmap: Sequence[tuple[Path, Path]], manifest, root) -> list[tuple]:
    """(name, kind, path, images, excluded image names) of each set to evaluate."""
    sources = [(Path(scene).name, "strecha", Path(scene), None, ()) for scene in strecha]
    sources += [(Path(m).resolve().parent.name, "colmap", Path(m), Path(i), ()) for m, i in colmap]
    for source in read_manifest(manifest, root) if manifest is not None else []:
        path = Path(source["path"])
        sources.append(
            (source.get("name", path.name), source["kind"], path, source.get("images"), source.get("exclude", ()))
        )
    return sources


def print_tables(evaluations: list[dict]) -> dict | None:
    """Print each set's table and, for several sets, their mean (returned; None for one set)."""
    for evaluation in evaluations:
        print(format_table(evaluation["name"], evaluation["num_pairs"], evaluation["table"]))
    if len(evaluations) < 2:
        return None
    first = evaluations[0]["table"]
    mean = {m: {k: np.mean([e["table"][m][k] for e in evaluations], axis=0).tolist() for k in first[m]} for m in first}
    print(format_table(f"mean over {len(evaluations)} sets", sum(e["num_pairs"] for e in evaluations), mean))
    return mean


BASELINES = ("NN-ratio", "AdaLAM")  # what each MGNet method's difference is measured against


def auc_differences(evaluations: list[dict], methods: Sequence[str]) -> list[dict]:
    """AUC@5 of each MGNet method minus each baseline run beside it, per set and (for several
    sets) their mean, with the 95 % interval of poses.paired_auc_difference."""
    out = []
    for method in (m for m in methods if m.startswith("MGNet")):
        for baseline in (b for b in BASELINES if b in methods):
            per_set = [
                [(r["methods"][method]["errors"], r["methods"][baseline]["errors"]) for r in e["pairs"]]
                for e in evaluations
            ]
            entry = {"method": method, "baseline": baseline}
            entry["sets"] = {e["name"]: paired_auc_difference([s]) for e, s in zip(evaluations, per_set) if s}
            entry["mean"] = paired_auc_difference(per_set) if len(per_set) > 1 and all(per_set) else None
            out.append(entry)
    return out


def difference_text(value: dict) -> str:
    """One paired_auc_difference result: "+0.012 [-0.020, +0.045]"."""
    low, high = value["ci95"]
    return f"{value['difference']:+.3f} [{low:+.3f}, {high:+.3f}]"


def format_differences(differences: list[dict]) -> str:
    """The AUC@5 differences as printed lines: difference [95 % interval] per set and mean."""
    lines = ["AUC@5 difference to the baselines, [95 % paired bootstrap interval over pairs]"]
    for d in differences:
        cells = [*d["sets"].items()] + ([("mean", d["mean"])] if d["mean"] else [])
        text = ", ".join(f"{name} {difference_text(v)}" for name, v in cells)
        lines.append(f"{d['method']} - {d['baseline']}: {text}")
    return "\n".join(lines)


def main(
    output: Path,
    strecha: Sequence[Path] = (),
    pairs_file: Optional[Path] = None,
    image_dir: Optional[Path] = None,
    weights: Optional[str] = "default",
    methods: Sequence[str] = DEFAULT_METHODS,
    conf: Optional[dict] = None,
    colmap: Sequence[tuple[Path, Path]] = (),
    manifest: Optional[Path] = None,
    root: Optional[Path] = None,
    strecha_dir: Optional[Path] = None,
) -> list[dict]:
    """Evaluate on each Strecha scene, COLMAP (model, images) pair, pairs file and the
    sources of a data manifest (mgnet_hloc.training.data.build.read_manifest); print per-scene and
    mean tables and save them (output/results.json, pictures in output/plots).
    methods: METHODS or their matcher names (MATCHERS). Bad input is refused before anything
    is logged or written; an output folder made by a run that fails is removed where empty."""
    conf = {**confs["default"], **(conf or {})}
    methods = methods_of(methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"Unknown methods {unknown}; known: {list(METHODS)} (or {list(MATCHERS)})")
    if conf["estimator"] not in POSE_ESTIMATORS:
        raise ValueError(f"Unknown estimator {conf['estimator']!r}; known: {list(POSE_ESTIMATORS)}")
    sources = evaluation_sources(strecha, colmap, manifest, root)
    if not sources and pairs_file is None:
        raise ValueError(
            "Nothing to evaluate: give Strecha scenes, COLMAP models, a manifest or a pairs file with an image folder."
        )
    if pairs_file is not None and image_dir is None:
        raise ValueError("A pairs file needs its image folder (image_dir).")
    if pairs_file is not None and not Path(pairs_file).is_file():
        raise FileNotFoundError(f"Pairs file {pairs_file} does not exist.")
    for _, kind, path, _, _ in sources:
        if kind == "strecha":
            resolve_strecha_scene(path, strecha_dir)
    model = None
    if any(m.startswith("MGNet") for m in methods):
        from ..checkpoint import load_model

        model = load_model(weights)
    logger.info(f"Relative-pose evaluation with configuration:\n{pprint.pformat(conf)}")
    output = Path(output)
    made = [p for p in (output, *output.parents) if not p.exists()]
    output.mkdir(parents=True, exist_ok=True)
    try:
        return _evaluate(output, sources, pairs_file, image_dir, weights, methods, conf, model, strecha_dir)
    except BaseException:
        for folder in made:  # deepest first: what this run made and left empty
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
        raise


def _evaluate(output, sources, pairs_file, image_dir, weights, methods, conf, model, strecha_dir) -> list[dict]:
    """main's evaluation once its input is checked and `output` exists."""
    from ..provenance import run_record

    provenance = run_record(weights if model is not None else None)  # the commit as the run starts
    evaluations = []
    for name, kind, path, images, exclude in sources:
        if kind == "strecha":
            scene = resolve_strecha_scene(path, strecha_dir)
            pairs = pairs_from_strecha(scene, conf["max_rotation_deg"])
            pairs = [p for p in pairs if p.name0 not in exclude and p.name1 not in exclude]
            images = scene / "images"
        else:
            if kind == "photos":
                images, path = path, reconstruct.main(path, output / f"{name}-reconstruction")
            pairs = pairs_from_colmap(path, images, conf["max_rotation_deg"], exclude)
        evaluations.append(evaluate_set(name, pairs, images, output, methods, model, conf))
    if pairs_file is not None:
        pairs = pairs_from_gt_file(pairs_file)
        evaluations.append(evaluate_set(Path(pairs_file).stem, pairs, Path(image_dir), output, methods, model, conf))
    mean = print_tables(evaluations)
    sweeps = {e["name"]: e["sweep"] for e in evaluations if "sweep" in e}
    if sweeps:
        for name, sweep in sweeps.items():
            print(format_sweep(name, sweep))
        plot_sweep(output / "keep_rule_sweep.png", sweeps)
    differences = auc_differences(evaluations, methods)
    if differences:
        print(format_differences(differences))
    report = {"conf": conf, "weights": str(weights), "evaluations": evaluations, "mean": mean}
    report["differences"] = differences
    report["provenance"] = provenance
    atomic_write_text(output / "results.json", json.dumps(report, indent=1, default=float))
    logger.info(f"Wrote {output / 'results.json'} and pictures in {output / 'plots'}.")
    return evaluations


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.evaluation.eval_pose", __doc__)
    parser.add_argument(
        "--strecha", nargs="*", type=Path, default=[], help="Strecha-format scene folders, or names under --strecha_dir"
    )
    parser.add_argument("--strecha_dir", type=Path, help="the folder of Strecha scenes that scene names refer to")
    parser.add_argument(
        "--colmap",
        nargs=2,
        type=Path,
        action="append",
        default=[],
        metavar=("MODEL_DIR", "IMAGE_DIR"),
        help="a COLMAP model and its images (repeatable)",
    )
    parser.add_argument("--manifest", type=Path, help="data manifest of scenes to evaluate (configs/data-val.json)")
    parser.add_argument("--root", type=Path, help="folder that the manifest's relative paths start from")
    parser.add_argument("--sweep", action="store_true", help="sweep MGNet's keep score and threshold (plot + table)")
    parser.add_argument("--pairs", type=Path, help="SuperGlue pairs_with_gt file")
    parser.add_argument("--image_dir", type=Path, help="images of the pairs file")
    parser.add_argument("--export_dir", type=Path, required=True, help="output folder (results.json, plots/)")
    parser.add_argument("--weights", default="default", help="'default', a checkpoint path, or 'none' (untrained)")
    parser.add_argument(
        "--matchers",
        nargs="+",
        default=list(DEFAULT_MATCHERS),
        choices=list(MATCHERS),
        help="the matchers compared, by match_features' (HLoc's) conf names, RANSAC on each one's matches "
        "(mgnet: MGNet's pose from its own E, no RANSAC; mgnet+ransac: RANSAC on its kept matches; "
        "NN-mutual+GT, NN+GT: the ceilings); results.json names them MGNet, MGNet+RANSAC, MGNet+AdaLAM",
    )
    parser.add_argument(
        "--max_rotation_deg", type=float, help="largest relative rotation of a Strecha pair (default: the conf's)"
    )
    parser.add_argument(
        "--feature_conf",
        choices=list(extract_features.confs),
        help="SIFT settings (extraction conf; default sift-4096; sift: HLoc's)",
    )
    parser.add_argument("--ransac_runs", type=int, help="RANSAC runs per pair, each a new sample (default 1)")
    parser.add_argument(
        "--estimator",
        choices=list(POSE_ESTIMATORS),
        help="pose RANSAC: OpenCV's five-point (default) or pycolmap's LO-RANSAC with refinement",
    )
    parser.add_argument("--num_plots", type=int, help="pictures of kept and rejected matches (default: the conf's)")
    parser.add_argument(
        "--night",
        choices=list(night.confs),
        help="day-night pairs: the second image of each pair rendered as night by this model (training.night)",
    )
    parser.add_argument("--night_seed", type=int, help="seed of the night renderings (default 0)")
    parser.add_argument(
        "--mgnet_threshold",
        type=float,
        help="keep matches with MGNet score above this (default: the weights' keep_threshold)",
    )
    parser.add_argument(
        "--mgnet_intrinsics",
        choices=["true", "guessed"],
        help="normalize MGNet's input with the true K (default) or the guessed pinhole, as in HLoc",
    )
    parser.add_argument(
        "--precision",
        choices=["auto", "fp32", "bf16", "fp16"],
        help="MGNet's precision (default: the conf's, auto: as MGNetMatcher runs it, fp32)",
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.evaluation.eval_pose` with these arguments."""
    args = parser().parse_args(argv)
    overrides = {
        k: v
        for k, v in (
            ("max_rotation_deg", args.max_rotation_deg),
            ("num_plots", args.num_plots),
            ("mgnet_threshold", args.mgnet_threshold),
            ("features", args.feature_conf),
            ("ransac_runs", args.ransac_runs),
            ("estimator", args.estimator),
            ("mgnet_intrinsics", args.mgnet_intrinsics),
            ("mgnet_precision", args.precision),
            ("night", args.night),
            ("night_seed", args.night_seed),
        )
        if v is not None
    }
    if args.sweep:
        overrides["sweep"] = True
    main(
        args.export_dir,
        args.strecha,
        args.pairs,
        args.image_dir,
        None if args.weights.lower() == "none" else args.weights,
        methods_of(args.matchers),
        overrides,
        [tuple(c) for c in args.colmap],
        args.manifest,
        args.root,
        args.strecha_dir,
    )


if __name__ == "__main__":
    sys.exit(cli())
