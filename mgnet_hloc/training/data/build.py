"""Build training correspondences in OANet's HDF5 layout from posed image collections.

For every pair of views with a relative rotation of at most `max_rotation_deg`: SIFT
(mgnet_hloc.extract_features), the nearest neighbour in image 1 of every keypoint of
image 0 (OANet's convention) with its Lowe ratio and mutual-NN flag, normalized
coordinates, the matched keypoints' SIFT scales and orientations (the side inputs
log_scale_ratio and orientation_difference, mgnet_hloc.side_information) and the squared
symmetric epipolar distance under the ground-truth pose.
Read the result with mgnet_hloc.training.data.oanet.OANetDataset (conf "mutual" gives the
mutual nearest neighbours that mgnet_hloc's matcher feeds MGNet).

  python -m mgnet_hloc.training.data.build --strecha Herz-Jesus-P25 Herz-Jesus-P8 entry-P10 \\
      --strecha_dir data/strecha --output train.h5
  python -m mgnet_hloc.training.data.build --colmap MODEL_DIR IMAGE_DIR --output mine.h5

With --negatives N the output holds instead N sets of two images of two different sources,
drawn with the conf's seed: pairs without overlap, whose correspondences are all outliers
(what retrieval and exhaustive matching also hand a matcher).

Features are cached in --cache_dir (default: next to the output) and pairs already in
the output are skipped, so an interrupted build resumes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pprint
import sys
import zlib
from contextlib import ExitStack, nullcontext
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ... import logger
from ... import extract_features
from ...cli import entry_point, make_parser
from ...geometry import essential_from_pose, relative_pose, symmetric_epipolar_distance_np
from ...io import H5Appender, features_for_writing, open_h5, read_features
from ...nearest_neighbor import nearest_neighbors_with_side_information
from ...side_information import KEYPOINT_FEATURES
from . import INLIER_THRESHOLD, PAD_EPIPOLAR_DISTANCE
from . import reconstruct
from .augment import augment_image, invert_affine, map_points, map_scales_and_orientations
from .oanet import OANetDataset, OANetWriter
from .scenes import STRECHA_SPLIT, View, load_colmap_scene, load_strecha_scene, select_pairs, without_views

confs = {
    "sift-nn": {
        "features": "sift-4096",
        "max_rotation_deg": 60.0,
        "min_covisible": 20,  # COLMAP models only: shared 3D points of a pair
        "both_directions": True,  # (i, j) and (j, i): different nearest-neighbour sets
        # Extra correspondence sets per pair, each from SIFT re-extracted on randomly
        # transformed images (mgnet_hloc.training.data.augment; options in "augmentation").
        "augmentations": 0,
        "augmentation": {},
        "augmented_views": "both",  # "first": only image 0 of a set (a query against a database image)
        "originals": True,  # also the sets of the original images (False: only the augmented ones)
        "min_inliers": 0,  # skip sets with fewer GT inliers among the mutual NN matches
        # > 0: build only this many sets of two images of two different sources (build_negatives)
        "negatives": 0,
        "seed": 0,
    },
}
# Content of the augmented feature caches: 3 = nights rendered by mgnet_hloc.training.night (2: the
# darkening before it; 1: keypoints only, the unmarked "-augmented.h5" files).
AUGMENTED_FEATURES = 3
confs["sift-nn-aug"] = {**confs["sift-nn"], "augmentations": 3, "min_inliers": 15}
# Day-night sets: image 0 of each pair rendered as a night phone shot (mgnet_hloc.training.night
# "phone"), unmoved, against image 1 as it is; no day sets.
confs["sift-nn-night"] = {
    **confs["sift-nn"],
    "augmentations": 1,
    "augmented_views": "first",
    "originals": False,
    "augmentation": {
        "max_rotation_deg": 0.0,
        "scale": (1.0, 1.0),
        "blur_probability": 0.0,
        "night_probability": 1.0,
        "night": "phone",
    },
    "seed": 1,
}


def extraction_conf(conf: dict) -> dict:
    """The SIFT settings of a build conf: conf["features"] is a name in
    mgnet_hloc.extract_features.confs or such a conf itself."""
    features = conf["features"]
    return features if isinstance(features, dict) else extract_features.confs[features]


def pair_correspondences(view0: View, view1: View, feats0: dict, feats1: dict) -> dict:
    """OANet-style correspondences of a pair: every keypoint of image 0 with its nearest
    neighbour in image 1, but those whose normalized coordinates are not finite (where a
    camera model's undistortion fails, far out in the image); with ratios, mutual flags
    (among all keypoints), GT distances, relative pose, the
    matched keypoints in pixels ("pixels" (N, 4)) and, where both features have them, their
    scales and orientations ("scales", "oris" (N, 2): image 0's, image 1's)."""
    desc0 = np.asarray(feats0["descriptors"], np.float32)
    desc1 = np.asarray(feats1["descriptors"], np.float32)
    kpts0 = np.asarray(feats0["keypoints"], np.float64)
    kpts1 = np.asarray(feats1["keypoints"], np.float64)
    for view, feats in ((view0, feats0), (view1, feats1)):
        if tuple(np.asarray(feats["image_size"]).tolist()) != tuple(view.size):
            raise ValueError(
                f"Image {view.name}: features are for size {tuple(feats['image_size'])}, the camera for {view.size}"
            )
    nn, ratios, is_mutual = (
        v.numpy() for v in nearest_neighbors_with_side_information(torch.from_numpy(desc0), torch.from_numpy(desc1))
    )
    matches = np.stack([np.arange(len(nn)), nn], 1)
    R, t = relative_pose(view0.R, view0.t, view1.R, view1.t)
    x0 = view0.normalized(kpts0[matches[:, 0]])
    x1 = view1.normalized(kpts1[matches[:, 1]])
    finite = np.isfinite(x0).all(1) & np.isfinite(x1).all(1)
    if not finite.all():
        matches, x0, x1, ratios, is_mutual = (v[finite] for v in (matches, x0, x1, ratios, is_mutual))
    corr = np.concatenate([x0, x1], 1).astype(np.float32)
    dist = symmetric_epipolar_distance_np(corr[:, :2], corr[:, 2:], essential_from_pose(R, t))
    item = {
        "correspondences": corr,
        "epipolar_distance": dist.astype(np.float32),
        "R": R,
        "t": t,
        "K0": view0.K,
        "K1": view1.K,
        "ratios": ratios,
        "mutuals": is_mutual.astype(np.float32),
        "size0": view0.size,
        "size1": view1.size,
        "pixels": np.concatenate([kpts0[matches[:, 0]], kpts1[matches[:, 1]]], 1).astype(np.float32),
    }
    for key in KEYPOINT_FEATURES:
        if key in feats0 and key in feats1:
            values0 = np.asarray(feats0[key], np.float32).reshape(-1)[matches[:, 0]]
            item[key] = np.stack([values0, np.asarray(feats1[key], np.float32).reshape(-1)[matches[:, 1]]], 1)
    return item


def augmented_features(view: View, image_dir: Path, index: int, conf: dict) -> dict:
    """SIFT of augmentation `index` (>= 1) of a view's image, keypoints, scales and
    orientations mapped back to the original image's pixels by the inverse of the
    augmentation's similarity; the transform is seeded by (seed, index, image name)."""
    name = view.image_path.relative_to(image_dir).as_posix()
    rng = np.random.default_rng([conf["seed"], index, zlib.crc32(name.encode())])
    image = extract_features.read_image(view.image_path)
    augmented, A = augment_image(image, rng, conf["augmentation"])
    feats = extract_features.extract_sift(augmented, extraction_conf(conf))
    back = invert_affine(A)
    feats["keypoints"] = map_points(back, feats["keypoints"]).astype(np.float32)
    scales, oris = map_scales_and_orientations(back, feats["scales"], feats["oris"])
    feats["scales"], feats["oris"] = scales.astype(np.float32), oris.astype(np.float32)
    feats["image_size"] = np.array([image.shape[1], image.shape[0]])
    return feats


def _augmented_scene_features(
    views: list[View], image_dir: Path, path: Path, conf: dict, indices: Sequence[int]
) -> None:
    """Cache augmented features in `path` (features.h5 layout) under "<index>/<image name>";
    a killed run keeps what it wrote and resumes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with H5Appender(path, flush_items=16) as out:
        done = out.keys()
        todo = [
            (a, v)
            for a in indices
            for v in views
            if f"{a}/{v.image_path.relative_to(image_dir).as_posix()}" not in done
        ]
        for a, view in tqdm(todo, desc="augmented SIFT", disable=not todo):
            feats = augmented_features(view, image_dir, a, conf)
            out.add(f"{a}/{view.image_path.relative_to(image_dir).as_posix()}", *features_for_writing(feats))


def feature_cache_path(cache_dir: Path, scene_name: str, conf: dict) -> Path:
    """Cached features of a scene, named by the extraction conf's content, so that a
    changed conf never reuses stale features."""
    extraction = extraction_conf(conf)
    digest = hashlib.sha1(json.dumps(extraction, sort_keys=True).encode()).hexdigest()[:8]
    return Path(cache_dir) / f"{scene_name}-{conf['features']}-{digest}.h5"


def augmented_cache_path(feature_path: Path, conf: dict) -> Path:
    """Cached augmented features beside `feature_path`, named by what makes them (the
    augmentation conf and seed, and AUGMENTED_FEATURES, the version of their content)."""
    key = {"augmentation": conf["augmentation"], "seed": conf["seed"], "version": AUGMENTED_FEATURES}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]
    return feature_path.with_name(f"{feature_path.stem}-augmented-{digest}.h5")


def scene_features(image_dir: Path, names: Sequence[str], feature_path: Path, conf: dict) -> Path:
    """SIFT (conf["features"]) of the images `names` in image_dir, cached in feature_path
    (`feature_cache_path`; images already there are not extracted again)."""
    extract_features.main(extraction_conf(conf), image_dir, feature_path=feature_path, image_list=list(names))
    return feature_path


def pair_name(scene_name: str, view0: View, view1: View, augmentation: int) -> str:
    name = f"{scene_name}:{view0.name} {view1.name}"
    return name if augmentation == 0 else f"{name} aug{augmentation}"


def build_scene(
    writer: OANetWriter,
    scene_name: str,
    views: list[View],
    image_dir: Path,
    feature_path: Path,
    conf: dict,
    covisible: Optional[dict] = None,
    pairs: Optional[Sequence[tuple[int, int]]] = None,
    augmented_path: Optional[Path] = None,
) -> dict:
    """Write all pairs of one scene that are not in the writer yet, once from the original
    images and once per augmentation; returns a summary. `pairs` (view indices) replaces
    the pairs chosen by pose and covisibility; augmented features are cached in
    `augmented_path` (default: beside feature_path)."""
    if pairs is None:
        pairs = select_pairs(views, conf["max_rotation_deg"], covisible, conf["min_covisible"] if covisible else 0)
    pairs = list(pairs)
    if conf["both_directions"]:
        pairs = pairs + [(j, i) for i, j in pairs]
    first = 0 if conf["originals"] else 1
    sets = [(a, i, j) for a in range(first, conf["augmentations"] + 1) for i, j in pairs]
    todo = [(a, i, j) for a, i, j in sets if pair_name(scene_name, views[i], views[j], a) not in writer.names]
    summary = {
        "scene": scene_name,
        "images": len(views),
        "pairs": len(pairs),
        "sets": len(sets),
        "new": 0,
        "skipped": 0,
        "inlier_ratio": [],
        "mutual_inlier_ratio": [],
    }
    if not todo:
        return summary
    scene_features(image_dir, [v.image_path.relative_to(image_dir).as_posix() for v in views], feature_path, conf)
    augmented_path = augmented_path or augmented_cache_path(feature_path, conf)
    if conf["augmentations"]:
        _augmented_scene_features(views, image_dir, augmented_path, conf, range(1, conf["augmentations"] + 1))
    cache = {}
    with (
        open_h5(feature_path) as features,
        open_h5(augmented_path) if conf["augmentations"] else nullcontext() as augmented,
    ):
        for a, i, j in tqdm(todo, desc=scene_name):
            ai, aj = a, a if conf["augmented_views"] == "both" else 0
            for k, ak in ((i, ai), (j, aj)):
                if (ak, k) not in cache:
                    name = views[k].image_path.relative_to(image_dir).as_posix()
                    cache[(ak, k)] = read_features(features if ak == 0 else augmented, f"{ak}/{name}" if ak else name)
            item = pair_correspondences(views[i], views[j], cache[(ai, i)], cache[(aj, j)])
            inlier = item["epipolar_distance"] < INLIER_THRESHOLD
            mutual = item["mutuals"] > 0
            if int((inlier & mutual).sum()) < conf["min_inliers"]:
                summary["skipped"] += 1
                continue
            writer.write(pair_name(scene_name, views[i], views[j], a), **item)
            summary["new"] += 1
            summary["inlier_ratio"].append(float(inlier.mean()) if len(inlier) else 0.0)
            summary["mutual_inlier_ratio"].append(float(inlier[mutual].mean()) if mutual.any() else 0.0)
    return summary


def build_negatives(writer: OANetWriter, scenes: Sequence[tuple[str, list[View], Path, Path]], conf: dict) -> dict:
    """conf["negatives"] sets of image 0 from one of `scenes` (name, views, image folder,
    feature cache) and image 1 from another, drawn with conf["seed"] (the same draws on a
    rerun, which adds only the missing sets). The images show different things: every
    correspondence is an outlier (epipolar distance PAD_EPIPOLAR_DISTANCE, far above
    INLIER_THRESHOLD), so the classification loss sees only outliers and the geometric loss,
    which averages over inliers, nothing; the sets' R, t relate two unrelated world frames."""
    if len(scenes) < 2:
        raise ValueError(f"Negative sets need two sources at least, not {len(scenes)}.")
    rng = np.random.default_rng(conf["seed"])
    count = conf["negatives"]
    summary = {"scene": "negatives", "images": sum(len(s[1]) for s in scenes), "pairs": count, "sets": count}
    summary.update(new=0, skipped=0, inlier_ratio=[], mutual_inlier_ratio=[])
    with ExitStack() as stack:
        features = [stack.enter_context(open_h5(s[3])) for s in scenes]
        for k in tqdm(range(count), desc="negatives"):
            a, b = rng.choice(len(scenes), 2, replace=False)
            (name_a, views_a, dir_a, _), (name_b, views_b, dir_b, _) = scenes[a], scenes[b]
            view_a, view_b = views_a[rng.integers(len(views_a))], views_b[rng.integers(len(views_b))]
            name = f"negative-{k}:{name_a}/{view_a.name} {name_b}/{view_b.name}"
            if name in writer.names:
                continue
            feats = [
                read_features(f, v.image_path.relative_to(d).as_posix())
                for f, v, d in ((features[a], view_a, dir_a), (features[b], view_b, dir_b))
            ]
            item = pair_correspondences(view_a, view_b, *feats)
            item["epipolar_distance"] = np.full_like(item["epipolar_distance"], PAD_EPIPOLAR_DISTANCE)
            writer.write(name, **item)
            summary["new"] += 1
    return summary


def resolve_strecha_scene(scene: str | Path, strecha_dir: Optional[Path] = None) -> Path:
    """A scene directory, or a scene name under strecha_dir (the folder of Strecha scenes)."""
    path = Path(scene)
    if path.is_dir():
        return path
    if strecha_dir is not None and (Path(strecha_dir) / str(scene)).is_dir():
        return Path(strecha_dir) / str(scene)
    where = f"nor in {strecha_dir}" if strecha_dir is not None else "and no --strecha_dir is given"
    raise FileNotFoundError(f"Strecha scene {scene} not found: not a directory {where}")


def read_manifest(path: Path, root: Optional[Path] = None) -> list[dict]:
    """Sources of a manifest: a JSON list of {"kind": "strecha" | "colmap" | "photos",
    "path": Strecha scene folder / model dir / photo folder, "images": image folder
    (colmap), "name", "exclude": [image names], "matching" (photos)}; relative paths start
    at `root` (default: the manifest's folder). Keys starting with "_" are comments."""
    path = Path(path)
    try:
        sources = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"Cannot read data manifest {path}: {error}") from None
    if isinstance(sources, dict):
        sources = sources.get("sources")
    if not isinstance(sources, list):
        raise ValueError(f"Data manifest {path}: expected a list of sources (or {{'sources': [...]}})")
    root = Path(root) if root else path.parent
    out = []
    for k, source in enumerate(sources):
        if (
            not isinstance(source, dict)
            or source.get("kind") not in ("strecha", "colmap", "photos")
            or "path" not in source
        ):
            raise ValueError(f"Data manifest {path}: source {k} needs a kind (strecha, colmap, photos) and a path")
        source = {key: v for key, v in source.items() if not key.startswith("_")}
        for key in ("path", "images"):
            if key in source:
                source[key] = root / source[key]
        out.append(source)
    return out


