"""Pseudo ground truth for a folder of unposed photos of one scene: a pycolmap reconstruction.

SIFT with the options of an mgnet_hloc extraction conf (pycolmap's detector, as in
mgnet_hloc.extract_features; one camera per image size and EXIF), exhaustive or sequential
matching with COLMAP's geometric verification, incremental mapping; the largest model is
kept. A model that registers too few images or points, or whose mean reprojection error is
too large, is refused: the poses of a weak model would label correspondences wrongly.

  python -m mgnet_hloc.training.data.reconstruct --image_dir photos/ --export_dir recon/
  python -m mgnet_hloc.training.data.build --photos photos/ --output train.h5   # the same, then pairs

The model goes to EXPORT_DIR/sparse (binary COLMAP files), a summary to
EXPORT_DIR/summary.json; an existing EXPORT_DIR/sparse is reused.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pycolmap

from ... import extract_features, logger
from ...cli import entry_point, make_parser

confs = {
    "default": {
        "features": "sift-4096",
        "matching": "exhaustive",  # or "sequential" (video-like collections)
        "overlap": 10,  # sequential: neighbours matched on each side
        "min_registered_ratio": 0.6,  # of the images in the folder
        "min_registered": 3,
        "min_points": 200,
        "max_reprojection_error": 1.5,  # px, mean over all observations
        # small collections: COLMAP's initialization needs less parallax and fewer inliers
        "init_min_tri_angle": 4.0,  # deg (COLMAP: 16)
        "init_min_num_inliers": 50,  # (COLMAP: 100)
        "abs_pose_min_num_inliers": 20,  # (COLMAP: 30)
        "seed": 0,
    },
}


class WeakReconstructionError(ValueError):
    """A reconstruction too weak to serve as ground truth (the message says why)."""


def summarize(rec: pycolmap.Reconstruction, num_images: int) -> dict:
    return {
        "images": num_images,
        "registered": rec.num_reg_images(),
        "points": rec.num_points3D(),
        "observations": int(sum(p.track.length() for p in rec.points3D.values())),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
    }


def check_model(summary: dict, conf: dict, image_dir: Path) -> None:
    """Raise WeakReconstructionError naming the folder when the model is too weak."""
    wanted = max(conf["min_registered"], int(np.ceil(conf["min_registered_ratio"] * summary["images"])))
    problems = []
    if summary["registered"] < wanted:
        problems.append(f"{summary['registered']} of {summary['images']} images registered (at least {wanted} needed)")
    if summary["points"] < conf["min_points"]:
        problems.append(f"{summary['points']} points (at least {conf['min_points']} needed)")
    if not summary["mean_reprojection_error_px"] <= conf["max_reprojection_error"]:
        problems.append(
            f"mean reprojection error {summary['mean_reprojection_error_px']:.2f} px "
            f"(at most {conf['max_reprojection_error']} px allowed)"
        )
    if problems:
        raise WeakReconstructionError(
            f"Reconstruction of {image_dir} is too weak for ground truth: " + "; ".join(problems) + "."
        )


def main(image_dir: Path, output: Path, conf: dict | None = None) -> Path:
    """Reconstruct image_dir into output/sparse (reused when present); returns that path."""
    conf = {**confs["default"], **(conf or {})}
    image_dir, output = Path(image_dir), Path(output)
    names = extract_features.list_images(image_dir)
    sparse = output / "sparse"
    if (sparse / "images.bin").exists():
        rec = pycolmap.Reconstruction(str(sparse))
    else:
        output.mkdir(parents=True, exist_ok=True)
        database = output / "database.db"
        database.unlink(missing_ok=True)
        model_conf = extract_features.confs[conf["features"]]["model"]
        sift = dict(model_conf.get("options", {}))
        sift["max_num_features"] = int(model_conf.get("max_keypoints", 8192))
        extraction = pycolmap.FeatureExtractionOptions(sift=pycolmap.SiftExtractionOptions(sift))
        extraction.num_threads = 2
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.AUTO,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        if conf["matching"] == "exhaustive":
            pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
        elif conf["matching"] == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = conf["overlap"]
            pycolmap.match_sequential(database, pairing_options=pairing, device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"matching must be 'exhaustive' or 'sequential', not {conf['matching']!r}")
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = conf["seed"]
        options.num_threads = 1  # with the seed: the same model on every run
        options.min_model_size = conf["min_registered"]
        options.mapper.init_min_tri_angle = conf["init_min_tri_angle"]
        options.mapper.init_min_num_inliers = conf["init_min_num_inliers"]
        options.mapper.abs_pose_min_num_inliers = conf["abs_pose_min_num_inliers"]
        models = pycolmap.incremental_mapping(database, image_dir, output / "models", options)
        if not models:
            raise WeakReconstructionError(f"Reconstruction of {image_dir}: pycolmap registered no model.")
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        sparse.mkdir(parents=True, exist_ok=True)
        rec.write(str(sparse))
    summary = summarize(rec, len(names))
    (output / "summary.json").write_text(json.dumps(summary, indent=1))
    logger.info(
        f"Reconstruction of {image_dir}: {summary['registered']}/{summary['images']} images, "
        f"{summary['points']} points, mean reprojection error {summary['mean_reprojection_error_px']:.2f} px."
    )
    check_model(summary, conf, image_dir)
    return sparse


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.training.data.reconstruct", __doc__)
    parser.add_argument("--image_dir", type=Path, required=True, help="the folder of unposed photos")
    parser.add_argument("--export_dir", type=Path, required=True, help="output folder (sparse/, summary.json)")
    parser.add_argument(
        "--matching", choices=("exhaustive", "sequential"), default="exhaustive", help="which image pairs to match"
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.training.data.reconstruct` with these arguments."""
    args = parser().parse_args(argv)
    main(args.image_dir, args.export_dir, {"matching": args.matching})


if __name__ == "__main__":
    sys.exit(cli())
