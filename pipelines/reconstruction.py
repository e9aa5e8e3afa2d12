"""Structure from motion with unknown poses, one model per matcher, compared in one report.

`python -m pipelines.reconstruction --image_dir DIR --export_dir OUT --matchers mgnet NN-ratio
AdaLAM colmap [--gt GT]`. Stages, each kept in --export_dir and resumed, keyed by content
(pipelines.stage_keys): each records the key of its inputs beside its output,
`<artefact>.key.json` (the images' names, sizes and modification times; the keys of the stages
it reads), and is kept only for the same key, else redone, atomically, the log saying why
("3 images added (...); redone"): images added to --image_dir are in the next run's features,
pairs, matches and models. A re-run with other options (--image_dir, --feature_conf,
--camera_mode, a matcher's conf or weights, --mapper; `<artefact>.provenance.json`, as in
pipelines.aachen) refuses to replace what they made, naming it. A file of --image_dir that is
not a readable image is skipped (counted in one log line); a folder without a readable image
is an error naming it.
  features   COLMAP SIFT (pycolmap.extract_features) of every image into `database.db`, with
             the --feature_conf's options (keypoint limit, peak threshold, first octave,
             RootSIFT, resize_max as max_image_size), cameras as --camera_mode;
  pairs      every pair (`pairs-exhaustive.txt`), or with --num_retrieved the bag-of-words
             retrieval of pipelines.pairs (`pairs-retrieval{N}.txt`, on `features.h5` read from
             the database);
  matching   per matcher a copy `MATCHER/matches.db` of the features with the matcher's
             matches: for a match_features conf, mgnet_hloc.colmap_db on the pairs; for
             `colmap`, COLMAP's own matching (pycolmap.match_exhaustive with its defaults: the
             baseline a COLMAP user starts from; always exhaustive), its verification skipped;
  verification  per matcher and seed S of --seeds, `MATCHER/seed-S/database.db`: COLMAP's
             geometric verification of those matches (colmap_db.verify_matches, the same for
             every matcher), its RANSAC seeded by S;
  mapping    pycolmap.incremental_mapping (--mapper global: pycolmap.global_mapping, GLOMAP),
             seeded by S, into `MATCHER/seed-S/sfm` (the model with the most registered images)
             and its summary;
  report     `report.md`, `report.json`, `report.png` side by side: registered images, 3D
             points, mean track length, mean reprojection error, matches, time per stage; with
             --gt (a COLMAP model or a Strecha scene folder) the pose accuracy: AUC@3/5/10 deg
             of the larger of the relative rotation and translation-direction errors over
             all image pairs of the ground truth, a pair with an unregistered image counting
             as a failure (the Image Matching Challenge's multiview protocol and GLOMAP's),
             and, for a COLMAP model with points, how many verified pairs share fewer than 15
             of its points (a two-view geometry that the ground truth does not support).
             Each number is the mean over the seeds; the table also lists AUC@5 per seed.
The verification's and the mapper's random draws move these numbers on small scenes as much
as a change of matcher does: compare matchers over several seeds.
The translation direction is compared with its sign (a model fixes it, an essential matrix
does not), so a flipped direction is a 180-degree error.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from mgnet_hloc import colmap_db, extract_features, logger
from mgnet_hloc.colmap_db import colmap_logging
from mgnet_hloc.atomic import atomic_path, atomic_write_text
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.training.data.scenes import load_strecha_scene
from mgnet_hloc.poses import pose_auc, rotation_angle_deg
from mgnet_hloc.io import H5Appender, features_for_writing
from mgnet_hloc.provenance import run_record
from mgnet_hloc.validation import positive_int

from . import pairs as pair_selection
from .aachen import (
    MATCHERS as HLOC_MATCHERS,
    check_provenance,
    matcher_conf,
    runs_mgnet,
    weights_digest,
    weights_record,
)
from .models import read_model
from .stage_keys import StageKey, image_key, log_stage

MATCHERS = (*HLOC_MATCHERS, "colmap")  # and COLMAP's own matching
MAPPERS = ("incremental", "global")
AUC_THRESHOLDS = (3, 5, 10)
MIN_COVISIBLE_POINTS = 15  # COLMAP's min_num_inliers: fewer shared points cannot give a correct two-view geometry
CAMERA_MODES = {"auto": pycolmap.CameraMode.AUTO, "single": pycolmap.CameraMode.SINGLE}
CAMERA_MODES["per_image"] = pycolmap.CameraMode.PER_IMAGE
CAMERA_MODES["per_folder"] = pycolmap.CameraMode.PER_FOLDER


@dataclass
class ReconstructionOptions:
    """What `run` does, as `python -m pipelines.reconstruction` takes it (see `parser`)."""

    image_dir: Path
    export_dir: Path = Path("outputs/reconstruction")
    matchers: Sequence[str] = ("mgnet", "NN-ratio", "AdaLAM", "colmap")
    feature_conf: dict = field(default_factory=lambda: extract_features.confs["sift-4096"])
    camera_mode: str = "auto"
    num_retrieved: int | None = None
    mapper: str = "incremental"
    gt: Path | None = None
    weights: str | None = None
    device: str | None = None
    num_threads: int = -1
    seeds: Sequence[int] = (0,)
    verbose: bool = False


@dataclass(frozen=True)
class ColmapConf:
    """What the COLMAP stages share: the folder of their outputs, COLMAP's threads (-1: all
    cores) and whether COLMAP's own log is shown."""

    export_dir: Path
    num_threads: int = -1
    verbose: bool = False


