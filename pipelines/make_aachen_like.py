"""Turn images with known cameras into Aachen v1.0's layout, with query ground truth.

Some images are held out as day queries; each also gets a night version (darker, lower
contrast, colour cast, sensor noise) under its own file name. Written:
```
OUT/images_upright/db/NAME.jpg
OUT/images_upright/query/day/CAMERA/NAME.jpg
OUT/images_upright/query/night/CAMERA/NAME_night.jpg
OUT/3D-models/aachen_cvpr2018_db.nvm        database poses (no points)
OUT/3D-models/database_intrinsics.txt
OUT/queries/{day,night}_time_queries_with_intrinsics.txt
OUT/ground_truth.txt                        query poses in the results-file format
```
Read are the Strecha format (`--strecha SCENE`: `SCENE/images/*.jpg` + `SCENE/gt_dense_cameras/*.camera`) and a
COLMAP model with its image folder (`--model`, `--image_dir`: for example a scene reconstructed
by `mgnet_hloc.training.data.reconstruct`); `write_layout` takes any images with cameras and poses.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from mgnet_hloc import logger
from mgnet_hloc.training import night
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.extract_features import write_image

from .models import add_posed_image, atomic_write_text, format_intrinsics, read_model, write_intrinsics, write_nvm
from .results import write_poses

NVM_NAME = "aachen_cvpr2018_db.nvm"
GT_NAME = "ground_truth.txt"
QUERY_LISTS = {
    "day": "queries/day_time_queries_with_intrinsics.txt",
    "night": "queries/night_time_queries_with_intrinsics.txt",
}

confs = {
    # Night: mgnet_hloc.training.night's "aachen-like" (dark, sodium-light cast, sensor noise), JPEG
    # quality 80. SIFT keeps about a third of its day keypoints on the demo scene and on
    # fountain-P11. Also any other conf of mgnet_hloc.training.night (--night_conf).
    "night": night.confs["aachen-like"],
}


@dataclass
class View:
    """One image with its calibration and world-to-camera pose."""

    name: str  # file name (no folder)
    image: np.ndarray  # (H, W, 3) uint8 RGB
    camera: pycolmap.Camera
    cam_from_world: pycolmap.Rigid3d


def read_strecha(scene_dir: Path, max_size: int | None = None) -> list[View]:
    """Strecha scene -> views (images optionally downscaled so the longer side <= max_size).

    The .camera files hold K for 3072x2048, R camera-to-world and the camera center;
    K is scaled to the image's actual size.
    """
    scene_dir = Path(scene_dir)
    paths = sorted((scene_dir / "images").glob("*.jpg"))
    if not paths:
        raise FileNotFoundError(f"no images in {scene_dir / 'images'}")
    views = []
    for path in paths:
        cam_path = scene_dir / "gt_dense_cameras" / (path.name + ".camera")
        if not cam_path.exists():
            raise FileNotFoundError(f"no camera file {cam_path} for {path}")
        try:
            values = np.array(cam_path.read_text().split(), np.float64)
            K, R_cw, center, (w0, h0) = (
                values[:9].reshape(3, 3),
                values[12:21].reshape(3, 3),
                values[21:24],
                values[24:26],
            )
        except ValueError:
            raise ValueError(f"{cam_path}: expected K (9), distortion (3), R (9), center (3), size (2)") from None
        image = read_image(path, max_size)
        h, w = image.shape[:2]
        sx, sy = w / w0, h / h0
        camera = pycolmap.Camera(
            model="PINHOLE",
            width=w,
            height=h,
            params=[K[0, 0] * sx, K[1, 1] * sy, K[0, 2] * sx, K[1, 2] * sy],
        )
        rotation = pycolmap.Rotation3d(R_cw.T)
        pose = pycolmap.Rigid3d(rotation, -R_cw.T @ center)
        views.append(View(path.name, image, camera, pose))
    return views


def read_image(path: Path, max_size: int | None) -> np.ndarray:
    """RGB uint8 image, downscaled (area) so that its longer side is at most `max_size`."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if max_size and max(image.shape[:2]) > max_size:
        scale = max_size / max(image.shape[:2])
        size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image


