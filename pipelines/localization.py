"""Localize queries against a triangulated model (HLoc's localize_sfm on pycolmap).

For each query, the matches to its retrieved database images are lifted to 2D-3D through
the database keypoints that have a 3D point (each (keypoint, point) once); then
pycolmap.estimate_and_refine_absolute_pose (LO-RANSAC, max error 12 px as in HLoc, then
non-linear refinement) with the query's intrinsics. A query that fails gets, as in HLoc,
the pose of its first retrieved database image in the results file (the benchmark wants a
line per query) and `success: false` in the log, which the evaluation counts as a failure.
The log (`<results stem>_log.json`) holds per query the retrieved images used, the 2D-2D
and 2D-3D matches, the inliers, the time, the pose and why it failed; it is written every
`save_every` queries, and a re-run localizes only the queries it lacks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from mgnet_hloc import logger
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.io import MissingItemError, open_h5, read_features, read_matches
from mgnet_hloc.pairs import parse_pairs

from .models import atomic_write_text, read_intrinsics, read_model
from .results import format_pose, log_path, write_poses

confs = {
    "default": {
        # seeded: the same matches give the same poses (pycolmap's default, -1, draws anew)
        "estimation": {"ransac": {"max_error": 12.0, "random_seed": 0}},
        "refinement": {},
        "min_inliers": 0,  # fewer inliers than this is a failure
        "covisibility_clustering": False,  # HLoc's default
        "save_every": 50,
    },
}


def pose_to_list(pose: pycolmap.Rigid3d) -> list[float]:
    """[qw, qx, qy, qz, tx, ty, tz]."""
    return [float(v) for v in format_pose("_", pose).split()[1:]]


def pose_from_list(values: list[float]) -> pycolmap.Rigid3d:
    q = np.asarray(values[:4], np.float64)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.r_[q[1:], q[0]] / np.linalg.norm(q)), np.asarray(values[4:7]))


def point_ids_of(rec: pycolmap.Reconstruction, image_id: int, cache: dict) -> np.ndarray:
    """3D point id of each keypoint of a database image (-1: none), computed once."""
    if image_id not in cache:
        cache[image_id] = np.array(
            [p.point3D_id if p.has_point3D() else -1 for p in rec.images[image_id].points2D], np.int64
        )
    return cache[image_id]


def correspondences_2d3d(
    rec: pycolmap.Reconstruction,
    db_ids: list[int],
    query: str,
    features_fd,
    matches_fd,
    cache: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Query keypoint indices and 3D point ids matched through the database images."""
    cache = {} if cache is None else cache
    pairs = set()
    stats = {"num_matches": 0, "db_with_points": 0, "missing_pairs": []}
    for db_id in db_ids:
        image = rec.images[db_id]
        if image.num_points3D == 0:
            continue
        stats["db_with_points"] += 1
        point_ids = point_ids_of(rec, db_id, cache)
        try:
            m, _ = read_matches(matches_fd, query, image.name)
        except MissingItemError:
            stats["missing_pairs"].append(image.name)
            continue
        stats["num_matches"] += len(m)
        if len(m) and m[:, 1].max() >= len(point_ids):
            raise ValueError(f"pair ({query}, {image.name}): match index beyond the image's keypoints")
        ids = point_ids[m[:, 1]] if len(m) else np.zeros(0, np.int64)
        pairs.update(zip(m[ids != -1, 0].tolist(), ids[ids != -1].tolist()))
    pairs = sorted(pairs)
    kp_idx = np.array([p[0] for p in pairs], np.int64)
    p3d = np.array([p[1] for p in pairs], np.int64)
    return kp_idx, p3d, stats


def covisibility_clusters(rec: pycolmap.Reconstruction, db_ids: list[int], cache: dict) -> list[list[int]]:
    """Retrieved images grouped by shared 3D points (connected components), largest first."""
    points = {i: set(point_ids_of(rec, i, cache).tolist()) - {-1} for i in db_ids}
    parent = {i: i for i in db_ids}

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, i in enumerate(db_ids):
        for j in db_ids[a + 1 :]:
            if points[i] & points[j]:
                parent[root(j)] = root(i)
    clusters: dict[int, list[int]] = {}
    for i in db_ids:
        clusters.setdefault(root(i), []).append(i)
    return sorted(clusters.values(), key=len, reverse=True)