def extraction_options(feature_conf: dict, num_threads: int = -1) -> pycolmap.FeatureExtractionOptions:
    """pycolmap's SIFT options of an mgnet_hloc.extract_features conf (SIFT confs only)."""
    model = feature_conf["model"]
    if model["name"] != "dog":
        raise ValueError(f"COLMAP extracts SIFT only, not {model['name']!r} (--feature_conf).")
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = num_threads
    for key, value in model.get("options", {}).items():
        setattr(options.sift, key, value)
    if model.get("max_keypoints", -1) > 0:
        options.sift.max_num_features = int(model["max_keypoints"])
    rootsift = model.get("descriptor", "rootsift") == "rootsift"
    options.sift.normalization = pycolmap.Normalization.L1_ROOT if rootsift else pycolmap.Normalization.L2
    if feature_conf.get("preprocessing", {}).get("resize_max"):
        options.max_image_size = int(feature_conf["preprocessing"]["resize_max"])
    return options


def _timed_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def extract(colmap: ColmapConf, image_dir: Path, feature_conf: dict, camera_mode: str) -> tuple[Path, StageKey]:
    """Stage features: export_dir/database.db, its time in database.db.json; kept when made
    from the same images (names, sizes, modification times: stage_keys.image_key), else redone."""
    database = colmap.export_dir / "database.db"
    check_provenance(
        database,
        {
            "image_dir": str(Path(image_dir).resolve()),
            "features": feature_conf,
            "camera_mode": camera_mode,
        },
    )
    images = image_key(image_dir)
    key = StageKey(database, {"images": images.images})
    reason = key.reason(database.exists() and database.with_name("database.db.json").exists())
    log_stage("Features", database, reason)
    if reason is None:
        return database, key
    start = time.time()
    with atomic_path(database) as tmp, colmap_logging(colmap.verbose):
        pycolmap.extract_features(
            tmp,
            image_dir,
            image_names=images.names,
            camera_mode=CAMERA_MODES[camera_mode],
            extraction_options=extraction_options(feature_conf, colmap.num_threads),
        )
        with reading(tmp) as db:
            stats = {"images": db.num_images(), "keypoints": db.num_keypoints(), "seconds": time.time() - start}
        if not stats["images"]:  # the old database, if any, stays
            count = len(images.images)
            raise ValueError(f"Image folder {image_dir}: COLMAP could read none of its {count} images.")
    atomic_write_text(database.with_name("database.db.json"), json.dumps(stats, indent=2) + "\n")
    key.done()
    logger.info("Extracted %d keypoints in %d images (%.1f s).", stats["keypoints"], stats["images"], stats["seconds"])
    return database, key


