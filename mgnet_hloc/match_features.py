"""Match the pairs of a pairs file into matches.h5 (HLoc's layout and semantics).

Confs: "mgnet" (mutual nearest neighbours filtered by MGNet) and HLoc's baselines
"NN-ratio" (mutual + ratio 0.8), "NN-mutual" and "AdaLAM" (HLoc's "adalam": kornia's
AdalamFilter, which also reads the keypoints' scales and orientations from features.h5),
so that one run can compare them.
Like HLoc: pairs already in the matches file are skipped (unless overwrite), (a, b) and
(b, a) are matched once, keys are `names_to_pair(name0, name1)`. Features are read by
background DataLoader workers and results written by a background thread, so that the
GPU only computes. MGNet scores `batch_size` pairs at once (conf; unset: BATCH_SIZES of the
device), padded to the largest with a mask that keeps each pair's scores as alone (up to
float rounding); pairs are sorted by their number of putative matches within windows of
SORT_WINDOW batches, so that little is padded. A killed run resumes where it stopped (see
mgnet_hloc.io.H5Appender). With a Dask scheduler, chunks of CHUNK_PAIRS pairs (whole sort
windows) go to the workers (mgnet_hloc.distributed), each on its own device: the matches
equal a single-process run's with the same batch size.
A pair whose input is unusable (NaN / inf keypoints or descriptors, keypoints far outside
the image or the camera's field of view) is skipped with a warning naming it and counted in
the final summary; nothing is written for it, so a re-run tries it again.
"""

from __future__ import annotations

import argparse
import json
import os
import pprint
import queue
import sys
import threading
import time
from collections import OrderedDict
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from . import logger
from . import validation
from .cli import DEVICE_HELP, entry_point, make_parser
from .io import (
    H5Appender,
    check_feature_keys,
    check_pair_keys,
    list_h5_names,
    matches_for_writing,
    names_to_pair,
    names_to_pair_old,
    open_h5,
    read_features,
)
from .matcher import MGNetMatcher, size_batches
from .matchers import build_matcher, check_model_conf, confs
from .nearest_neighbor import is_binary
from .pairs import parse_pairs, unique_pairs

FLUSH_ITEMS = 256  # pairs per part file: at most this many are recomputed after a kill,
FLUSH_SECONDS = 10.0  # or this many seconds of matching (also while a slow pair runs)
NUM_WORKERS = min(4, os.cpu_count() or 1)  # feature-loading processes
CACHE_IMAGES = 32  # features kept per loader worker (pairs files group pairs by query)
# MGNet pairs per batch when the conf has no batch_size: on the CPU a padded batch of real
# pairs is no faster per pair than one pair (docs/benchmarks.md); a GPU needs many.
BATCH_SIZES = {"cpu": 1, "cuda": 32}
SORT_WINDOW = 4  # batches whose pairs are sorted by size together
CHUNK_PAIRS = 256  # at most this many pairs per task on a Dask cluster
_models: dict[str, torch.nn.Module] = {}  # a Dask worker's matcher, built on its first chunk


def matcher_feature_keys(model: torch.nn.Module) -> tuple[str, ...]:
    """The features.h5 datasets a matcher reads: its `feature_keys` where it lists them
    (MGNetMatcher: also what its weights' side inputs are built from), else HLoc's basics."""
    return getattr(model, "feature_keys", FeaturePairsDataset.KEYS)