def path_name(path: Path) -> str:
    """The default name of a source: its absolute path with '-' for '/'."""
    return path.resolve().as_posix().strip("/").replace("/", "-")


def source_scene(source: dict, cache_dir: Path, strecha_dir: Optional[Path] = None):
    """A source's name, views, image folder and covisibility (None for Strecha scenes); views
    None for a folder of photos whose reconstruction is too weak (a warning names it)."""
    kind, covisible = source["kind"], None
    if kind == "strecha":
        scene_dir = resolve_strecha_scene(source["path"], strecha_dir)
        if scene_dir.name in STRECHA_SPLIT["validation"]:
            logger.warning(f"{scene_dir.name} is the Strecha validation scene: never train or tune on it.")
        name, image_dir = source.get("name", scene_dir.name), scene_dir / "images"
        views = load_strecha_scene(scene_dir)
    else:
        if kind == "photos":
            image_dir = Path(source["path"])
            name = source.get("name", path_name(image_dir))
            try:
                model_dir = reconstruct.main(
                    image_dir, cache_dir / f"{name}-reconstruction", {"matching": source.get("matching", "exhaustive")}
                )
            except reconstruct.WeakReconstructionError as error:  # the other sources go on
                logger.warning(f"Source {name} left out: {error}")
                return name, None, image_dir, None
        else:
            model_dir, image_dir = Path(source["path"]), Path(source["images"])
            name = source.get("name", path_name(model_dir))
        views, covisible = load_colmap_scene(model_dir, image_dir)
    if source.get("exclude"):
        views, covisible = without_views(views, covisible, source["exclude"], f"source {name}")
    return name, views, image_dir, covisible