@contextmanager
def reading(database: Path):
    """The database opened from a temporary copy (opening with COLMAP may write to the file)."""
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / "database.db"
        shutil.copyfile(database, copy)
        with pycolmap.Database.open(copy) as db:
            yield db


def image_names(database: Path) -> list[str]:
    """The names of the database's images, sorted."""
    with reading(database) as db:
        return sorted(im.name for im in db.read_all_images())


def export_features(database: Path, features_key: StageKey, path: Path) -> StageKey:
    """The database's keypoints and descriptors as an HLoc features.h5 (for retrieval); kept
    when made from this database (features_key), else redone."""
    key = StageKey(path, {"features": features_key.digest})
    reason = key.reason(path.exists())
    log_stage("Features for retrieval", path, reason)
    if reason is None:
        return key
    with atomic_path(path) as tmp:
        with reading(database) as db, H5Appender(tmp) as out:
            cameras = {c.camera_id: c for c in db.read_all_cameras()}
            for image in db.read_all_images():
                feats = colmap_db.read_image_features(db, image, cameras[image.camera_id])
                keep = ("keypoints", "descriptors", "scores", "scales", "oris", "image_size")
                out.add(image.name, *features_for_writing({k: feats[k] for k in keep}))
    key.done()
    return key


def select_pairs(num_retrieved: int | None, export_dir: Path, database: Path, features_key: StageKey) -> StageKey:
    """Stage pairs: every pair, or the num_retrieved (--num_retrieved) most similar images of
    each; kept when made from this database (features_key), else redone. Returns the pairs
    file's key (its output: the file)."""
    names = image_names(database)
    if num_retrieved is None:
        path = export_dir / "pairs-exhaustive.txt"
        key = StageKey(path, {"names": names})
        reason = key.reason(path.exists())
        log_stage("Pairs", path, reason)
        if reason is not None:
            pair_selection.write_pairs(list(itertools.combinations(names, 2)), path)
            key.done()
        return key
    path = export_dir / f"pairs-retrieval{num_retrieved}.txt"
    features = export_features(database, features_key, export_dir / "features.h5")
    key = StageKey(path, {"features": features.digest})
    reason = key.reason(path.exists())
    log_stage("Pairs", path, reason)
    if reason is not None:
        found = pair_selection.retrieval_pairs(features.output, names, names, num_retrieved + 1)
        chosen = sorted({tuple(sorted(p)) for p in found if p[0] != p[1]})
        pair_selection.write_pairs(chosen, path)
        key.done()
    return key


def match(
    colmap: ColmapConf,
    name: str,
    database: Path,
    features: StageKey,
    pairs: StageKey,
    weights: str | None,
    device: str | None,
    retrieved: bool,
) -> StageKey:
    """Stage matching of one matcher: MATCHER/matches.db (the features and the matcher's
    matches, no two-view geometries) and its statistics (.json); kept when made from these
    features and pairs (their keys), else redone. weights, device: MGNet's; retrieved: the
    pairs are retrieval's (colmap warns that it matches every pair)."""
    output = colmap.export_dir / name / "matches.db"
    conf = None if name == "colmap" else matcher_conf(name, weights, device)
    pairs_path = pairs.output
    made_from = {"features": "database.db", "pairs": pairs_path.name}
    if conf is not None:
        made_from["matcher"] = {k: v for k, v in conf["model"].items() if k not in ("weights", "device")}
        made_from["weights"] = weights_digest(conf["model"]["weights"]) if runs_mgnet(name) else None
    check_provenance(output, made_from)
    stats_path = output.with_name("matches.db.json")
    key = StageKey(output, {"features": features.digest, "pairs": pairs.digest})
    reason = key.reason(output.exists() and stats_path.exists())
    log_stage(f"Matches of {name}", output, reason)
    if reason is None:
        return key
    if conf is not None:
        colmap_db.main(database, output, conf, pairs=pairs_path, verify=False, overwrite=True, name=name)
        key.done()
        return key
    if retrieved:
        logger.warning("colmap matches every pair (pycolmap.match_exhaustive), not the %s.", pairs_path.name)
    start = time.time()
    with colmap_db.database_copy(database, output) as tmp, colmap_logging(colmap.verbose):
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = colmap.num_threads  # COLMAP's defaults otherwise
        matching.skip_geometric_verification = True
        pycolmap.match_exhaustive(tmp, matching_options=matching)
    with reading(output) as db:
        stats = {
            "conf": "colmap",
            "pairs": db.num_images() * (db.num_images() - 1) // 2,
            "kept_matches": db.num_matches(),
        }
    stats["seconds"] = time.time() - start
    atomic_write_text(stats_path, json.dumps(stats, indent=2) + "\n")
    key.done()
    return key