def pose_from_images(
    rec: pycolmap.Reconstruction,
    query: str,
    kpq: np.ndarray,
    camera: pycolmap.Camera,
    db_ids: list[int],
    features_fd,
    matches_fd,
    conf: dict,
    cache: dict,
) -> tuple[dict | None, dict]:
    """Absolute pose of the query from its matches to `db_ids`; (pycolmap's result or
    None, counts)."""
    kp_idx, p3d, stats = correspondences_2d3d(rec, db_ids, query, features_fd, matches_fd, cache)
    if stats["missing_pairs"]:
        logger.warning(
            "Query %s: no matches stored for %d retrieved images, e.g. %s.",
            query,
            len(stats["missing_pairs"]),
            stats["missing_pairs"][0],
        )
    if len(kp_idx) and kp_idx.max() >= len(kpq):
        raise ValueError(f"query {query}: match index beyond its keypoints")
    counts = {"num_matches": stats["num_matches"], "num_2d3d": len(kp_idx), "db_with_points": stats["db_with_points"]}
    if len(kp_idx) < 3:
        return None, counts
    ret = pycolmap.estimate_and_refine_absolute_pose(
        kpq[kp_idx],
        np.array([rec.points3D[j].xyz for j in p3d]),
        camera,
        estimation_options=pycolmap.AbsolutePoseEstimationOptions(conf["estimation"]),
        refinement_options=pycolmap.AbsolutePoseRefinementOptions(conf["refinement"]),
    )
    return ret, counts


def localize_query(
    rec: pycolmap.Reconstruction,
    query: str,
    camera: pycolmap.Camera,
    db_ids: list[int],
    features_fd,
    matches_fd,
    conf: dict,
    cache: dict | None = None,
) -> dict:
    """Log entry of one query: success, pose, counts, time, failure reason. With
    conf["covisibility_clustering"], each cluster of the retrieved images is tried and the
    pose with the most inliers kept (HLoc's option)."""
    start = time.perf_counter()
    cache = {} if cache is None else cache
    entry = {"db": [rec.images[i].name for i in db_ids], "success": False}
    if not db_ids:
        entry["reason"] = "no retrieved database image in the model"
        return {**entry, "time_s": time.perf_counter() - start}
    kpq = query_keypoints(features_fd, query)
    groups = covisibility_clusters(rec, db_ids, cache) if conf.get("covisibility_clustering") else [db_ids]
    ret, counts, with_points = None, None, 0
    for group in groups:
        ret_k, counts_k = pose_from_images(rec, query, kpq, camera, group, features_fd, matches_fd, conf, cache)
        with_points += counts_k["db_with_points"]
        better = ret_k is not None and (ret is None or ret_k["num_inliers"] > ret["num_inliers"])
        if counts is None or better:
            ret, counts = (ret_k if better else ret), counts_k
            if len(groups) > 1:
                entry["cluster"] = [rec.images[i].name for i in group]
    if len(groups) > 1:
        entry["num_clusters"] = len(groups)
    entry.update(counts, db_with_points=with_points)
    if with_points == 0:
        entry["reason"] = "no retrieved database image has 3D points"
    elif counts["num_2d3d"] < 3:
        entry["reason"] = f"{counts['num_2d3d']} 2D-3D correspondences (at least 3 needed)"
    elif ret is None:
        entry["reason"] = "absolute pose RANSAC found no pose"
    elif ret["num_inliers"] < conf["min_inliers"]:
        entry["reason"] = f"{ret['num_inliers']} inliers (at least {conf['min_inliers']} needed)"
    else:
        entry["success"] = True
    if ret is not None:
        entry["num_inliers"] = int(ret["num_inliers"])
        entry["cam_from_world"] = pose_to_list(ret["cam_from_world"])
    if not entry["success"]:
        entry["num_inliers"] = entry.get("num_inliers", 0)
        entry["cam_from_world"] = pose_to_list(rec.images[db_ids[0]].cam_from_world())
    entry["time_s"] = time.perf_counter() - start
    return entry


def read_query_lists(paths: list[Path]) -> dict[str, pycolmap.Camera]:
    """{query name: camera} from one or more `NAME MODEL W H PARAMS...` lists."""
    queries = {}
    for path in paths:
        for name, camera in read_intrinsics(path).items():
            if name in queries:
                raise ValueError(f"{path}: query {name} also in another list")
            queries[name] = camera
    return queries


def query_keypoints(features_fd, query: str) -> np.ndarray:
    """(N, 2) keypoints of `query` in COLMAP's pixels (HLoc stores pixel centres at integers)."""
    return read_features(features_fd, query)["keypoints"].astype(np.float64) + 0.5