class FeaturePairsDataset(torch.utils.data.Dataset):
    """Features of each pair as HLoc's matchers receive them (without the batch axis),
    plus intrinsics0/1 where the mapping has the image. Files are opened per worker.
    keys: the features.h5 datasets read (a matcher's `feature_keys`; default KEYS)."""

    KEYS = ("keypoints", "descriptors", "image_size")

    def __init__(self, pairs, feature_path_q: Path, feature_path_ref: Path, intrinsics=None, keys=KEYS):
        self.pairs, self.paths = pairs, (Path(feature_path_q), Path(feature_path_ref))
        self.keys = tuple(keys)
        self.intrinsics = intrinsics or {}
        self.files: dict[Path, h5py.File] = {}
        self.cache: OrderedDict = OrderedDict()

    def __len__(self):
        return len(self.pairs)

    def _features(self, path: Path, name: str) -> dict[str, torch.Tensor]:
        if (path, name) not in self.cache:
            if path not in self.files:
                self.files[path] = open_h5(path)
            feats = read_features(self.files[path], name, self.keys)
            # float32, but packed binary descriptors (uint8: ORB) as stored: matched by Hamming distance
            self.cache[(path, name)] = {
                k: torch.from_numpy(feats[k])
                if k == "descriptors" and is_binary(feats[k])
                else torch.from_numpy(feats[k]).float()
                for k in self.keys
            }
            if len(self.cache) > CACHE_IMAGES:
                self.cache.popitem(last=False)
        return self.cache[(path, name)]

    def __getitem__(self, idx):
        data = {}
        for i, (name, path) in enumerate(zip(self.pairs[idx], self.paths)):
            for k, v in self._features(path, name).items():
                data[f"{k}{i}"] = v
            if name in self.intrinsics:
                data[f"intrinsics{i}"] = torch.as_tensor(np.asarray(self.intrinsics[name]), dtype=torch.float64)
        return data

    def __getstate__(self):  # workers open their own file handles
        return {**self.__dict__, "files": {}, "cache": OrderedDict()}


def find_unique_new_pairs(pairs, done: set[str], overwrite: bool = False) -> list[tuple[str, str]]:
    """Each unordered pair once, without those whose key (any of HLoc's four forms) is in
    `done` unless overwrite; a pair stored reversed is redone in the stored orientation, so
    that overwriting never leaves both (a, b) and (b, a)."""
    todo = []
    for a, b in unique_pairs(pairs):
        if names_to_pair(b, a) in done and names_to_pair(a, b) not in done:
            a, b = b, a
        keys = {names_to_pair(a, b), names_to_pair(b, a), names_to_pair_old(a, b), names_to_pair_old(b, a)}
        if overwrite or not keys & done:
            todo.append((a, b))
    return todo


def check_pairs_have_features(pairs, feature_path_q: Path, feature_path_ref: Path):
    """Fail before matching if a pair names an image missing from the features."""
    names_q = set(list_h5_names(feature_path_q))
    names_r = names_q if feature_path_ref == feature_path_q else set(list_h5_names(feature_path_ref))
    missing = [(p, p[0], feature_path_q) for p in pairs if p[0] not in names_q]
    missing += [(p, p[1], feature_path_ref) for p in pairs if p[1] not in names_r]
    if missing:
        lines = [f"image {name!r} of pair {pair} is not in {path}" for pair, name, path in missing[:5]]
        raise ValueError(
            f"{len(missing)} pair(s) name images without features: "
            + "; ".join(lines)
            + (" ..." if len(missing) > 5 else "")
        )


def _images_per_file(pairs, feature_path_q: Path, feature_path_ref: Path) -> dict[Path, list[str]]:
    """{features file: the names of the pairs' images read from it}."""
    names: dict[Path, set[str]] = {}
    for pair in pairs:
        for name, path in zip(pair, (feature_path_q, feature_path_ref)):
            names.setdefault(Path(path), set()).add(name)
    return {path: sorted(n) for path, n in names.items()}


def main(
    conf: dict,
    pairs: Path,
    features: Path | str,
    export_dir: Path | None = None,
    matches: Path | None = None,
    features_ref: Path | None = None,
    overwrite: bool = False,
    intrinsics: dict | None = None,
    scheduler=None,
) -> Path:
    """Match the pairs of `pairs` with conf; returns the matches file.

    features: a features.h5 path (then `matches` is required) or a features name in
    export_dir (then matches default to export_dir/{features}_{conf output}_{pairs stem}.h5,
    as in HLoc). features_ref: features of the second image of each pair (default:
    features). intrinsics: optional {image name: 3x3 K} used to normalize keypoints
    (others use the pinhole guessed from the image size). scheduler: chunks of pairs on a
    Dask cluster (mgnet_hloc.distributed.client: an address, "local:N" or a Client).
    """
    pairs = Path(pairs)
    if isinstance(features, Path) or Path(features).exists():
        features_q = Path(features)
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
    else:
        if export_dir is None:
            raise ValueError(f"Provide an export_dir if features is not a file path: {features}.")
        features_q = Path(export_dir, features + ".h5")
        if matches is None:
            matches = Path(export_dir, f"{features}_{conf['output']}_{pairs.stem}.h5")
    features_ref = features_q if features_ref is None else Path(features_ref)
    match_from_paths(conf, pairs, Path(matches), features_q, features_ref, overwrite, intrinsics, scheduler)
    return Path(matches)