def verify(colmap: ColmapConf, name: str, matches: StageKey, seed: int) -> StageKey:
    """Stage verification of one matcher and seed: MATCHER/seed-S/database.db, the matches with
    COLMAP's two-view geometries (colmap_db.verify_matches, RANSAC seeded by S), and its
    statistics (.json); kept when made from these matches (their key), else redone."""
    output = colmap.export_dir / name / f"seed-{seed}" / "database.db"
    output.parent.mkdir(parents=True, exist_ok=True)
    stats_path = output.with_name("database.db.json")
    key = StageKey(output, {"matches": matches.digest, "seed": seed})
    reason = key.reason(output.exists() and stats_path.exists())
    log_stage(f"Verified matches of {name}", output, reason)
    if reason is None:
        return key
    with colmap_db.database_copy(matches.output, output) as tmp, colmap_logging(colmap.verbose):
        stats = colmap_db.verify_matches(tmp, seed, colmap.num_threads)
    atomic_write_text(stats_path, json.dumps(stats, indent=2) + "\n")
    key.done()
    return key


def summarize(rec: pycolmap.Reconstruction | None, num_images: int) -> dict:
    """Registered images (of num_images), points, observations, track length, reprojection error."""
    if rec is None:
        return {
            "registered_images": 0,
            "images": num_images,
            "points3D": 0,
            "observations": 0,
            "mean_track_length": None,
            "mean_reprojection_error": None,
        }
    return {
        "registered_images": rec.num_reg_images(),
        "images": num_images,
        "points3D": rec.num_points3D(),
        "observations": rec.compute_num_observations(),
        "mean_track_length": rec.compute_mean_track_length() if rec.num_points3D() else None,
        "mean_reprojection_error": rec.compute_mean_reprojection_error() if rec.num_points3D() else None,
    }


def map_matches(
    colmap: ColmapConf, name: str, verified: StageKey, num_images: int, seed: int, image_dir: Path, mapper: str
) -> Path:
    """Stage mapping of one matcher and seed: MATCHER/seed-S/sfm/model (the largest model) and
    its summary.json, from the verified matches (their key) and the images of image_dir; kept
    when made from them, else redone (the new model replaces the old one once written);
    another mapper (--mapper) is refused."""
    database = verified.output
    sfm = database.parent / "sfm"
    summary_path = sfm / "summary.json"
    key = StageKey(sfm, {"verified": verified.digest, "seed": seed}, options={"mapper": mapper})
    key.check_options()
    reason = key.reason(summary_path.exists())
    log_stage(f"Model of {name}", sfm, reason)
    if reason is None:
        return sfm
    start = time.time()
    work = sfm / "models.tmp"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    with colmap_logging(colmap.verbose):
        if mapper == "global":
            mapper_options = pycolmap.GlobalPipelineOptions()
            mapper_options.random_seed, mapper_options.num_threads = seed, colmap.num_threads
            models = pycolmap.global_mapping(database, image_dir, work, mapper_options)
        else:
            mapper_options = pycolmap.IncrementalPipelineOptions()
            mapper_options.random_seed, mapper_options.num_threads = seed, colmap.num_threads
            models = pycolmap.incremental_mapping(database, image_dir, work, mapper_options)
    best = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()), default=None)
    new, old = sfm / "model.tmp", sfm / "model.old"
    for folder in (new, old):
        shutil.rmtree(folder, ignore_errors=True)
    if best is not None:
        new.mkdir()
        best.write(new)
    if (sfm / "model").exists():  # the old model goes only once the new one is written
        (sfm / "model").rename(old)
    if best is not None:
        new.rename(sfm / "model")
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(work, ignore_errors=True)
    summary = {**summarize(best, num_images), "models": len(models), "seconds": time.time() - start}
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    key.done()
    logger.info(
        "%s, seed %d: %d of %d images registered, %d points (%.1f s).",
        name,
        seed,
        summary["registered_images"],
        num_images,
        summary["points3D"],
        summary["seconds"],
    )
    return sfm


