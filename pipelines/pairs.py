"""Image pairs: covisibility pairs of a reference model and retrieval pairs for queries.

Covisibility: the top-k images sharing the most 3D points with each image (HLoc's
pairs_from_covisibility); for a model without points, the k nearest camera centers among
the images whose viewing direction is within `max_angle` degrees.
Retrieval: pairs from a given file (e.g. HLoc's pairs-query-netvlad50.txt), or, needing no
downloaded weights, a bag of visual words on our own RootSIFT: a vocabulary by k-means
(numpy) on descriptors sampled from the database images, tf-idf weighted, square-rooted
and L2-normalized word histograms, cosine similarity.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from mgnet_hloc import logger
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.io import list_h5_names, open_h5, read_features
from mgnet_hloc.pairs import parse_pairs
from mgnet_hloc.validation import check_positive_int, positive_int

from .models import atomic_write_text, read_model

confs = {
    # a bag of RootSIFT words; pipelines.aachen reports its retrieval recall (retrieval_recall)
    "bow-rootsift": {
        "num_words": 1024,  # capped at a tenth of the sampled descriptors
        "samples_per_image": 2000,
        "max_samples": 200_000,
        "iterations": 15,
        "seed": 0,
    },
}


def write_pairs(pairs: list[tuple[str, str]], path: Path) -> None:
    atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs))


def covisibility_pairs(reconstruction: pycolmap.Reconstruction, num_matched: int) -> list[tuple[str, str]]:
    """Top-`num_matched` images by number of shared 3D points, for each image."""
    pairs = []
    for image_id in sorted(reconstruction.images, key=lambda i: reconstruction.images[i].name):
        image = reconstruction.images[image_id]
        covis = Counter()
        for p2d in image.points2D:
            if p2d.has_point3D():
                for el in reconstruction.points3D[p2d.point3D_id].track.elements:
                    if el.image_id != image_id:
                        covis[el.image_id] += 1
        if not covis:
            logger.info("Image %s shares no point with another image.", image.name)
        # Most shared first; ties by name, so the order does not depend on ids.
        ranked = sorted(covis.items(), key=lambda kv: (-kv[1], reconstruction.images[kv[0]].name))
        pairs += [(image.name, reconstruction.images[i].name) for i, _ in ranked[:num_matched]]
    return pairs


def pose_pairs(
    reconstruction: pycolmap.Reconstruction,
    num_matched: int,
    max_angle: float = 60.0,
    names: list[str] | None = None,
    candidates: list[str] | None = None,
) -> list[tuple[str, str]]:
    """Top-`num_matched` nearest camera centers among images viewing within `max_angle`
    degrees of each image's direction (for models without points), ties by name; for the
    images `names` (default: all) among the images `candidates` (default: all)."""
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: im.name)
    centers = np.array([im.projection_center() for im in images]).reshape(-1, 3)
    dirs = np.array([im.viewing_direction() for im in images]).reshape(-1, 3)
    cos_max = np.cos(np.radians(max_angle))
    wanted = set(names) if names is not None else None
    allowed = set(candidates) if candidates is not None else None
    cand = np.array([j for j, im in enumerate(images) if allowed is None or im.name in allowed], np.int64)
    grid = _Grid(centers[cand], num_matched)
    pairs = []
    for i, image in enumerate(images):
        if wanted is not None and image.name not in wanted:
            continue
        found: list[np.ndarray] = []
        num_ok = 0
        for radius, members in grid.shells(centers[i]):
            members = cand[members]
            members = members[(dirs[members] @ dirs[i] >= cos_max) & (members != i)]
            found.append(members)
            num_ok += len(members)
            if num_ok >= num_matched:
                near = np.concatenate(found)
                dist = np.linalg.norm(centers[near] - centers[i], axis=1)
                if np.partition(dist, num_matched - 1)[num_matched - 1] <= radius:
                    break  # every image not yet seen is farther than `radius`
        near = np.concatenate(found) if found else np.zeros(0, np.int64)
        dist = np.linalg.norm(centers[near] - centers[i], axis=1)
        order = near[np.lexsort((near, dist))]
        pairs += [(image.name, images[j].name) for j in order[:num_matched]]
    return pairs


class _Grid:
    """Points in cubic cells of about `per_cell` points each (exact nearest neighbours in
    time about linear in the points, unlike all-pairs distances): `shells(q)` yields
    (r, indices of the points in the cells at Chebyshev distance r from q's cell) for
    r = 0, 1, ...; every point of a later shell is farther than r from q."""

    def __init__(self, points: np.ndarray, per_cell: int):
        self.lo = points.min(0) if len(points) else np.zeros(3)
        extent = (points.max(0) - self.lo) if len(points) else np.zeros(3)
        spread = extent > 1e-9 * max(float(extent.max()), 1e-300)
        volume = float(np.prod(extent[spread])) if spread.any() else 1.0
        dims = max(int(spread.sum()), 1)
        self.size = (volume * max(per_cell, 1) / max(len(points), 1)) ** (1.0 / dims) or 1.0
        cells = np.floor((points - self.lo) / self.size).astype(np.int64)
        self.shape = cells.max(0) + 1 if len(points) else np.ones(3, np.int64)
        self.cells: dict[tuple, np.ndarray] = {}
        if len(points):
            keys, inverse = np.unique(cells, axis=0, return_inverse=True)
            order = np.argsort(inverse.reshape(-1), kind="stable")
            starts = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(keys)))
            for key, members in zip(map(tuple, keys), np.split(order, starts[1:])):
                self.cells[key] = members

    def shells(self, q: np.ndarray):
        c = np.floor((q - self.lo) / self.size).astype(np.int64)
        last = int(np.max(np.maximum(c, self.shape - 1 - c)))  # beyond it, no cell
        for r in range(max(last, 0) + 1):
            ranges = [range(max(c[a] - r, 0), min(c[a] + r, self.shape[a] - 1) + 1) for a in range(3)]
            members = [
                self.cells[key]
                for key in itertools.product(*ranges)
                if max(abs(key[a] - c[a]) for a in range(3)) == r and key in self.cells
            ]
            yield r * self.size, np.concatenate(members) if members else np.zeros(0, np.int64)


def reference_pairs(reconstruction: pycolmap.Reconstruction, num_matched: int) -> list[tuple[str, str]]:
    """Covisibility pairs if the model has points, else pose-based pairs."""
    if reconstruction.num_points3D() > 0:
        return covisibility_pairs(reconstruction, num_matched)
    logger.info("The reference model has no 3D points: pairs from camera poses.")
    return pose_pairs(reconstruction, num_matched)


def kmeans(x: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Spherical k-means (unit-norm rows, cosine similarity): (k, D) centroids."""
    centroids = x[rng.choice(len(x), k, replace=False)].copy()
    for _ in range(iterations):
        assign = assign_words(x, centroids)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                c = members.sum(0)
                centroids[j] = c / max(np.linalg.norm(c), 1e-12)
            else:  # an empty word restarts on a random descriptor
                centroids[j] = x[rng.integers(len(x))]
    return centroids


def assign_words(x: np.ndarray, centroids: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Index of the most similar centroid of each row."""
    return (
        np.concatenate([np.argmax(x[i : i + chunk] @ centroids.T, 1) for i in range(0, len(x), chunk)])
        if len(x)
        else np.zeros(0, np.int64)
    )


def unit_descriptors(features, name: str) -> np.ndarray:
    """(N, D) L2-normalized float32 descriptors of an image (features: a path or an open file)."""
    desc = read_features(features, name)["descriptors"].T.astype(np.float32)
    return desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)


def bow_descriptors(features: Path, db_names: list[str], names: list[str], conf: dict) -> dict[str, np.ndarray]:
    """Global tf-idf bag-of-words descriptors of `names`, vocabulary from `db_names`."""
    with open_h5(features) as fd:  # once, not per image
        return _bow_descriptors(fd, db_names, names, conf)


def _bow_descriptors(features, db_names: list[str], names: list[str], conf: dict) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(conf["seed"])
    samples = []
    for name in db_names:
        desc = unit_descriptors(features, name)
        take = min(len(desc), conf["samples_per_image"])
        samples.append(desc[rng.choice(len(desc), take, replace=False)])
    samples = np.concatenate(samples)
    if len(samples) > conf["max_samples"]:
        samples = samples[rng.choice(len(samples), conf["max_samples"], replace=False)]
    k = max(2, min(conf["num_words"], len(samples) // 10))
    logger.info("Training a %d-word vocabulary on %d RootSIFT descriptors.", k, len(samples))
    vocabulary = kmeans(samples, k, conf["iterations"], rng)
    histograms = {}
    for name in tqdm(sorted(set(db_names) | set(names)), desc="bag of words"):
        words = assign_words(unit_descriptors(features, name), vocabulary)
        histograms[name] = np.bincount(words, minlength=k).astype(np.float64)
    doc_freq = sum((histograms[n] > 0).astype(np.float64) for n in db_names)
    idf = np.log(len(db_names) / np.maximum(doc_freq, 1.0))
    out = {}
    for name, hist in histograms.items():
        v = np.sqrt(hist / max(hist.sum(), 1.0)) * idf
        out[name] = v / max(np.linalg.norm(v), 1e-12)
    return out


def retrieval_pairs(
    features: Path,
    query_names: list[str],
    db_names: list[str],
    num_matched: int,
    conf: dict = confs["bow-rootsift"],
) -> list[tuple[str, str]]:
    """Top-`num_matched` database images per query by bag-of-words similarity."""
    desc = bow_descriptors(features, db_names, query_names, conf)
    db = np.stack([desc[n] for n in db_names])
    pairs = []
    for q in query_names:
        sim = db @ desc[q]
        order = np.lexsort((np.arange(len(db_names)), -sim))[:num_matched]
        pairs += [(q, db_names[j]) for j in order]
    return pairs


def pairs_from_file(
    path: Path, query_names: list[str], db_names: list[str], num_matched: int | None = None
) -> list[tuple[str, str]]:
    """The pairs of a given retrieval file between our queries and database images
    (the first `num_matched` per query when given); queries it lacks are reported."""
    queries, db = set(query_names), set(db_names)
    per_query: dict[str, list[str]] = {}
    for a, b in parse_pairs(path):
        if a in queries and b in db:
            per_query.setdefault(a, []).append(b)
    missing = [q for q in query_names if q not in per_query]
    if missing:
        logger.warning("%s has no pairs for %d queries, e.g. %s.", path, len(missing), missing[0])
    return [(q, d) for q in query_names for d in per_query.get(q, [])[:num_matched]]


def no_pairs_message(query_names, db_names, pairs_file) -> str:
    if query_names is None:
        return "No covisibility pairs: the reference model has no two images that see the same points."
    if pairs_file is None:
        return f"No retrieval pairs for the {len(query_names)} queries and {len(db_names)} database images."
    first = next(iter(parse_pairs(pairs_file)), None)
    return (
        f"{pairs_file} has no pair between the {len(query_names)} queries (e.g. {query_names[:1]}) "
        f"and the {len(db_names)} database images (e.g. {db_names[:1]}); its first pair is {first}: "
        "its image names must be the dataset's (same folders, e.g. query/day/... and db/...)."
    )


def retrieval_recall(pairs: list[tuple[str, str]], overlapping: dict[str, set[str]]) -> float:
    """Mean over queries of the fraction of their overlapping database images retrieved."""
    retrieved: dict[str, set[str]] = {}
    for q, d in pairs:
        retrieved.setdefault(q, set()).add(d)
    scores = [len(retrieved.get(q, set()) & ov) / len(ov) for q, ov in overlapping.items() if ov]
    return float(np.mean(scores)) if scores else float("nan")


def main(
    output: Path,
    num_matched: int,
    model: Path | pycolmap.Reconstruction | None = None,
    features: Path | None = None,
    query_names: list[str] | None = None,
    db_names: list[str] | None = None,
    pairs_file: Path | None = None,
    conf: dict = confs["bow-rootsift"],
) -> Path:
    """Covisibility pairs of `model` (no `query_names`), or retrieval pairs of the queries
    against `db_names` from `pairs_file` or, without one, bag of words on `features`.
    An existing `output` is kept (delete it to recompute); no pair at all is an error, so
    that an empty file is never kept."""
    output = Path(output)
    check_positive_int(num_matched, "num_matched")
    if output.exists():
        logger.info("Pairs %s exist, kept.", output)
        return output
    if query_names is None:
        if model is None:
            raise ValueError("covisibility pairs need a reference model")
        rec = model if isinstance(model, pycolmap.Reconstruction) else read_model(model)
        pairs = reference_pairs(rec, num_matched)
    elif pairs_file is not None:
        pairs = pairs_from_file(pairs_file, query_names, db_names, num_matched)
    else:
        if features is None:
            raise ValueError("retrieval without a pairs file needs the features")
        pairs = retrieval_pairs(features, query_names, db_names, num_matched, conf)
    if not pairs:
        raise ValueError(no_pairs_message(query_names, db_names, pairs_file))
    write_pairs(pairs, output)
    logger.info("Wrote %d pairs to %s.", len(pairs), output)
    return output


def _image_names(features: Path, prefix: str) -> list[str]:
    return [n for n in list_h5_names(features) if n.startswith(prefix)]


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.pairs", __doc__)
    parser.add_argument("--output", type=Path, required=True, help="the pairs file to write")
    parser.add_argument("--num_matched", type=positive_int, required=True, help="pairs per image")
    parser.add_argument("--model", type=Path, help="COLMAP model: covisibility pairs")
    parser.add_argument("--features", type=Path, help="features.h5: retrieval of query/* against db/*")
    parser.add_argument("--pairs", type=Path, help="given retrieval pairs to filter (with --features)")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.pairs` with these arguments."""
    args = parser().parse_args(argv)
    if args.model is not None:
        main(args.output, args.num_matched, model=args.model)
    else:
        if args.features is None:
            raise ValueError("give --model (covisibility) or --features (retrieval)")
        main(
            args.output,
            args.num_matched,
            features=args.features,
            query_names=_image_names(args.features, "query/"),
            db_names=_image_names(args.features, "db/"),
            pairs_file=args.pairs,
        )


if __name__ == "__main__":
    sys.exit(cli())