@torch.no_grad()
def match_from_paths(
    conf,
    pairs_path: Path,
    match_path: Path,
    feature_path_q: Path,
    feature_path_ref: Path,
    overwrite: bool = False,
    intrinsics=None,
    scheduler=None,
):
    check_model_conf(conf["model"])  # a misspelt option is an error also where nothing is left to match
    for path, what in ((feature_path_q, "Query"), (feature_path_ref, "Reference")):
        if not Path(path).exists():
            raise FileNotFoundError(f"{what} feature file {path} does not exist.")
    all_pairs = parse_pairs(pairs_path)
    check_pair_keys(all_pairs, pairs_path)
    if intrinsics is not None:
        intrinsics = {name: validation.intrinsics(K, f"of image {name!r}") for name, K in intrinsics.items()}
    logger.info(f"Matching local features with configuration:\n{pprint.pformat(conf)}")
    with H5Appender(match_path, flush_items=FLUSH_ITEMS, flush_seconds=FLUSH_SECONDS) as out:
        pairs = find_unique_new_pairs(all_pairs, out.keys(), overwrite)
        if not pairs:
            logger.info("Skipping the matching: all pairs are in %s.", match_path)
            return
        check_pairs_have_features(pairs, feature_path_q, feature_path_ref)
        model = build_matcher(conf["model"])
        extra_keys = [k for k in matcher_feature_keys(model) if k not in FeaturePairsDataset.KEYS]
        if extra_keys:
            for path, names in _images_per_file(pairs, feature_path_q, feature_path_ref).items():
                check_feature_keys(path, names, extra_keys, f"matcher {conf['model']['name']!r}")
        if intrinsics is not None:
            guessed = sorted({n for pair in pairs for n in pair} - set(intrinsics))
            if guessed:
                logger.warning(
                    f"No intrinsics for {len(guessed)} image(s) (e.g. {', '.join(guessed[:3])}): "
                    "their keypoints are normalized with the pinhole guessed from the image size."
                )
        if conf.get("batch_size") is not None and conf["batch_size"] < 1:
            raise ValueError(f"batch_size must be at least 1, not {conf['batch_size']}.")
        if scheduler is None:
            device, batch_size = _device_and_batch_size(model, conf)
            _run(
                model,
                device,
                pairs,
                out,
                FeaturePairsDataset(pairs, feature_path_q, feature_path_ref, intrinsics, matcher_feature_keys(model)),
                batch_size,
            )
            return
        _match_distributed(conf, pairs, feature_path_q, feature_path_ref, match_path, intrinsics, scheduler)


def _match_distributed(conf, pairs, feature_path_q, feature_path_ref, match_path, intrinsics, scheduler) -> None:
    """match_from_paths on the workers of a Dask scheduler: chunks of pairs, each matched
    by match_chunk into a part file of match_path."""
    from . import distributed

    # chunks of whole sort windows (of the largest default batch when the conf has none,
    # a worker choosing its own), so that a worker batches as a single process would
    window = (
        1
        if conf["model"].get("name") != "mgnet"
        else SORT_WINDOW * (conf.get("batch_size") or max(BATCH_SIZES.values()))
    )
    start = time.time()
    with distributed.client(scheduler) as client:
        size = distributed.chunk_size(client, len(pairs), CHUNK_PAIRS, window)
        tasks = [
            (
                conf,
                chunk,
                feature_path_q,
                feature_path_ref,
                match_path,
                None if intrinsics is None else {n: intrinsics[n] for p in chunk for n in p if n in intrinsics},
            )
            for chunk in distributed.chunks(pairs, size)
        ]
        stats = distributed.run_tasks(client, match_chunk, tasks, "pair chunks")
    done, elapsed = sum(s["done"] for s in stats), time.time() - start
    skipped = [p for s in stats for p in s["skipped"]]
    logger.info(
        f"Matched {done} pairs in {elapsed:.1f} s ({done / max(elapsed, 1e-9):.1f} pairs/s) on "
        f"{len({s['device'] for s in stats})} kind(s) of device ({', '.join(sorted({s['device'] for s in stats}))})"
        + (f"; {len(skipped)} pair(s) skipped for bad input, e.g. {skipped[0]}" if skipped else "")
        + "."
    )