def load_ground_truth(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{image name: (R, t) world-to-camera} of a Strecha scene folder or a COLMAP model."""
    path = Path(path)
    if (path / "gt_dense_cameras").is_dir():
        return {v.name: (np.asarray(v.R), np.asarray(v.t)) for v in load_strecha_scene(path)}
    if not any((path / f"images.{ext}").exists() for ext in ("bin", "txt")):
        raise FileNotFoundError(f"--gt {path} is neither a Strecha scene (gt_dense_cameras/) nor a COLMAP model.")
    return model_poses(read_model(path))


def covisible_pairs(path: Path) -> set[tuple[str, str]] | None:
    """The pairs of image names (sorted) that share at least MIN_COVISIBLE_POINTS points of the
    ground-truth COLMAP model; None for a ground truth without points (Strecha cameras)."""
    path = Path(path)
    if (path / "gt_dense_cameras").is_dir():
        return None
    rec = read_model(path)
    shared = collections.Counter()
    for point in rec.points3D.values():
        names = sorted({rec.images[element.image_id].name for element in point.track.elements})
        shared.update(itertools.combinations(names, 2))
    return {pair for pair, n in shared.items() if n >= MIN_COVISIBLE_POINTS} if shared else None


def verified_pair_names(database: Path) -> set[tuple[str, str]]:
    """The pairs of image names (sorted) whose two-view geometry in `database` has inliers."""
    with reading(database) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pairs = colmap_db.verified_pairs(db)
    return {tuple(sorted((names[a], names[b]))) for a, b in pairs}


def model_poses(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{image name: (R, t) world-to-camera} of the registered images of a model."""
    out = {}
    for image in rec.images.values():
        if image.has_pose:
            pose = image.cam_from_world()
            out[image.name] = (pose.rotation.matrix(), np.asarray(pose.translation))
    return out


def direction_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two translation directions, with their signs (180 when one is zero)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 180.0
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0))))


def relative_pose_errors(gt: dict, estimated: dict) -> list[float]:
    """Per pair of ground-truth images, max(rotation, translation-direction) error of the
    relative pose in degrees; inf where either image is not in `estimated` (unregistered)."""
    errors = []
    for a, b in itertools.combinations(sorted(gt), 2):
        if a not in estimated or b not in estimated:
            errors.append(float("inf"))
            continue
        rel = []
        for poses in (gt, estimated):
            (Ra, ta), (Rb, tb) = poses[a], poses[b]
            R = Rb @ Ra.T
            rel.append((R, tb - R @ ta))
        (R_gt, t_gt), (R, t) = rel
        errors.append(max(rotation_angle_deg(R, R_gt), direction_angle_deg(t, t_gt)))
    return errors


def pose_accuracy(gt: dict, sfm: Path) -> dict:
    """AUC@3/5/10 of the relative pose errors of the model in `sfm` against `gt`."""
    model = sfm / "model"
    return pose_accuracy_of(gt, model_poses(read_model(model)) if model.exists() else {})