def read_colmap(
    model_dir: Path, image_dir: Path, max_size: int | None = None, metres_per_unit: float = 1.0
) -> list[View]:
    """Registered images of a COLMAP model -> views sorted by name, each with its own camera
    (rescaled to the image's actual size) and pose, the world scaled by `metres_per_unit`
    (structure from motion leaves the scale open; the localization thresholds are metres);
    names get the extension .jpg as the layout's images are JPEG."""
    if not metres_per_unit > 0:
        raise ValueError(f"metres_per_unit must be positive, got {metres_per_unit}")
    reconstruction = read_model(model_dir)
    images = sorted(reconstruction.images.values(), key=lambda im: im.name)
    views = []
    for im in images:
        if not im.has_pose:
            continue
        image = read_image(Path(image_dir) / im.name, max_size)
        source = reconstruction.cameras[im.camera_id]
        camera = pycolmap.Camera(model=source.model, width=source.width, height=source.height, params=source.params)
        if (camera.width, camera.height) != (image.shape[1], image.shape[0]):
            if max_size is None:
                raise ValueError(
                    f"{Path(image_dir) / im.name} is {image.shape[1]}x{image.shape[0]} pixels, its camera in "
                    f"{model_dir} {camera.width}x{camera.height}: not the model's image"
                )
            camera.rescale(image.shape[1], image.shape[0])
        name = Path(im.name).with_suffix(".jpg").name
        pose = im.cam_from_world()
        views.append(View(name, image, camera, pycolmap.Rigid3d(pose.rotation, pose.translation * metres_per_unit)))
    if len({v.name for v in views}) != len(views):
        raise ValueError(f"{model_dir}: image names that differ only by folder or extension")
    return views


def spread_queries(num_views: int, num_queries: int) -> list[int]:
    """Indices of `num_queries` held-out views spread over the sequence, never its ends
    (so each query has database neighbours on both sides)."""
    if not 0 < num_queries <= num_views - 2:
        raise ValueError(f"cannot hold out {num_queries} of {num_views} images as queries")
    return sorted({int(round(i)) for i in np.linspace(1, num_views - 2, num_queries)})


def write_layout(
    views: list[View],
    query_indices: list[int],
    output_dir: Path,
    camera_name: str = "cam",
    night_conf: dict | None = None,
    seed: int = 0,
    night_views: list[View] | None = None,
    night_versions: int = 1,
) -> Path:
    """Write the Aachen-like layout of `views`, the ones at `query_indices` as queries.

    Night queries are night renderings (mgnet_hloc.training.night) of the day queries
    (`night_versions` of each at the levels of night.versions, named NAME_night{k}.jpg; one:
    NAME_night.jpg at the conf's level), or `night_views` when given (images already in
    night condition, e.g. rendered from other viewpoints).
    """
    output_dir = Path(output_dir)
    night_conf = night_conf or confs["night"]
    rng = np.random.default_rng(seed)
    images = output_dir / "images_upright"
    db = pycolmap.Reconstruction()
    queries = [views[i] for i in query_indices]
    for i, view in enumerate(views):
        if i in query_indices:
            continue
        write_image(images / "db" / view.name, view.image)
        add_posed_image(db, f"db/{view.name}", view.camera, view.cam_from_world)
    if db.num_images() < 2:
        raise ValueError("need at least two database images")
    if night_views is None:
        levels = night.versions(night_conf, night_versions)
        suffixes = ["_night"] if night_versions == 1 else [f"_night{k}" for k in range(night_versions)]
        night_views = [
            View(Path(q.name).stem + suffix + ".jpg", night.render(q.image, conf, rng), q.camera, q.cam_from_world)
            for q in queries
            for suffix, conf in zip(suffixes, levels)
        ]
    gt = {}
    for condition, cond_views in (("day", queries), ("night", night_views)):
        cameras = {}
        for view in cond_views:
            name = f"query/{condition}/{camera_name}/{view.name}"
            quality = night_conf.get("jpeg_quality", night.JPEG_QUALITY) if condition == "night" else 92
            write_image(images / name, view.image, quality)
            cameras[name] = view.camera
            gt[name] = view.cam_from_world
        atomic_write_text(output_dir / QUERY_LISTS[condition], format_intrinsics(cameras))
    write_nvm(db, output_dir / "3D-models" / NVM_NAME)
    write_intrinsics(db, output_dir / "3D-models" / "database_intrinsics.txt")
    write_poses(gt, output_dir / GT_NAME)
    logger.info(
        "Wrote %s: %d database images, %d day and %d night queries.",
        output_dir,
        db.num_images(),
        len(queries),
        len(night_views),
    )
    return output_dir