def retrieved_images(retrieval: Path) -> dict[str, list[str]]:
    """{query: its retrieved database images, in the pairs file's order}."""
    retrieved: dict[str, list[str]] = {}
    for q, d in parse_pairs(retrieval):
        retrieved.setdefault(q, []).append(d)
    return retrieved


def conf_from_options(ransac_thresh: float, covisibility_clustering: bool) -> dict:
    """The default conf with the command-line options of this module and pipelines.aachen."""
    return {
        **confs["default"],
        "estimation": {"ransac": {**confs["default"]["estimation"]["ransac"], "max_error": ransac_thresh}},
        "covisibility_clustering": covisibility_clustering,
    }


def with_seed(conf: dict, seed: int) -> dict:
    """`conf` with absolute pose RANSAC seeded by `seed`."""
    return {
        **conf,
        "estimation": {**conf["estimation"], "ransac": {**conf["estimation"]["ransac"], "random_seed": seed}},
    }


def main(
    reference_sfm: Path | pycolmap.Reconstruction,
    queries: list[Path],
    retrieval: Path,
    features: Path,
    matches: Path,
    results: Path,
    conf: dict = confs["default"],
    overwrite: bool = False,
) -> Path:
    """Localize the queries of the `queries` lists; writes `results` and its log."""
    results = Path(results)
    queries = read_query_lists([Path(q) for q in queries])
    retrieved = retrieved_images(retrieval)
    rec = reference_sfm if isinstance(reference_sfm, pycolmap.Reconstruction) else read_model(reference_sfm)
    ids = {im.name: im.image_id for im in rec.images.values()}
    log_file = log_path(results)
    log = {} if overwrite or not log_file.exists() else json.loads(log_file.read_text())
    todo = [q for q in queries if q not in log]
    if todo:
        logger.info("Localizing %d queries (%d already in %s)...", len(todo), len(queries) - len(todo), log_file)
    cache: dict[int, np.ndarray] = {}
    with open_h5(features) as ffd, open_h5(matches) as mfd:
        for k, q in enumerate(tqdm(todo, desc="localization")):
            names = retrieved.get(q, [])
            unknown = [n for n in names if n not in ids]
            if unknown:
                logger.warning("Query %s: %d retrieved images not in the model, e.g. %s.", q, len(unknown), unknown[0])
            log[q] = localize_query(rec, q, queries[q], [ids[n] for n in names if n in ids], ffd, mfd, conf, cache)
            if not names:
                log[q]["reason"] = "no retrieved images in the pairs file"
            if (k + 1) % conf["save_every"] == 0:
                atomic_write_text(log_file, json.dumps(log, indent=1))
    if todo:
        atomic_write_text(log_file, json.dumps(log, indent=1))
    poses = {q: pose_from_list(log[q]["cam_from_world"]) for q in queries if "cam_from_world" in log[q]}
    write_poses(poses, results)
    failed = {q: log[q]["reason"] for q in queries if not log[q]["success"]}
    logger.info("Localized %d / %d queries into %s.", len(queries) - len(failed), len(queries), results)
    for q, reason in list(failed.items())[:10]:
        logger.info("  failed: %s (%s)", q, reason)
    return results


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.localization", __doc__)
    parser.add_argument("--reference_sfm", type=Path, required=True, help="the triangulated COLMAP model")
    parser.add_argument("--queries", type=Path, nargs="+", required=True, help="query lists with intrinsics")
    parser.add_argument("--retrieval", type=Path, required=True, help="pairs file: query, retrieved database image")
    parser.add_argument("--features", type=Path, required=True, help="features file (HLoc layout)")
    parser.add_argument("--matches", type=Path, required=True, help="matches file of the retrieval pairs")
    parser.add_argument("--results", type=Path, required=True, help="the results file to write")
    parser.add_argument("--ransac_thresh", type=float, default=12.0, help="absolute pose RANSAC max error (px)")
    parser.add_argument(
        "--covisibility_clustering",
        action="store_true",
        help="localize against each cluster of co-visible retrieved images, keep the best",
    )
    parser.add_argument("--overwrite", action="store_true", help="localize again over an existing results file")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.localization` with these arguments."""
    args = parser().parse_args(argv)
    conf = conf_from_options(args.ransac_thresh, args.covisibility_clustering)
    main(
        args.reference_sfm,
        args.queries,
        args.retrieval,
        args.features,
        args.matches,
        args.results,
        conf,
        args.overwrite,
    )


if __name__ == "__main__":
    sys.exit(cli())