def pose_accuracy_of(gt: dict, estimated: dict) -> dict:
    """AUC@3/5/10 of the relative pose errors of `estimated` {name: (R, t)} against `gt`."""
    errors = relative_pose_errors(gt, estimated)
    missing = sorted(set(gt) - set(estimated))
    return {
        "auc": dict(zip((f"@{t}" for t in AUC_THRESHOLDS), pose_auc(errors, AUC_THRESHOLDS))),
        "pairs": len(errors),
        "unregistered_gt_images": missing,
    }


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def report_rows(report: dict) -> list[dict]:
    """One row per matcher: the numbers the table and the chart show, each the mean over the
    seeds' runs, and AUC@5 of each run."""
    rows = []
    for name, r in report["matchers"].items():
        runs = r["runs"]
        mapping = [run["mapping"] for run in runs]
        registered = sorted({m["registered_images"] for m in mapping})
        row = {
            "matcher": name,
            "registered": _mean([m["registered_images"] for m in mapping]),
            "registered_range": (registered[0], registered[-1]),
            "images": mapping[0]["images"],
            "points3D": _mean([m["points3D"] for m in mapping]),
            "track_length": _mean([m["mean_track_length"] for m in mapping]),
            "reprojection_error": _mean([m["mean_reprojection_error"] for m in mapping]),
            "verified_pairs": _mean([run["verification"]["verified_pairs"] for run in runs]),
            "verified_not_covisible": _mean([run.get("verified_not_covisible") for run in runs]),
            "inlier_matches": _mean([run["verification"]["inlier_matches"] for run in runs]),
            "matching_s": r["matching"].get("seconds"),
            "verification_s": _mean([run["verification"]["verification_seconds"] for run in runs]),
            "mapping_s": _mean([m["seconds"] for m in mapping]),
        }
        if all("accuracy" in run for run in runs):
            row["auc"] = {k: _mean([run["accuracy"]["auc"][k] for run in runs]) for k in runs[0]["accuracy"]["auc"]}
            row["auc5_runs"] = [run["accuracy"]["auc"]["@5"] for run in runs]
        rows.append(row)
    return rows