def _device_and_batch_size(model: torch.nn.Module, conf: dict) -> tuple[torch.device, int]:
    """The matcher's device (MGNet sits on its conf's; NN follows CUDA's availability) and
    the MGNet pairs per batch (conf, else BATCH_SIZES of the device; 1 for NN)."""
    params = list(model.parameters())
    device = params[0].device if params else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(model, MGNetMatcher):
        return device, 1
    return device, conf.get("batch_size") or BATCH_SIZES.get(device.type, 1)


@torch.no_grad()
def match_chunk(
    conf: dict,
    pairs: list[tuple[str, str]],
    feature_path_q: Path,
    feature_path_ref: Path,
    match_path: Path,
    intrinsics: dict | None = None,
) -> dict:
    """A Dask worker's task: match `pairs` (new, checked by the owner of the run) on this
    worker's device into one part file of `match_path` (merged by the owner); returns the
    counts of _run."""
    key = json.dumps(conf["model"], sort_keys=True, default=str)
    if key not in _models:
        _models.clear()
        _models[key] = build_matcher(conf["model"])
    model = _models[key]
    device, batch_size = _device_and_batch_size(model, conf)
    with H5Appender(match_path, flush_items=len(pairs) + 1, flush_seconds=float("inf"), merge=False) as out:
        stats = _run(
            model,
            device,
            pairs,
            out,
            FeaturePairsDataset(pairs, feature_path_q, feature_path_ref, intrinsics, matcher_feature_keys(model)),
            batch_size,
            num_workers=0,
        )  # a Dask worker process may not start others
    return {**stats, "device": str(device)}


def _score_window(model: MGNetMatcher, prepared: list, batch_size: int):
    """[((name0, name1), MGNetMatcher.correspondences of the pair)] -> [((name0, name1),
    output)]: MGNet on batches of pairs sorted by their number of matches."""
    for indices in size_batches([len(p.corr) for _, p in prepared], batch_size):
        batch = [prepared[i] for i in indices]
        try:
            decisions = model.decide([p for _, p in batch])
        except Exception as error:
            names = ", ".join(f"({a}, {b})" for (a, b), _ in batch)
            raise RuntimeError(f"Matching the batch of pairs {names} failed: {error}") from error
        for (pair, p), decision in zip(batch, decisions):
            yield pair, model.select(p, decision)


def _run(
    model,
    device,
    pairs,
    out: H5Appender,
    dataset: FeaturePairsDataset,
    batch_size: int = 1,
    num_workers: int | None = None,
) -> dict:
    """Loader workers (NUM_WORKERS unless given) -> model on device (batch_size > 1:
    MGNetMatcher's pairs in batches) -> writer thread; the writer's results are kept (flushed
    and merged) even when an error or an interrupt stops the loop. Returns the number of
    pairs `done` and the pairs `skipped` for bad input."""
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=1,
        shuffle=False,
        num_workers=NUM_WORKERS if num_workers is None else num_workers,
        pin_memory=device.type == "cuda",
    )
    results: queue.Queue = queue.Queue(maxsize=64)
    errors: list[BaseException] = []
    empty: set[str] = set()
    skipped: list[tuple[str, str]] = []
    writer = threading.Thread(target=_write_results, args=(results, out, errors), daemon=True)
    writer.start()
    start = time.time()
    done = 0
    window: list = []

    def put(pair, pred):
        nonlocal done
        results.put((names_to_pair(*pair), pred["matches0"], pred["matching_scores0"]))
        done += 1
        if errors:
            raise errors[0]

    try:
        for (name0, name1), data in tqdm(zip(pairs, loader), total=len(pairs), smoothing=0.1):
            for i, name in enumerate((name0, name1)):
                if data[f"keypoints{i}"].shape[1] == 0 and name not in empty:
                    empty.add(name)
                    logger.warning(f"Image {name} has no keypoints: its pairs get no matches.")
            data = {k: v.to(device, non_blocking=True) for k, v in data.items()}
            try:
                validation.pair_features(data)
                if batch_size > 1:  # putative matches now, MGNet once the window is full
                    window.append(((name0, name1), model.correspondences({k: v[0] for k, v in data.items()})))
                    if len(window) == batch_size * SORT_WINDOW:
                        for pair, pred in _score_window(model, window, batch_size):
                            put(pair, pred)
                        window = []
                    continue
                pred = model(data)
            except validation.BadInputError as error:  # one bad pair does not stop the run
                logger.warning(f"Pair ({name0}, {name1}) skipped, nothing written for it: {error}")
                skipped.append((name0, name1))
                continue
            except Exception as error:
                raise RuntimeError(f"Matching pair ({name0}, {name1}) failed: {error}") from error
            put((name0, name1), {k: v[0] for k, v in pred.items()})
        for pair, pred in _score_window(model, window, batch_size) if window else ():
            put(pair, pred)
    finally:
        results.put(None)
        writer.join()
    if errors:
        raise errors[0]
    _log_run(done, time.time() - start, device, batch_size, empty, skipped)
    return {"done": done, "skipped": skipped}