def main(
    output: Path,
    strecha: Sequence[str | Path] = (),
    colmap: Sequence[tuple[Path, Path]] = (),
    cache_dir: Optional[Path] = None,
    conf: Optional[dict] = None,
    photos: Sequence[Path] = (),
    manifest: Optional[Path] = None,
    root: Optional[Path] = None,
    strecha_dir: Optional[Path] = None,
) -> Path:
    """Build (or complete) `output` from Strecha scenes, COLMAP (model, images) pairs,
    folders of unposed photos (reconstructed by mgnet_hloc.training.data.reconstruct into the cache)
    and the sources of a manifest."""
    conf = {**confs["sift-nn"], **(conf or {})}
    logger.info(f"Building correspondences with configuration:\n{pprint.pformat(conf)}")
    output = Path(output)
    cache_dir = Path(cache_dir) if cache_dir else output.with_name(output.stem + "-cache")
    sources = [{"kind": "strecha", "path": s} for s in strecha]
    sources += [{"kind": "colmap", "path": Path(m), "images": Path(i)} for m, i in colmap]
    sources += [{"kind": "photos", "path": Path(p)} for p in photos]
    if manifest is not None:
        sources += read_manifest(manifest, root)
    if not sources:
        raise ValueError("Nothing to build: give Strecha scenes, COLMAP models, photo folders or a manifest.")
    summaries, refused, scenes = [], [], []
    with OANetWriter(output, flush_items=256, flush_seconds=300) as writer:
        if writer.length and not {"scales", "oris"} <= OANetDataset(output).side_keys:
            logger.warning(
                f"{output} holds {writer.length} pairs written without the keypoints' scales and orientations: "
                "the pairs added now have them, but training on their side inputs needs a file built anew."
            )
        for source in sources:
            name, views, image_dir, covisible = source_scene(source, cache_dir, strecha_dir)
            if views is None:  # a weak reconstruction
                refused.append(name)
                continue
            feature_path = feature_cache_path(cache_dir, name, conf)
            if conf["negatives"]:
                scene_features(
                    image_dir, [v.image_path.relative_to(image_dir).as_posix() for v in views], feature_path, conf
                )
                scenes.append((name, views, image_dir, feature_path))
            else:
                summaries.append(build_scene(writer, name, views, image_dir, feature_path, conf, covisible))
        if conf["negatives"]:
            summaries.append(build_negatives(writer, scenes, conf))
        total = writer.length + len(writer.buffer)
    for s in summaries:
        ratios = s["inlier_ratio"]
        logger.info(
            f"{s['scene']}: {s['images']} images, {s['pairs']} pairs, {s['sets']} sets ({s['new']} new, "
            f"{s['skipped']} with fewer than {conf['min_inliers']} mutual inliers skipped)"
            + (
                f", inlier ratio of all NN {np.mean(ratios):.3f}, of mutual NN {np.mean(s['mutual_inlier_ratio']):.3f}"
                if ratios
                else ""
            )
        )
    logger.info(
        f"{output} holds {total} pairs."
        + (f" Left out (weak reconstructions): {', '.join(refused)}." if refused else "")
    )
    return output


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.training.data.build", __doc__)
    parser.add_argument("--strecha", nargs="*", default=[], help="Strecha scene folders, or names under --strecha_dir")
    parser.add_argument("--strecha_dir", type=Path, help="the folder of Strecha scenes that scene names refer to")
    parser.add_argument(
        "--colmap",
        nargs=2,
        action="append",
        default=[],
        metavar=("MODEL_DIR", "IMAGE_DIR"),
        help="a COLMAP model and its images (repeatable)",
    )
    parser.add_argument(
        "--photos",
        action="append",
        type=Path,
        default=[],
        help="a folder of unposed photos of one scene, reconstructed with pycolmap (repeatable)",
    )
    parser.add_argument("--manifest", type=Path, help="JSON list of sources (see read_manifest)")
    parser.add_argument("--root", type=Path, help="folder that the manifest's relative paths start from")
    parser.add_argument("--output", type=Path, required=True, help="the OANet-layout .h5 file to write")
    parser.add_argument("--cache_dir", type=Path, help="folder of the scenes' features, kept between runs")
    parser.add_argument("--conf", default="sift-nn", choices=list(confs), help="the data recipe")
    parser.add_argument(
        "--max_rotation_deg", type=float, help="largest relative rotation of a pair (default: the conf's)"
    )
    parser.add_argument("--augmentations", type=int, help="extra augmented correspondence sets per pair")
    parser.add_argument(
        "--feature_conf",
        choices=list(extract_features.confs),
        help="SIFT settings (extraction conf; default: the conf's, sift-4096; sift: HLoc's)",
    )
    parser.add_argument("--one_direction", action="store_true", help="only (i, j) with i < j")
    parser.add_argument(
        "--negatives", type=int, help="build only this many sets of two images of two different sources"
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.training.data.build` with these arguments."""
    args = parser().parse_args(argv)
    overrides = {}
    if args.max_rotation_deg is not None:
        overrides["max_rotation_deg"] = args.max_rotation_deg
    if args.augmentations is not None:
        overrides["augmentations"] = args.augmentations
    if args.feature_conf is not None:
        overrides["features"] = args.feature_conf
    if args.one_direction:
        overrides["both_directions"] = False
    if args.negatives is not None:
        overrides["negatives"] = args.negatives
    main(
        args.output,
        args.strecha,
        [tuple(map(Path, c)) for c in args.colmap],
        args.cache_dir,
        {**confs[args.conf], **overrides},
        args.photos,
        args.manifest,
        args.root,
        args.strecha_dir,
    )


if __name__ == "__main__":
    sys.exit(cli())
