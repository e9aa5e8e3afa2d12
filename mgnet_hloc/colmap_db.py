"""Filter the matches of a COLMAP database with MGNet (or any matcher conf) for COLMAP's mapper.

    python -m mgnet_hloc.colmap_db --database DB [--pairs FILE | --exhaustive] [--conf mgnet]

Reads what `colmap feature_extractor` or `pycolmap.extract_features` wrote: each image's SIFT
keypoints and descriptors and its camera, and matches either the database's own matches (the
default: the pairs `colmap exhaustive_matcher` & co. matched) or new nearest-neighbour
matches of the pairs of a pairs file (`--pairs`, image names) or of all pairs (`--exhaustive`).
The kept matches and their two-view geometries (COLMAP's own verification of the kept
matches, pycolmap.geometric_verification, its RANSAC seeded by `--seed`: the same matches always
get the same geometries) go into a new database, `--output` (default `<database stem>-<conf>.db`
beside it), which `colmap mapper` and `pycolmap.incremental_mapping` read as they would the
matcher's output. That database is a
copy of the input with every match and two-view geometry replaced: the input is only read,
and the copy is built under a temporary name and renamed at the end (mgnet_hloc.atomic), so
that a killed run leaves no partial output.

Conversions (read_image_features): COLMAP's keypoints (x, y, a11, a12, a21, a22) have pixel
centers at 0.5, HLoc's (and MGNet's) at 0.0: 0.5 is subtracted. The scale is COLMAP's
FeatureKeypoint::ComputeScale, the mean norm of the affine shape's columns (sqrt|det A| for
SIFT's similarity shapes), the orientation atan2(a21, a11) in degrees: exactly pycolmap's
`keypoints_to_matrix` (tests/test_colmap_db.py). Descriptors are uint8 (COLMAP's float
descriptor times 512): made float and L2-normalized, which gives RootSIFT for COLMAP's default
L1_ROOT normalization (HLoc's "sift"; the default weights' input) and plain SIFT for L2
(`descriptors: "l2"` then applies RootSIFT). Intrinsics: each image's camera's pinhole part
(COLMAP's prior focal length where EXIF gave none), shifted to HLoc's pixel convention.

MGNet ("mgnet" and "mgnet+adalam" confs) runs through MGNetMatcher (correspondences,
decide, select): on the database's matches, those that are the nearest neighbour
of their keypoint of the first image in these descriptors are its putative matches (the
default weights' ratio is defined on nearest neighbours only; COLMAP's cross-checked matches
almost all are, the others are dropped and counted); with --pairs or --exhaustive, or a conf
whose input is its own nearest neighbours (mgnet+adalam), the matcher's own putative matches.
The baselines (NN-ratio, NN-mutual, AdaLAM) always match the pairs' descriptors themselves.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from . import logger
from .atomic import atomic_path, atomic_write_text
from .cli import entry_point, make_parser
from .pairs import parse_pairs, unique_pairs
from .matcher import MGNetMatcher, size_batches
from .matchers import build_matcher, confs
from .nearest_neighbor import matches0_to_pairs, nearest_neighbors_and_ratio, sift_to_rootsift

SHIFT = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])  # COLMAP pixel corner origin -> pixel centers
DESCRIPTORS = ("l1_root", "l2")  # how the database's SIFT descriptors were normalized (COLMAP's option)
# COLMAP's two-view verification on the kept matches (its defaults: min_num_inliers 15, ...)
TWO_VIEW_OPTIONS: dict = {}
# MGNet scores the pairs in batches of similar size (matcher.size_batches) of at most this many
# padded correspondences: on the CPU a batch of small pairs costs less per pair than each pair
# alone, of large ones no less; CUDA takes 32 pairs of 2,048 at once.
BATCH_CORRESPONDENCES = {"cpu": 2048, "cuda": 32 * 2048}
WINDOW_PAIRS = 256  # pairs made ready, then sorted into batches, at once


def keypoint_scales_orientations(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) COLMAP keypoints (x, y, a11, a12, a21, a22) -> scales (N,) in pixels and
    orientations (N,) in degrees, as COLMAP's FeatureKeypoint::ComputeScale (mean norm of the
    affine shape's columns) and ComputeOrientation (atan2(a21, a11)); (N, 4) (x, y, scale,
    orientation in radians, COLMAP's old layout) is read as it is."""
    keypoints = np.asarray(keypoints, np.float64)
    if keypoints.shape[1] == 4:
        return keypoints[:, 2], np.rad2deg(keypoints[:, 3])
    if keypoints.shape[1] != 6:
        raise ValueError(f"COLMAP keypoints have 2, 4 or 6 columns, not {keypoints.shape[1]}.")
    a11, a12, a21, a22 = keypoints[:, 2:].T
    scales = (np.hypot(a11, a21) + np.hypot(a12, a22)) / 2
    return scales, np.rad2deg(np.arctan2(a21, a11))


