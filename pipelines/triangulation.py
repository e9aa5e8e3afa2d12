"""Triangulate a reference model from known poses, our features and our matches.

The posed images of the reference model (points dropped) go into a COLMAP database with
their keypoints (HLoc's convention + 0.5 = COLMAP's) and the matches of the pairs.
Geometric verification ("poses", the default) keeps the matches within `max_error` px of
the epipolar lines given by the known poses and writes them as CALIBRATED two-view
geometries (pycolmap 4.2.1 skips geometries of UNDEFINED configuration and would
triangulate nothing); "estimate" runs pycolmap.verify_matches instead (RANSAC on E / F / H,
seeded: the same matches always get the same geometries). Then pycolmap.triangulate_points,
and a summary.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from mgnet_hloc import logger
from mgnet_hloc.colmap_db import colmap_logging, verified_counts
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.geometry import epipolar_line_distances, essential_from_pose
from mgnet_hloc.io import MissingItemError, open_h5, read_features, read_matches
from mgnet_hloc.pairs import parse_pairs, unique_pairs

from .models import atomic_write_text, read_model

confs = {
    "poses": {"verification": "poses", "max_error": 4.0, "min_match_score": None},
    "estimate": {
        "verification": "estimate",
        "min_match_score": None,
        "options": {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1, "random_seed": 0}},
    },
}


def posed_copy(reference: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """Cameras, rigs, frames and posed images of `reference`, without any 2D / 3D point."""
    rec = pycolmap.Reconstruction()
    for camera in reference.cameras.values():
        rec.add_camera_with_trivial_rig(camera)
    for image in reference.images.values():
        if not image.has_pose:
            continue
        copy = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id)
        rec.add_image_with_trivial_frame(copy, image.cam_from_world())
    return rec


def create_database(rec: pycolmap.Reconstruction, path: Path) -> None:
    """A fresh COLMAP database holding the cameras, rigs, frames and images of `rec`."""
    path.unlink(missing_ok=True)
    with pycolmap.Database.open(path) as db:
        for camera in rec.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in rec.images.values():
            db.write_image(image, use_image_id=True)


def epipolar_inliers(
    rec: pycolmap.Reconstruction, id0: int, id1: int, kp0: np.ndarray, kp1: np.ndarray, max_error: float
) -> tuple[np.ndarray, np.ndarray, pycolmap.Rigid3d]:
    """Mask of matches (kp0[i] <-> kp1[i], COLMAP pixels) within `max_error` px of both
    epipolar lines of the known relative pose; also E and cam1_from_cam0."""
    im0, im1 = rec.images[id0], rec.images[id1]
    cam0, cam1 = rec.cameras[im0.camera_id], rec.cameras[im1.camera_id]
    rel = im1.cam_from_world() * im0.cam_from_world().inverse()
    E = essential_from_pose(rel.rotation.matrix(), rel.translation)
    d0, d1 = epipolar_line_distances(cam0.cam_from_img(kp0), cam1.cam_from_img(kp1), E)
    ok = (d0 <= cam0.cam_from_img_threshold(max_error)) & (d1 <= cam1.cam_from_img_threshold(max_error))
    return ok, E, rel


def import_into_database(
    rec: pycolmap.Reconstruction,
    database: Path,
    pairs: list[tuple[str, str]],
    features: Path,
    matches: Path,
    conf: dict,
) -> dict:
    """Keypoints, matches and (for "poses") verified two-view geometries; returns stats."""
    ids = {im.name: im.image_id for im in rec.images.values()}
    stats = {"pairs": 0, "matches": 0, "verified_matches": 0, "missing_pairs": 0}
    missing = []
    with (
        pycolmap.Database.open(database) as db,
        open_h5(features) as ffd,
        open_h5(matches) as mfd,
        pycolmap.DatabaseTransaction(db),
    ):  # one SQLite transaction, not one per write
        keypoints = {}
        for name, image_id in tqdm(sorted(ids.items()), desc="keypoints"):
            kp = read_features(ffd, name)["keypoints"].astype(np.float64) + 0.5
            keypoints[image_id] = kp
            db.write_keypoints(image_id, kp.astype(np.float32))
        for name0, name1 in tqdm(pairs, desc="matches"):
            for name in (name0, name1):
                if name not in ids:
                    raise ValueError(f"pair ({name0}, {name1}): {name} is not a posed image of the reference model")
            id0, id1 = ids[name0], ids[name1]
            try:
                m, scores = read_matches(mfd, name0, name1)
            except MissingItemError:  # e.g. skipped by match_features for bad input
                missing.append((name0, name1))
                continue
            if conf.get("min_match_score") is not None:
                m = m[scores > conf["min_match_score"]]
            db.write_matches(id0, id1, m.astype(np.uint32))
            stats["pairs"] += 1
            stats["matches"] += len(m)
            if conf["verification"] != "poses":
                continue
            ok, E, rel = epipolar_inliers(
                rec, id0, id1, keypoints[id0][m[:, 0]], keypoints[id1][m[:, 1]], conf["max_error"]
            )
            geometry = pycolmap.TwoViewGeometry(
                config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                inlier_matches=m[ok].astype(np.uint32),
                E=E,
                cam2_from_cam1=rel,
            )
            db.write_two_view_geometry(id0, id1, geometry)
            stats["verified_matches"] += int(ok.sum())
    if missing and not stats["pairs"]:
        raise ValueError(f"None of the {len(missing)} pairs is in {matches}: was it matched with another pairs file?")
    if missing:
        stats["missing_pairs"] = len(missing)
        logger.warning(f"{len(missing)} pair(s) are not in {matches} (e.g. {missing[0]}) and are left out.")
    return stats


def summarize(rec: pycolmap.Reconstruction) -> dict:
    """Points, observations, mean track length, reprojection error, images without points."""
    without = sorted(im.name for im in rec.images.values() if im.has_pose and im.num_points3D == 0)
    return {
        "num_images": rec.num_reg_images(),
        "num_points3D": rec.num_points3D(),
        "num_observations": rec.compute_num_observations(),
        "mean_track_length": rec.compute_mean_track_length(),
        "mean_reprojection_error": rec.compute_mean_reprojection_error(),
        "images_without_points": without,
    }


def main(
    sfm_dir: Path,
    reference: Path | pycolmap.Reconstruction,
    image_dir: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    conf: dict = confs["poses"],
    overwrite: bool = False,
    verbose: bool = False,
) -> pycolmap.Reconstruction:
    """Triangulate into `sfm_dir` (model files, database.db, summary.json); a finished
    model there is loaded instead of recomputed unless overwrite."""
    sfm_dir = Path(sfm_dir)
    summary_path = sfm_dir / "summary.json"
    if summary_path.exists() and not overwrite:
        logger.info("Triangulated model in %s exists, loaded.", sfm_dir)
        return read_model(sfm_dir / "model")
    for path in (image_dir, pairs, features, matches):
        if not Path(path).exists():
            raise FileNotFoundError(f"{path} does not exist")
    reference = reference if isinstance(reference, pycolmap.Reconstruction) else read_model(reference)
    rec = posed_copy(reference)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    create_database(rec, database)
    pair_list = unique_pairs(parse_pairs(pairs))
    stats = import_into_database(rec, database, pair_list, features, matches, conf)
    if conf["verification"] == "estimate":
        with colmap_logging(verbose):
            pycolmap.verify_matches(database, pairs, options=pycolmap.TwoViewGeometryOptions(conf.get("options", {})))
    elif conf["verification"] != "poses":
        raise ValueError(f"unknown verification {conf['verification']!r}")
    with pycolmap.Database.open(database) as db:
        verified = verified_counts(db)
    stats["verified_pairs"], stats["verified_matches"] = verified["verified_pairs"], verified["inlier_matches"]
    tmp = sfm_dir / "model.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    logger.info("Triangulating %d pairs (%d verified matches)...", stats["pairs"], stats["verified_matches"])
    with colmap_logging(verbose):
        triangulated = pycolmap.triangulate_points(rec, database, image_dir, tmp)
    triangulated.write(tmp)
    shutil.rmtree(sfm_dir / "model", ignore_errors=True)
    tmp.rename(sfm_dir / "model")
    summary = {**stats, **summarize(triangulated)}
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    logger.info(
        "Triangulated %d points (mean track length %.2f, reprojection error %.2f px) in %d "
        "images; %d images without points.",
        summary["num_points3D"],
        summary["mean_track_length"],
        summary["mean_reprojection_error"],
        summary["num_images"],
        len(summary["images_without_points"]),
    )
    return triangulated


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.triangulation", __doc__)
    parser.add_argument("--sfm_dir", type=Path, required=True, help="output folder of the triangulated model")
    parser.add_argument("--reference", type=Path, required=True, help="COLMAP model with the known poses")
    parser.add_argument("--image_dir", type=Path, required=True, help="the folder the image names start at")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file of the matches")
    parser.add_argument("--features", type=Path, required=True, help="features file (HLoc layout)")
    parser.add_argument("--matches", type=Path, required=True, help="matches file (HLoc layout)")
    parser.add_argument(
        "--conf", default="poses", choices=list(confs), help="two-view verification (poses: epipolar, known poses)"
    )
    parser.add_argument("--overwrite", action="store_true", help="triangulate again over an existing --sfm_dir")
    parser.add_argument("--verbose", action="store_true", help="COLMAP's own log")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.triangulation` with these arguments."""
    args = parser().parse_args(argv)
    main(
        args.sfm_dir,
        args.reference,
        args.image_dir,
        args.pairs,
        args.features,
        args.matches,
        confs[args.conf],
        args.overwrite,
        args.verbose,
    )


if __name__ == "__main__":
    sys.exit(cli())