def format_table(report: dict) -> str:
    """The markdown table of a report (pipelines.render_tables renders it from report.json)."""

    def f(value, digits):
        return "-" if value is None else f"{value:.{digits}f}"

    rows = report_rows(report)
    with_gt = any("auc" in r for r in rows)
    several = len(report["seeds"]) > 1
    covisible = "covisible_pairs" in report
    head = ["matcher", "registered", "3D points", "track length", "reproj. error px", "verified pairs"]
    head += ["of them not co-visible in GT"] if covisible else []
    head += ["inlier matches", "matching s", "verification s", "mapping s"]
    head += (["AUC@3/5/10"] + (["AUC@5 per seed"] if several else [])) if with_gt else []
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        low, high = r["registered_range"]
        registered = f"{low}/{r['images']}" if low == high else f"{r['registered']:.1f}/{r['images']} ({low}-{high})"
        cells = [r["matcher"], registered, f(r["points3D"], 0), f(r["track_length"], 2)]
        cells += [f(r["reprojection_error"], 3), f(r["verified_pairs"], 0)]
        cells += [f(r["verified_not_covisible"], 0)] if covisible else []
        cells += [f(r["inlier_matches"], 0)]
        cells += [f(r["matching_s"], 1), f(r["verification_s"], 1), f(r["mapping_s"], 1)]
        if with_gt:
            cells.append("/".join(f"{v:.3f}" for v in r["auc"].values()) if "auc" in r else "-")
            if several:
                cells.append(" ".join(f"{v:.3f}" for v in r.get("auc5_runs", [])) or "-")
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    extraction, seeds = report["extraction"], report["seeds"]
    gt_pairs = (
        f"; the ground truth has {report['covisible_pairs']} co-visible pairs (>= {MIN_COVISIBLE_POINTS} shared points)"
        if covisible
        else ""
    )
    runs = f"the mean of {len(seeds)} runs (seeds {', '.join(map(str, seeds))} of COLMAP's verification and mapper)"
    lines.append("")
    lines.append(
        f"{report['images']} images, {report['pairs']} pairs ({report['pairs_file']}), {report['mapper']} mapping; "
        f"features: {extraction['keypoints']} keypoints in {extraction['seconds']:.1f} s; "
        f"{runs if several else f'seed {seeds[0]}'}{gt_pairs}."
    )
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path) -> None:
    """report.png: a bar chart per measurement, the matchers side by side (means over the
    seeds; the pose AUC@5 of each seed's run as dots)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report_rows(report)
    names = [r["matcher"] for r in rows]
    panels = [
        ("registered images", [r["registered"] for r in rows], None),
        ("3D points", [r["points3D"] for r in rows], None),
        ("mean track length", [r["track_length"] or 0 for r in rows], None),
        ("mean reprojection error (px)", [r["reprojection_error"] or 0 for r in rows], None),
        (
            "matching + verification + mapping (s)",
            [(r["matching_s"] or 0) + r["verification_s"] + r["mapping_s"] for r in rows],
            None,
        ),
    ]
    if any("auc" in r for r in rows):
        panels.append(
            ("pose AUC@5", [r.get("auc", {}).get("@5", 0) for r in rows], [r.get("auc5_runs", []) for r in rows])
        )
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4), squeeze=False)
    for ax, (title, values, runs) in zip(axes[0], panels):
        ax.bar(range(len(names)), values, color=[f"C{i}" for i in range(len(names))])
        for i, dots in enumerate(runs or []):
            ax.plot([i] * len(dots), dots, "k.", markersize=4)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(path, keep_extension=True) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run(options: ReconstructionOptions) -> dict:
    """The whole pipeline; returns the report (also report.json, report.md, report.png)."""
    options = _checked(options)
    options.export_dir.mkdir(parents=True, exist_ok=True)
    colmap = ColmapConf(options.export_dir, options.num_threads, options.verbose)
    database, features = extract(colmap, options.image_dir, options.feature_conf, options.camera_mode)
    pairs = select_pairs(options.num_retrieved, options.export_dir, database, features)
    num_images = len(image_names(database))
    report = {
        "kind": "reconstruction",
        "image_dir": str(options.image_dir),
        "images": num_images,
        "pairs": sum(1 for line in pairs.output.read_text().splitlines() if line.strip()),
        "pairs_file": pairs.output.name,
        "mapper": options.mapper,
        "seeds": list(options.seeds),
        "extraction": _timed_json(database.with_name("database.db.json")),
        "matchers": {},
    }
    gt = load_ground_truth(options.gt) if options.gt else None
    covisible = covisible_pairs(options.gt) if options.gt else None
    if covisible is not None:
        report["covisible_pairs"] = len(covisible)
    for name in options.matchers:
        retrieved = options.num_retrieved is not None
        matches = match(colmap, name, database, features, pairs, options.weights, options.device, retrieved)
        entry = {"matching": _timed_json(matches.output.with_name("matches.db.json")), "runs": []}
        for seed in options.seeds:
            verified = verify(colmap, name, matches, seed)
            sfm = map_matches(colmap, name, verified, num_images, seed, options.image_dir, options.mapper)
            result = {
                "seed": seed,
                "verification": _timed_json(verified.output.with_name("database.db.json")),
                "mapping": _timed_json(sfm / "summary.json"),
            }
            if gt is not None:
                result["accuracy"] = pose_accuracy(gt, sfm)
            if covisible is not None:  # verified pairs of ground-truth images that share too few points
                judged = {p for p in verified_pair_names(verified.output) if p[0] in gt and p[1] in gt}
                result["verified_not_covisible"] = len(judged - covisible)
            entry["runs"].append(result)
        report["matchers"][name] = entry
    if gt is not None:
        report["gt"] = str(options.gt)
    report["weights"] = {
        n: weights_record(matcher_conf(n, options.weights, None)["model"]["weights"])
        for n in options.matchers
        if runs_mgnet(n)
    }
    report["provenance"] = run_record(sorted({r["path"] for r in report["weights"].values() if r["path"] != "none"}))
    atomic_write_text(options.export_dir / "report.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(options.export_dir / "report.md", "# Reconstruction\n\n" + format_table(report))
    plot(report, options.export_dir / "report.png")
    logger.info("Report in %s:\n%s", options.export_dir / "report.md", format_table(report))
    return report


def _checked(options: ReconstructionOptions) -> ReconstructionOptions:
    """Options with paths as Path; a bad option is an error naming it."""
    image_dir = Path(options.image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image folder {image_dir} does not exist (--image_dir).")
    unknown = [m for m in options.matchers if m not in MATCHERS]
    if unknown:
        raise ValueError(f"Unknown matcher(s) {', '.join(unknown)} (--matchers): choose from {', '.join(MATCHERS)}.")
    if options.mapper not in MAPPERS:
        raise ValueError(f"--mapper must be one of {MAPPERS}, not {options.mapper!r}.")
    if options.mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise ValueError(f"pycolmap {pycolmap.__version__} has no global_mapping (--mapper global).")
    if options.camera_mode not in CAMERA_MODES:
        raise ValueError(f"--camera_mode must be one of {list(CAMERA_MODES)}, not {options.camera_mode!r}.")
    if options.gt is not None and not Path(options.gt).exists():
        raise FileNotFoundError(f"Ground truth {options.gt} does not exist (--gt).")
    seeds = list(options.seeds)
    if not seeds or len(set(seeds)) < len(seeds) or any(s < 0 for s in seeds):
        raise ValueError(f"--seeds must be distinct non-negative integers, not {seeds}.")
    return replace(options, image_dir=image_dir, export_dir=Path(options.export_dir), seeds=seeds)


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.reconstruction", __doc__)
    add = parser.add_argument
    add("--image_dir", type=Path, required=True, help="folder of the images (names relative to it)")
    add("--export_dir", type=Path, default=Path("outputs/reconstruction"), help="output folder")
    add(
        "--matchers",
        nargs="+",
        default=["mgnet", "NN-ratio", "AdaLAM", "colmap"],
        choices=MATCHERS,
        help="match_features confs and colmap (COLMAP's own matching) to compare",
    )
    add("--feature_conf", default="sift-4096", help="extraction conf (SIFT confs of mgnet_hloc.extract_features)")
    add("--camera_mode", default="auto", choices=list(CAMERA_MODES), help="COLMAP's cameras of the images")
    add("--num_retrieved", type=positive_int, help="match each image with its N most similar (default: all pairs)")
    add("--mapper", default="incremental", choices=MAPPERS, help="pycolmap incremental_mapping or global_mapping")
    add("--gt", type=Path, help="ground-truth poses: a COLMAP model or a Strecha scene folder (gt_dense_cameras/)")
    add("--weights", default="default", help="MGNet's weights: 'default', a checkpoint path or 'none' (untrained)")
    add("--device", help="MGNet's device (default: CUDA when available)")
    add("--num_threads", type=int, default=-1, help="COLMAP's threads (-1: all cores)")
    add(
        "--seeds",
        type=int,
        nargs="+",
        default=[0],
        help="random seeds of COLMAP's verification and mapper: one run each",
    )
    add("--verbose", action="store_true", help="COLMAP's own log")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.reconstruction` with these arguments."""
    args = parser().parse_args(argv)
    if args.feature_conf not in extract_features.confs:
        raise ValueError(
            f"Unknown --feature_conf {args.feature_conf!r}: choose from {', '.join(extract_features.confs)}."
        )
    run(
        ReconstructionOptions(
            image_dir=args.image_dir,
            export_dir=args.export_dir,
            matchers=args.matchers,
            feature_conf=extract_features.confs[args.feature_conf],
            camera_mode=args.camera_mode,
            num_retrieved=args.num_retrieved,
            mapper=args.mapper,
            gt=args.gt,
            weights=args.weights,
            device=args.device,
            num_threads=args.num_threads,
            seeds=args.seeds,
            verbose=args.verbose,
        )
    )


if __name__ == "__main__":
    sys.exit(cli())