def float_descriptors(descriptors: np.ndarray, normalization: str = "l1_root") -> np.ndarray:
    """(N, 128) uint8 COLMAP SIFT -> (N, 128) float32 RootSIFT, unit L2 norm."""
    if normalization not in DESCRIPTORS:
        raise ValueError(f"descriptors must be one of {DESCRIPTORS}, not {normalization!r}.")
    desc = np.asarray(descriptors, np.float32)
    if normalization == "l2":
        return sift_to_rootsift(desc).astype(np.float32)
    return (desc / np.maximum(np.linalg.norm(desc, axis=-1, keepdims=True), 1e-6)).astype(np.float32)


def read_image_features(db: pycolmap.Database, image: pycolmap.Image, camera: pycolmap.Camera, normalization="l1_root"):
    """One image's features in HLoc's layout (mgnet_hloc.extract_features.extract_sift's keys)
    plus `intrinsics` (3, 3)."""
    raw = np.asarray(db.read_keypoints(image.image_id), np.float64)
    if raw.size == 0:
        raw = np.zeros((0, 6))
    if raw.shape[1] == 2:
        scales, oris = np.ones(len(raw)), np.zeros(len(raw))
    else:
        scales, oris = keypoint_scales_orientations(raw)
    desc = db.read_descriptors(image.image_id).data
    if len(desc) != len(raw):
        raise ValueError(f"image {image.name!r}: {len(raw)} keypoints but {len(desc)} descriptors in the database.")
    desc = float_descriptors(desc, normalization) if len(desc) else np.zeros((0, 128), np.float32)
    return {
        "keypoints": (raw[:, :2] - 0.5).astype(np.float32),
        "descriptors": np.ascontiguousarray(desc.T),
        "scores": np.zeros(len(raw), np.float32),
        "scales": scales.astype(np.float32),
        "oris": oris.astype(np.float32),
        "image_size": np.array([camera.width, camera.height]),
        "intrinsics": SHIFT @ camera.calibration_matrix(),
    }


def pair_data(feats0: dict, feats1: dict) -> dict[str, torch.Tensor]:
    """A pair's data dict without the batch axis, as MGNetMatcher.correspondences takes it."""
    data = {}
    for i, feats in enumerate((feats0, feats1)):
        for k in ("keypoints", "descriptors", "scores", "scales", "oris", "image_size"):
            data[f"{k}{i}"] = torch.from_numpy(np.asarray(feats[k])).float()
        data[f"intrinsics{i}"] = torch.from_numpy(np.asarray(feats["intrinsics"], np.float64))
    return data


def nearest_neighbor_subset(data: dict, matches: np.ndarray) -> tuple[np.ndarray, dict[str, torch.Tensor]]:
    """The (M, 2) matches whose second keypoint is the nearest neighbour of the first among
    image 1's descriptors (what the weights' ratio is defined on), and their "ratio" and
    "mutual" (M,): MGNet's descriptor side inputs, given by hand. Only the matched keypoints
    are searched (each first keypoint against image 1, each second against image 0), not
    every keypoint of image 0."""
    if not len(matches):
        return matches.reshape(0, 2), {}
    first, second = (torch.from_numpy(matches[:, i]).long() for i in (0, 1))
    nn, ratio = nearest_neighbors_and_ratio(data["descriptors0"][:, first], data["descriptors1"])
    back, _ = nearest_neighbors_and_ratio(data["descriptors1"][:, second], data["descriptors0"])
    nearest = nn.cpu() == second
    mutual = back.cpu() == first
    return matches[nearest.numpy()], {"ratio": ratio[nearest.to(ratio.device)], "mutual": mutual[nearest].float()}