def _write_results(results: queue.Queue, out: H5Appender, errors: list[BaseException]) -> None:
    """The writer thread of _run: (pair, matches0, scores0) items from `results` into `out`
    until None, flushing when due also while no result comes; errors go to `errors`."""
    while True:
        try:
            item = results.get(timeout=FLUSH_SECONDS / 4)
        except queue.Empty:  # a slow pair: the results before it are flushed on time
            item = ()
        if item is None:
            break
        try:
            if item:
                pair, matches0, scores0 = item
                out.add(pair, matches_for_writing(matches0.cpu().numpy(), scores0.cpu().numpy(), pair))
            else:
                out.flush_if_due()
        except BaseException as error:  # reported by the main thread
            errors.append(error)


def _log_run(done: int, elapsed: float, device, batch_size: int, empty: set[str], skipped: list) -> None:
    """One line on a finished _run: pairs, time, device, images without keypoints, skipped pairs."""
    logger.info(
        f"Matched {done} pairs in {elapsed:.1f} s ({done / max(elapsed, 1e-9):.1f} pairs/s) "
        f"on {device}"
        + (f", {batch_size} pairs per batch" if batch_size > 1 else "")
        + (f"; {len(empty)} image(s) without keypoints" if empty else "")
        + (
            f"; {len(skipped)} pair(s) skipped for bad input, e.g. {skipped[0]} (not written: "
            "fix their features and re-run to match them)"
            if skipped
            else ""
        )
        + "."
    )


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.match_features", __doc__)
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file: two image names a line")
    parser.add_argument("--export_dir", type=Path, help="output folder; with it --features may be a name in it")
    parser.add_argument(
        "--features",
        type=str,
        default="feats-sift-n4096",
        help="features file: a path, or the stem of EXPORT_DIR/FEATURES.h5 (as in HLoc)",
    )
    parser.add_argument("--matches", type=Path, help="matches file (default: named after the inputs in --export_dir)")
    parser.add_argument("--features_ref", type=Path, help="features of each pair's second image (default: --features)")
    parser.add_argument("--conf", default="mgnet", choices=list(confs), help="matcher conf")
    parser.add_argument(
        "--weights", help="MGNet's weights: a checkpoint path, 'default' or 'none' (untrained; default: the conf's)"
    )
    parser.add_argument("--batch_size", type=int, help="MGNet pairs per batch (default: by device)")
    parser.add_argument("--device", help=DEVICE_HELP)
    parser.add_argument(
        "--precision", choices=["auto", "fp32", "bf16", "fp16"], help="MGNet's precision (default: the conf's, auto)"
    )
    parser.add_argument("--overwrite", action="store_true", help="match pairs already in the matches file again")
    parser.add_argument(
        "--scheduler",
        help="a Dask scheduler's address (tcp://host:8786) or local:N "
        "(N local worker processes): chunks of pairs go to its workers",
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.match_features` with these arguments."""
    args = parser().parse_args(argv)
    conf = confs[args.conf]
    if args.weights is not None:
        conf = {**conf, "model": {**conf["model"], "weights": None if args.weights == "none" else args.weights}}
    if args.precision:
        conf = {**conf, "model": {**conf["model"], "precision": args.precision}}
    if args.device and conf["model"]["name"] == "mgnet":
        conf = {**conf, "model": {**conf["model"], "device": args.device}}
    if args.batch_size:
        conf = {**conf, "batch_size": args.batch_size}
    main(
        conf,
        args.pairs,
        args.features,
        args.export_dir,
        args.matches,
        args.features_ref,
        args.overwrite,
        scheduler=args.scheduler,
    )


if __name__ == "__main__":
    sys.exit(cli())