def main(
    scene_dir: Path | None,
    output_dir: Path,
    num_queries: int = 3,
    max_size: int | None = None,
    seed: int = 0,
    model: Path | None = None,
    image_dir: Path | None = None,
    metres_per_unit: float = 1.0,
    night_conf: str = "aachen-like",
    night_level: float | None = None,
    night_versions: int = 1,
) -> Path:
    """A Strecha scene (`scene_dir`) or a COLMAP model (`model` + `image_dir`) -> Aachen-like
    layout with `num_queries` day queries and `night_versions` night versions of each, at the
    mgnet_hloc.training.night's conf `night_conf`, its level of light (night.LEVEL_KEYS: the exposure
    gain, the phone's photons) set to `night_level` where given (smaller: darker)."""
    if (scene_dir is None) == (model is None):
        raise ValueError("give either scene_dir (Strecha) or model (COLMAP, with image_dir)")
    if model is not None:
        if image_dir is None:
            raise ValueError(f"model {model}: image_dir, the folder of its images, is needed")
        camera_name = Path(image_dir).resolve().parent.name
        views = read_colmap(model, image_dir, max_size, metres_per_unit)
    else:
        views, camera_name = read_strecha(scene_dir, max_size), Path(scene_dir).name
    conf = dict(night.named_conf(night_conf))
    if night_level is not None:
        conf[night.LEVEL_KEYS[conf["model"]]] = night_level
    return write_layout(
        views,
        spread_queries(len(views), num_queries),
        output_dir,
        camera_name=camera_name,
        night_conf=conf,
        seed=seed,
        night_versions=night_versions,
    )


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.make_aachen_like", __doc__)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--strecha", type=Path, help="Strecha scene folder")
    source.add_argument("--model", type=Path, help="COLMAP model folder (with --image_dir)")
    parser.add_argument("--image_dir", type=Path, help="the images of --model")
    parser.add_argument(
        "--metres_per_unit", type=float, default=1.0, help="scale of the --model's world (SfM leaves it open)"
    )
    parser.add_argument("--export_dir", type=Path, required=True, help="the dataset folder to write (Aachen layout)")
    parser.add_argument("--num_queries", type=int, default=3, help="day queries taken from the posed images")
    parser.add_argument("--max_size", type=int, help="downscale images to this longer side (default: as they are)")
    parser.add_argument(
        "--night_conf",
        default="aachen-like",
        choices=list(night.confs),
        help="the night model (mgnet_hloc.training.night)",
    )
    parser.add_argument(
        "--night_level", type=float, help="the night's level of light: exposure gain or photons (default: the conf's)"
    )
    parser.add_argument("--night_versions", type=int, default=1, help="night versions of each day query")
    parser.add_argument("--seed", type=int, default=0, help="seed of the query choice and the night noise")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.make_aachen_like` with these arguments."""
    args = vars(parser().parse_args(argv))
    main(args.pop("strecha"), args.pop("export_dir"), **args)


if __name__ == "__main__":
    sys.exit(cli())