def filters_given_matches(model: torch.nn.Module) -> bool:
    """Whether the matcher can score the database's own matches (MGNet without AdaLAM options)."""
    return (
        isinstance(model, MGNetMatcher)
        and model.conf["adalam_threshold"] is None
        and not model.conf["adalam_non_mutual"]
        and model.model.conf["input_matches"] != "mutual+adalam"
    )


@torch.no_grad()
def kept_matches(model: torch.nn.Module, window: list) -> list[np.ndarray]:
    """(K, 2) the matcher's kept matches of each pair of a window [(ids, data, given)] (given:
    the putative matches, or None: the matcher's own nearest neighbours): MGNet's on batches of
    pairs of similar size (BATCH_CORRESPONDENCES), a baseline's on the descriptors."""
    if not isinstance(model, MGNetMatcher):
        return [
            matches0_to_pairs(model({k: v[None] for k, v in d.items()})["matches0"][0]).cpu().numpy()
            for _, d, _ in window
        ]
    prepared = [model.correspondences(d, None if g is None else torch.from_numpy(g).long()) for _, d, g in window]
    cap = BATCH_CORRESPONDENCES.get(prepared[0].corr.device.type, BATCH_CORRESPONDENCES["cpu"])
    kept = [None] * len(window)
    for batch in size_batches([len(p.corr) for p in prepared], WINDOW_PAIRS, cap):
        for i, decision in zip(batch, model.decide([prepared[i] for i in batch])):
            if window[i][2] is not None:  # the kept ones of the given index pairs (they may share a keypoint)
                kept[i] = prepared[i].pairs[decision.keep].cpu().numpy()
            else:
                kept[i] = matches0_to_pairs(model.select(prepared[i], decision)["matches0"]).cpu().numpy()
    return kept


def database_pairs(db: pycolmap.Database) -> dict[tuple[int, int], np.ndarray]:
    """{(image_id0, image_id1): (M, 2) matches} of every matched pair in the database."""
    pair_ids, matches = db.read_all_matches()
    out = {}
    for pair_id, m in zip(pair_ids, matches):
        if len(m):
            out[tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))] = np.asarray(m, np.int64)
    return out


def _unlink_sqlite(path: Path) -> None:
    for suffix in ("", "-journal", "-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


@contextmanager
def database_copy(database: Path, output: Path):
    """A copy of `database` under a temporary name beside `output` to write into; renamed to
    `output` when the block succeeds, removed (with SQLite's side files) when it fails."""
    with atomic_path(output) as tmp:
        _unlink_sqlite(tmp)
        try:
            with open(database, "rb") as src, open(tmp, "wb") as dst:
                while block := src.read(1 << 20):
                    dst.write(block)
            yield tmp
        except BaseException:
            _unlink_sqlite(tmp)
            raise
        for suffix in ("-journal", "-wal", "-shm"):
            Path(f"{tmp}{suffix}").unlink(missing_ok=True)


def default_output(database: Path, conf_name: str) -> Path:
    return Path(database).with_name(f"{Path(database).stem}-{conf_name}.db")


@contextmanager
def colmap_logging(verbose: bool):
    """COLMAP's own INFO logging only when verbose (warnings and errors always)."""
    level = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def filter_pairs(model, out: pycolmap.Database, todo: list, existing: dict, feats: dict, stats: dict, desc: str):
    """The kept matches of each pair of `todo`, WINDOW_PAIRS at a time, written into `out`: of
    its database matches in `existing` those that are nearest neighbours (with their side
    inputs), else the matcher's own; `stats` counts them and times the filter."""
    with tqdm(total=len(todo), desc=desc, disable=len(todo) < 20) as progress:
        for first in range(0, len(todo), WINDOW_PAIRS):
            start, window = time.perf_counter(), []
            for ids in todo[first : first + WINDOW_PAIRS]:
                data, given = pair_data(feats[ids[0]], feats[ids[1]]), existing.get(ids)
                if given is not None:
                    nearest, side_inputs = nearest_neighbor_subset(data, given)
                    stats["input_matches"] += len(given)
                    stats["not_nearest_neighbors"] += len(given) - len(nearest)
                    given = nearest
                    data.update(side_inputs)
                window.append((ids, data, given))
            kept = kept_matches(model, window)
            stats["filter_seconds"] += time.perf_counter() - start
            for (ids, _, _), matches in zip(window, kept):
                stats["kept_matches"] += len(matches)
                if len(matches):
                    out.write_matches(*ids, matches.astype(np.uint32))
            progress.update(len(window))


def verify_matches(database: Path, seed: int = 0, num_threads: int = -1, two_view_options: dict | None = None) -> dict:
    """COLMAP's geometric verification of every matched pair of `database`, written into it:
    pycolmap.geometric_verification (E / F / H, its configuration and inlier matches, what the
    mapper reads) with its RANSAC seeded by `seed`, so that the same matches always get the same
    geometries (COLMAP's own default draws a new seed per run). Returns the seed, the verified
    pairs, the inlier matches and the seconds."""
    options = pycolmap.TwoViewGeometryOptions({**TWO_VIEW_OPTIONS, **(two_view_options or {})})
    options.ransac.random_seed = seed
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = num_threads
    start = time.perf_counter()
    pycolmap.geometric_verification(database, verifier_options=verifier, two_view_geometry_options=options)
    seconds = time.perf_counter() - start
    with pycolmap.Database.open(database) as db:
        verified = verified_counts(db)
    return {"seed": seed, **verified, "verification_seconds": seconds}


def verified_pairs(db: pycolmap.Database) -> dict[tuple[int, int], int]:
    """{(image_id0, image_id1): inlier matches} of the pairs whose two-view geometry has inlier
    matches (COLMAP's num_verified_image_pairs also counts the pairs that failed their
    verification)."""
    pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    return {pycolmap.pair_id_to_image_pair(pair_id): n for pair_id, n in zip(pair_ids, inliers) if n > 0}


def verified_counts(db: pycolmap.Database) -> dict:
    """The number of verified pairs (verified_pairs) and of their inlier matches."""
    verified = verified_pairs(db)
    return {"verified_pairs": len(verified), "inlier_matches": int(sum(verified.values()))}


def read_database(database: Path, pairs: Path | None, exhaustive: bool, descriptors: str, name: Path | None = None):
    """The pairs to match [(id0, id1)], the database's matches {(id0, id1): (M, 2)} (when
    neither pairs nor exhaustive) and the features {id: ...} of the pairs' images; `name`: the
    database's name in messages (default: its path)."""
    name = name or database
    with pycolmap.Database.open(database) as db:
        images = {im.image_id: im for im in db.read_all_images()}
        cameras = {cam.camera_id: cam for cam in db.read_all_cameras()}
        ids = {im.name: i for i, im in images.items()}
        existing = database_pairs(db) if pairs is None and not exhaustive else {}
        if pairs is not None:
            todo = []
            for a, b in unique_pairs(parse_pairs(Path(pairs))):
                missing = [n for n in (a, b) if n not in ids]
                if missing:
                    raise ValueError(f"pair ({a}, {b}) of {pairs}: {missing[0]!r} is not an image of {name}.")
                todo.append((ids[a], ids[b]))
        elif exhaustive:
            todo = list(itertools.combinations(sorted(images), 2))
        else:
            todo = sorted(existing)
            if not todo:
                raise ValueError(f"{name} has no matches: match it first, or pass --pairs or --exhaustive.")
        feats = {}
        for i in sorted({i for p in todo for i in p}):
            feats[i] = read_image_features(db, images[i], cameras[images[i].camera_id], descriptors)
    return todo, existing, feats


def main(
    database: Path,
    output: Path | None = None,
    conf: dict | str = "mgnet",
    pairs: Path | None = None,
    exhaustive: bool = False,
    descriptors: str = "l1_root",
    verify: bool = True,
    seed: int = 0,
    num_threads: int = -1,
    two_view_options: dict | None = None,
    overwrite: bool = False,
    name: str | None = None,
) -> dict:
    """Filter `database` into `output`; returns the statistics (also in `<output>.json`):
    pairs, putative and kept matches, the filter's seconds, and the seconds in all; with
    `verify`, also COLMAP's verification of the kept matches (verify_matches: `seed`, verified
    pairs, inlier matches, its seconds; `num_threads` COLMAP's threads, -1 all cores; without,
    the output has matches and no two-view geometries, as COLMAP's matching with verification
    skipped leaves them). conf: a match_features conf or its name; name: what to call it
    (default: the conf's name, or its output)."""
    database = Path(database)
    conf_name = name or (conf if isinstance(conf, str) else conf.get("output", "custom"))
    conf = confs[conf] if isinstance(conf, str) else conf
    output = Path(output) if output is not None else default_output(database, conf_name)
    if not database.is_file():
        raise FileNotFoundError(f"COLMAP database {database} does not exist (--database).")
    if output.exists() and output.resolve() == database.resolve():
        raise ValueError(f"--output {output} is the input database, which is never written to.")
    if pairs is not None and exhaustive:
        raise ValueError("Give --pairs or --exhaustive, not both.")
    if output.exists() and not overwrite:
        raise FileExistsError(f"{output} exists: delete it, or pass --overwrite (overwrite=True).")
    start = time.time()
    model = build_matcher(conf["model"])
    # everything is read from the copy: opening a database with COLMAP may write to it
    with database_copy(database, output) as tmp:
        todo, existing, feats = read_database(tmp, pairs, exhaustive, descriptors, database)
        given_ok = filters_given_matches(model)
        if existing and not given_ok:
            logger.info(
                "Conf %s matches the %d matched pairs' descriptors itself (not the database's matches).",
                conf_name,
                len(todo),
            )
        stats = {
            "conf": conf_name,
            "pairs": len(todo),
            "input_matches": 0,
            "not_nearest_neighbors": 0,
            "kept_matches": 0,
            "filter_seconds": 0.0,
        }
        with pycolmap.Database.open(tmp) as out, pycolmap.DatabaseTransaction(out):
            out.clear_matches()
            out.clear_two_view_geometries()
            filter_pairs(model, out, todo, existing if given_ok else {}, feats, stats, f"pairs ({conf_name})")
        if verify:
            with colmap_logging(False):
                stats.update(verify_matches(tmp, seed, num_threads, two_view_options))
    stats["seconds"] = time.time() - start
    atomic_write_text(output.with_name(output.name + ".json"), json.dumps(stats, indent=2) + "\n")
    verified = (
        f", {stats['verified_pairs']} verified pairs with {stats['inlier_matches']} inlier matches" if verify else ""
    )
    logger.info(
        "%s: %d pairs, %d kept matches%s -> %s (%.1f s).",
        conf_name,
        stats["pairs"],
        stats["kept_matches"],
        verified,
        output,
        stats["seconds"],
    )
    return stats


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.colmap_db", __doc__)
    add = parser.add_argument
    add("--database", type=Path, required=True, help="COLMAP database with SIFT features (read only)")
    add("--output", type=Path, help="filtered database to write (default: <database stem>-<conf>.db beside it)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--pairs", type=Path, help="pairs file (image names) to match anew")
    which.add_argument("--exhaustive", action="store_true", help="match every pair of images anew")
    add("--conf", default="mgnet", choices=list(confs), help="matcher conf")
    add("--weights", help="MGNet's weights: a checkpoint path, 'default' or 'none' (default: the conf's)")
    add("--device", help="MGNet's device (default: CUDA when available)")
    add("--descriptors", default="l1_root", choices=DESCRIPTORS, help="the database's SIFT normalization")
    add("--seed", type=int, default=0, help="the RANSAC seed of COLMAP's verification of the kept matches")
    add("--num_threads", type=int, default=-1, help="COLMAP's threads for the verification (-1: all cores)")
    add("--overwrite", action="store_true", help="replace an existing --output")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.colmap_db` with these arguments."""
    args = parser().parse_args(argv)
    conf = confs[args.conf]
    if conf["model"]["name"] == "mgnet" and (args.weights is not None or args.device is not None):
        model = dict(conf["model"])
        if args.weights is not None:
            model["weights"] = None if args.weights == "none" else args.weights
        if args.device is not None:
            model["device"] = args.device
        conf = {**conf, "model": model, "output": conf["output"]}
    output = args.output or default_output(args.database, args.conf)
    main(
        args.database,
        output,
        conf,
        args.pairs,
        args.exhaustive,
        args.descriptors,
        seed=args.seed,
        num_threads=args.num_threads,
        overwrite=args.overwrite,
        name=args.conf,
    )


if __name__ == "__main__":
    sys.exit(cli())
