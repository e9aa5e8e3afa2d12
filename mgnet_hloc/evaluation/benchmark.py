"""Inference speed of MGNet and of matching end to end.

    python -m mgnet_hloc.evaluation.benchmark [--device cpu|cuda] [--sizes 1000 2048 4096] [--repeats 5] \\
        [--strecha path/to/strecha/fountain-P11 [--other_weights other.pt ...]]
    python -m mgnet_hloc.evaluation.benchmark --profile [--strecha ...]   # where the time goes
    python -m mgnet_hloc.evaluation.benchmark --compare_plain   # the fast beside the plain implementation
    python -m mgnet_hloc.evaluation.benchmark --training configs/train-cpu-real-ratio.json  # steps per second
    python -m mgnet_hloc.evaluation.benchmark --compile   # torch.compile beside the eager network
    python -m mgnet_hloc.evaluation.benchmark --colmap_images DIR   # colmap_db beside COLMAP's verification

--device: CUDA when available, else the CPU. One run prints: a 10-GFLOP matrix product in
fp32 and in the reduced precision (bf16 on the CPU and on CUDA cards that have it, else fp16)
as yardsticks of the machine; then, for each N, milliseconds per pair and pairs per second of
NN-mutual on two images of N random descriptors and of MGNet (default weights) for one pair
in fp32, one pair in reduced precision and batches of B = 8 and 32 pairs in the precision that
match_features uses ("auto"; on CUDA also B = 32 in the reduced precision); then, with --strecha
path/to/strecha/fountain-P11 (SIFT 4096 extracted into --export_dir if missing), on its 27
pairs i-(i+1..i+3): the share of matches whose keep / reject decision in reduced precision and
in a batch equals fp32 alone, and the end-to-end milliseconds per pair of match_features with
"mgnet" beside "AdaLAM", "NN-mutual" alone and "mgnet+adalam", and "mgnet" with each --other_weights
file (the time they add). Times are medians of --repeats after a warm-up. --profile prints and
writes profile.json: the network's blocks and torch operators at the first of --sizes in fp32
and the reduced precision (mgnet_hloc.evaluation.profiling), with --strecha the stages of matching the
scene's pairs with "mgnet" beside "NN-mutual". --compare_plain prints, per N, the fast and
the plain implementation (edge features [f_i || f_i - f_j] materialised for all k
neighbours, batch norms as modules, the N x N global adjacency built) with peak memory and
their largest output difference; each CPU measurement runs in a fresh process so that its
peak resident memory is its own; on CUDA, peak memory is torch.cuda.max_memory_allocated.
--training CONFIG prints training steps per second (forward, loss, backward, Adam) of the
config's network, batch size and N in fp32 and under bf16 autocast, on the same batches of
synthetic pairs, with the loss of each. --compile prints, per N, the network compiled with
torch.compile (dynamic shapes) beside the eager one, both in reduced precision: milliseconds
per pair, the seconds the first call of each N took (compilation), and the share of keep /
reject decisions equal to fp32 eager. --colmap_images DIR prints, for a COLMAP user's
database of DIR (COLMAP's default SIFT, every pair matched), the seconds of COLMAP's
matching and of its geometric verification beside those of colmap_db's filter of the same
matches (--colmap_confs) and of the verification of the kept ones.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Sequence
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import DEFAULT_WEIGHTS, load_model, resolve_device
from ..cli import DEVICE_HELP, entry_point, make_parser
from ..model import MGNet

IMPLEMENTATIONS = ("fast", "plain")
MODULE = "mgnet_hloc.evaluation.benchmark"  # `python -m MODULE`: the workers' command, the parser's name


def make_inputs(n: int, b: int = 1, seed: int = 0, channels: int = 4) -> torch.Tensor:
    """B pairs of N correspondences in normalized coordinates, then channels - 4 side
    inputs uniform in [0, 1] (stand-ins for the weights' side information)."""
    generator = torch.Generator().manual_seed(seed)
    corr = torch.randn(b, n, 4, generator=generator) * 0.5
    return torch.cat([corr, torch.rand(b, n, channels - 4, generator=generator)], -1)


def make_model(implementation: str, device: torch.device) -> MGNet:
    torch.manual_seed(0)
    return MGNet({"implementation": implementation}).eval().to(device)


def measure(n: int, implementation: str, device: str, repeats: int) -> dict:
    """Time and peak memory of one (N, implementation, device) case, in this process."""
    dev = resolve_device(device)
    model = make_model(implementation, dev)
    x = make_inputs(n).to(dev)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    with torch.no_grad():
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
            base = torch.cuda.memory_allocated(dev)
        for i in range(repeats + 2):  # the first two runs are a warm-up
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            start = time.perf_counter()
            out = model(x)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            if i > 1:
                times.append(1000 * (time.perf_counter() - start))
    if dev.type == "cuda":
        peak_mb = (torch.cuda.max_memory_allocated(dev) - base) / 2**20
    else:  # ru_maxrss is in KiB on Linux: growth of the peak over model + inputs
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024
    return {
        "ms": statistics.median(times),
        "peak_mb": peak_mb,
        "logits": out["logits"][-1].cpu().tolist(),
        "scores": out["scores"].cpu().tolist(),
    }


def measure_in_subprocess(n: int, implementation: str, device: str, repeats: int) -> dict:
    cmd = [sys.executable, "-m", MODULE, "--worker", str(n), implementation, device, str(repeats)]
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.splitlines()[-1])


MEMORY_ENTRIES = ("filter_matches", "MGNetMatcher")


def synthetic_features(n: int, seed: int = 0, dim: int = 128) -> list[dict]:
    """Two images' features as HLoc's SIFT writes them, n keypoints each (1600 x 1200):
    image 1 sees image 0's keypoints under a similarity (scale 1.1, 10 degrees) with 1 px
    noise, its descriptors image 0's permuted with noise, so most nearest neighbours are mutual."""
    rng = np.random.default_rng(seed)
    kpts0 = rng.uniform([0, 0], [1600, 1200], (n, 2))
    angle = np.deg2rad(10.0)
    rotation = 1.1 * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    order = rng.permutation(n)
    kpts1 = ((kpts0 - [800, 600]) @ rotation.T + [800, 600] + rng.normal(0, 1, (n, 2)))[order]
    desc0 = rng.normal(size=(dim, n))
    desc1 = desc0[:, order] + 0.2 * rng.normal(size=(dim, n))
    scales0, oris0 = rng.uniform(1, 8, n), rng.uniform(0, 360, n)
    feats = []
    for kpts, desc, scales, oris in (
        (kpts0, desc0, scales0, oris0),
        (kpts1, desc1, 1.1 * scales0[order], oris0[order] + 10),
    ):
        feats.append(
            {
                "keypoints": np.clip(kpts, 0, [1599, 1199]).astype(np.float32),
                "descriptors": (desc / np.linalg.norm(desc, axis=0)).astype(np.float32),
                "scales": scales.astype(np.float32),
                "oris": np.mod(oris, 360).astype(np.float32),
                "image_size": np.array([1600, 1200]),
            }
        )
    return feats


def peak_memory(n: int, entry: str) -> dict:
    """In this process: a synthetic pair's features (synthetic_features) through `entry` to
    the kept matches, every side input of the default weights built on the way
    (filter_matches on the mutual nearest neighbours, or MGNetMatcher's forward) -> N, entry,
    the kept matches, the peak resident memory in MB before (the model loaded) and after, and
    the seconds it took."""
    from ..filter import filter_matches
    from ..matcher import MGNetMatcher
    from ..nearest_neighbor import match_nearest_neighbor

    matcher = MGNetMatcher({"device": "cpu"})
    feats = synthetic_features(n)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    start = time.perf_counter()
    if entry == "filter_matches":
        matches = match_nearest_neighbor(feats[0]["descriptors"], feats[1]["descriptors"], mutual_check=True)
        kept = int(filter_matches(feats[0], feats[1], matches, None, None, model=matcher.model)[0].sum())
    elif entry == "MGNetMatcher":
        data = {f"{k}{i}": torch.from_numpy(np.asarray(f[k]))[None] for i, f in enumerate(feats) for k in f}
        kept = int((matcher(data)["matches0"] > -1).sum())
    else:
        raise ValueError(f"Unknown memory entry {entry!r}; known: {MEMORY_ENTRIES}")
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"N": n, "entry": entry, "kept": kept, "base_mb": before, "peak_mb": after, "seconds": seconds}


def peak_memory_in_subprocess(n: int, entry: str) -> dict:
    """peak_memory in a fresh Python process, whose peak is this pair's alone."""
    cmd = [sys.executable, "-m", MODULE, "--memory_worker", str(n), entry]
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.splitlines()[-1])


def memory(sizes: Sequence[int], export_dir: Path | None = None) -> list[dict]:
    """Peak resident memory of each entry point from features to kept matches, per N (each in
    a fresh process); printed and written to export_dir/memory.json."""
    from ..provenance import run_record

    rows, provenance = [], run_record(DEFAULT_WEIGHTS)  # the commit as the run starts
    print(f"{'N':>8} {'entry':>15} {'kept':>8} {'base MB':>8} {'peak MB':>8} {'s':>7}")
    for n in sizes:
        for entry in MEMORY_ENTRIES:
            row = peak_memory_in_subprocess(n, entry)
            rows.append(row)
            print(
                f"{n:8d} {entry:>15} {row['kept']:8d} {row['base_mb']:8.0f} {row['peak_mb']:8.0f} {row['seconds']:7.1f}"
            )
    if export_dir is not None:
        write_results(Path(export_dir) / "memory.json", {"kind": "memory", "memory": rows}, provenance=provenance)
    return rows


def reduced_dtype(device: torch.device) -> torch.dtype:
    if device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return torch.float16
    return torch.bfloat16


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median milliseconds of fn() over repeats after one warm-up call."""
    times = []
    for i in range(repeats + 1):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i:
            times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def yardstick(device: torch.device, repeats: int) -> dict:
    n = 1710  # 2 n^3 = 10.0 GFLOP
    result = {}
    for dtype in (torch.float32, reduced_dtype(device)):
        a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
        ms = timed(lambda a=a, b=b: a @ b, device, repeats)
        print(
            f"  {n}^2 matrix product ({2 * n**3 / 1e9:.1f} GFLOP) {str(dtype)[6:]:>8}: {ms:8.1f} ms = "
            f"{2 * n**3 / ms / 1e6:7.0f} GFLOP/s"
        )
        result[str(dtype)[6:]] = ms
    return result


def speed(model, device: torch.device, sizes, repeats: int) -> list[dict]:
    """ms per pair of MGNet for each N: one pair in fp32 and in the reduced precision, batches of
    8 and 32 in the precision match_features uses ("auto"; on CUDA also 32 in the reduced one),
    and beside them NN-mutual of two images of N random 128-D descriptors on the same device
    and filter_matches ("auto") from a synthetic pair's features with N keypoints per image to
    the kept matches of its mutual nearest neighbours (synthetic_features: about N)."""
    from ..filter import filter_matches
    from ..matcher import autocast_dtype, mgnet_outputs
    from ..nearest_neighbor import match_nearest_neighbor, nearest_neighbor_matches0

    auto, reduced = autocast_dtype("auto"), reduced_dtype(device)
    cases = [("fp32", 1, None), (str(reduced)[6:], 1, reduced)]
    cases += [(str(auto)[6:] if auto else "fp32", b, auto) for b in (8, 32)]
    if device.type == "cuda" and auto != reduced:
        cases.append((str(reduced)[6:], 32, reduced))
    print(f"  {'N':>5} {'':>9} {'precision':>9} {'B':>3} | {'ms/pair':>8} {'pairs/s':>8}")
    rows = []
    for n in sizes:
        generator = torch.Generator().manual_seed(n)
        desc = [torch.nn.functional.normalize(torch.randn(128, n, generator=generator), dim=0).to(device) for _ in "01"]
        timings = [("NN-mutual", "fp32", 1, timed(lambda d=desc: nearest_neighbor_matches0(*d), device, repeats))]
        feats = synthetic_features(n)
        matches = match_nearest_neighbor(feats[0]["descriptors"], feats[1]["descriptors"], mutual_check=True)
        pair = (feats[0], feats[1], matches, None, None)
        ms = timed(lambda p=pair: filter_matches(*p, model=model), device, repeats)
        timings.append(("filter_matches", str(auto)[6:] if auto else "fp32", 1, ms))
        for name, b, dtype in cases:
            corrs = list(make_inputs(n, b, channels=model.input_channels).to(device).unbind(0))
            batch_repeats = repeats if b == 1 or device.type == "cuda" else 1
            ms = timed(lambda corrs=corrs, dtype=dtype: mgnet_outputs(model, corrs, dtype), device, batch_repeats)
            timings.append(("MGNet", name, b, ms / b))
        for what, name, b, ms in timings:
            print(f"  {n:>5} {what:>9} {name:>9} {b:>3} | {ms:>8.1f} {1000 / ms:>8.1f}")
            rows.append({"N": n, "matcher": what, "precision": name, "B": b, "ms_per_pair": ms})
    return rows


def scene_pairs(scene: Path, outputs: Path) -> tuple[Path, Path, list[tuple[str, str]]]:
    """A Strecha scene's SIFT 4096 features (extracted into outputs/feats-sift-n4096.h5 if
    missing), the pairs file outputs/pairs-fountain.txt of its pairs i-(i+1..i+3), and those pairs."""
    from .. import extract_features
    from ..pairs import parse_pairs

    if not (scene / "images").is_dir():
        raise FileNotFoundError(f"Strecha scene folder {scene} has no images/ (--strecha).")
    outputs.mkdir(parents=True, exist_ok=True)
    features = outputs / "feats-sift-n4096.h5"
    if not features.exists():
        extract_features.main(extract_features.confs["sift-4096"], scene / "images", feature_path=features)
    names = sorted(p.name for p in (scene / "images").glob("*.jpg"))
    pairs_path = outputs / "pairs-fountain.txt"
    pairs_path.write_text(
        "".join(f"{a} {names[j]}\n" for i, a in enumerate(names) for j in range(i + 1, min(i + 4, len(names))))
    )
    return features, pairs_path, parse_pairs(pairs_path)


def fountain(device: torch.device, scene: Path, outputs: Path, weights: Sequence[str] = ()) -> dict:
    """Agreement of reduced precision and batches with fp32 alone, and match_features end
    to end with MGNet (default weights, then each of `weights`) beside AdaLAM and NN-mutual,
    on the 27 fountain-P11 pairs i-(i+1..i+3)."""
    from .. import logger, match_features
    from ..matcher import MGNetMatcher

    features, pairs_path, pairs = scene_pairs(scene, outputs)
    matcher = MGNetMatcher({"device": str(device)})
    dataset = match_features.FeaturePairsDataset(pairs, features, features, keys=matcher.feature_keys)
    prepared = [matcher.correspondences(dataset[i]) for i in range(len(pairs))]
    reference = [matcher.decide([p], None)[0].keep for p in prepared]
    total = sum(len(p.corr) for p in prepared)
    agreement = {}
    for what, dtype, b in (
        ("reduced precision", reduced_dtype(device), 1),
        ("fp32, B = 8", None, 8),
        ("reduced precision, B = 8", reduced_dtype(device), 8),
    ):
        order = sorted(range(len(prepared)), key=lambda i: len(prepared[i].corr))
        same = 0
        for start in range(0, len(order), b):
            group = order[start : start + b]
            for i, decision in zip(group, matcher.decide([prepared[i] for i in group], dtype)):
                same += int((decision.keep == reference[i]).sum())
        print(f"  kept / rejected as fp32 alone, {what:>24}: {same / total:.4%} of {total} matches")
        agreement[what] = same / total
    level = logger.level
    logger.setLevel("WARNING")
    runs = {name: match_features.confs[name] for name in ("NN-mutual", "AdaLAM", "mgnet", "mgnet+adalam")}
    mgnet = match_features.confs["mgnet"]
    for path in weights:
        runs[f"mgnet {Path(path).name}"] = {**mgnet, "model": {**mgnet["model"], "weights": str(path)}}
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, conf) in enumerate(list(runs.items()) * 2):  # the second run counts (warm caches)
            start = time.perf_counter()
            match_features.main(conf, pairs_path, features, matches=Path(tmp, f"{i % len(runs)}.h5"), overwrite=True)
            rates[name] = 1000 * (time.perf_counter() - start) / len(pairs)
    logger.setLevel(level)
    for name, ms in rates.items():
        print(f"  match_features {name:>9} end to end: {ms:7.1f} ms/pair = {1000 / ms:6.1f} pairs/s")
    print(f"  mgnet / NN-mutual: {rates['mgnet'] / rates['NN-mutual']:.2f}x")
    print(f"  mgnet / AdaLAM: {rates['mgnet'] / rates['AdaLAM']:.2f}x")
    for name in list(rates)[3:]:
        print(f"  {name} / mgnet: {rates[name] / rates['mgnet']:.3f}x")
    return {"scene": scene.name, "pairs": len(pairs), "matches": total, "same_as_fp32": agreement, "ms_per_pair": rates}


def main(
    device: str = "cpu",
    sizes=(1000, 2048, 4096),
    repeats: int = 5,
    outputs: Path = Path("outputs/benchmark"),
    scene: Path | None = None,
    weights: Sequence[str] = (),
):
    dev = resolve_device(device)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, device {device}"
        + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else "")
    )
    from ..provenance import run_record

    provenance = run_record(["default", *weights])  # the commit as the run starts
    print("Yardstick:")
    results = {"kind": "benchmark", "device": device, "repeats": repeats, "yardstick_ms": yardstick(dev, repeats)}
    print("MGNet, default weights, random correspondences:")
    model = load_model("default", device)
    results["mgnet"] = speed(model, dev, sizes, repeats)
    if scene is not None:
        print(f"{Path(scene).name}, pairs i-(i+1..i+3), SIFT 4096:")
        results["end_to_end"] = fountain(dev, Path(scene), Path(outputs), weights)
    write_results(Path(outputs) / "results.json", results, provenance=provenance)
    return results


def profile_run(scene: Path | None, outputs: Path, n: int = 2048, repeats: int = 5, device: str = "cpu") -> dict:
    """The network's blocks and operators at N in fp32 and in the reduced precision, and with a
    Strecha scene (fountain-P11) the stages of matching its pairs with "mgnet" beside
    "NN-mutual"."""
    from torch.utils.flop_counter import FlopCounterMode

    from .profiling import network_operators, network_regions

    dev = resolve_device(device)
    results = {"kind": "profile", "N": n, "repeats": repeats, "yardstick_ms": yardstick(dev, repeats)}
    model = load_model("default", device)
    x = make_inputs(n, channels=model.input_channels).to(dev)
    results["network"] = {}
    with torch.no_grad():
        with FlopCounterMode(display=False) as flops:
            model(x)
        results["gflop"] = flops.get_total_flops() / 1e9  # of one forward: matrix products and convolutions
        for name, dtype in {"fp32": None, "reduced": reduced_dtype(dev)}.items():
            row = network_regions(model, x, dtype, repeats)
            row["operators"] = network_operators(model, x, dtype)
            row["dtype"] = str(dtype or torch.float32)[6:]
            results["network"][name] = row
            print(f"MGNet, N = {n}, {name} ({row['dtype']}): {row['total_ms']:.1f} ms")
            for label, ms in row["regions_ms"].items():
                print(f"  {label:>40}: {ms:7.1f} ms")
    if scene is not None:
        results["match_features"] = scene_stages(Path(scene), Path(outputs), dev)
    return results


def scene_stages(scene: Path, outputs: Path, device: torch.device) -> dict:
    """matching_stages of "mgnet" and "NN-mutual" on the scene's pairs i-(i+1..i+3) (SIFT
    4096, extracted into outputs if missing), each written to an HDF5 matches file."""
    from .. import match_features
    from ..io import H5Appender, names_to_pair
    from .profiling import matching_stages

    features, _, pairs = scene_pairs(scene, outputs)
    stages = {}
    for name in ("NN-mutual", "mgnet"):
        conf = match_features.confs[name]["model"]
        matcher = match_features.build_matcher({**conf, "device": str(device)} if name == "mgnet" else conf)
        dataset = match_features.FeaturePairsDataset(
            pairs, features, features, keys=match_features.matcher_feature_keys(matcher)
        )
        path = outputs / f"profile-{name}.h5"
        path.unlink(missing_ok=True)
        matching_stages(matcher, dataset)  # warm-up: file caches, first-call costs
        with H5Appender(path) as out:
            keys = iter([names_to_pair(*pair) for pair in pairs])

            def write(pred, out=out, keys=keys):
                out.add(next(keys), {k: v.cpu().numpy() for k, v in pred.items()})

            stages[name] = matching_stages(matcher, dataset, write)
        print(f"match_features {name}, {scene.name}: {stages[name]['total_ms']:.1f} ms per pair")
        for label, ms in stages[name]["stages_ms"].items():
            print(f"  {label:>40}: {ms:7.1f} ms")
    return {"scene": scene.name, "pairs": len(pairs), "stages": stages}


def write_results(path: Path, results: dict, weights=None, provenance: dict | None = None) -> None:
    """The results with the run's provenance (machine, torch, commit, weights, command):
    `provenance`, or run_record(weights) now."""
    from ..atomic import atomic_write_text
    from ..provenance import run_record

    path.parent.mkdir(parents=True, exist_ok=True)
    record = provenance or run_record(weights)
    atomic_write_text(path, json.dumps({**results, "provenance": record}, indent=1) + "\n")
    print(f"Wrote {path}")


def colmap_database_speed(images: Path, outputs: Path, confs: Sequence[str] = ("mgnet",)) -> dict:
    """COLMAP's exhaustive matching and its geometric verification of `images` beside
    colmap_db's filter of the same matches with each conf, on torch's number of threads: the
    seconds of COLMAP's matching (verification skipped), of its verification of those
    matches (pycolmap.geometric_verification) and, per conf, of the filter and of COLMAP's
    verification of the kept matches. COLMAP's default SIFT goes into outputs/database.db;
    every database there is made anew."""
    import pycolmap

    from .. import colmap_db, match_features
    from ..atomic import atomic_path

    if not Path(images).is_dir():
        raise FileNotFoundError(f"Image folder {images} does not exist (--colmap_images).")
    threads = torch.get_num_threads()
    outputs.mkdir(parents=True, exist_ok=True)
    database, matched, verified = (outputs / f"{n}.db" for n in ("database", "matched", "verified"))
    with colmap_db.colmap_logging(verbose=False):
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = threads
        with atomic_path(database) as tmp:
            pycolmap.extract_features(tmp, images, extraction_options=extraction, device=pycolmap.Device.cpu)
        with pycolmap.Database.open(database) as db:
            if db.num_images() < 2:
                raise ValueError(
                    f"{images} holds {db.num_images()} images COLMAP can read (--colmap_images): two at least."
                )
        shutil.copyfile(database, matched)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = threads
        matching.skip_geometric_verification = True
        start = time.perf_counter()
        pycolmap.match_exhaustive(matched, matching_options=matching, device=pycolmap.Device.cpu)
        matching_s = time.perf_counter() - start
        shutil.copyfile(matched, verified)
        verification_s = colmap_db.verify_matches(verified, num_threads=threads)["verification_seconds"]
    with pycolmap.Database.open(verified) as db:
        n = db.num_images()
        colmap = {
            "matching_s": matching_s,
            "verification_s": verification_s,
            "matched_pairs": db.num_matched_image_pairs(),
            "matches": db.num_matches(),
            **colmap_db.verified_counts(db),
        }
        keypoints = db.num_keypoints()
    pairs = n * (n - 1) // 2
    print(f"  {n} images, {keypoints} keypoints, {pairs} pairs, {threads} threads")
    print(f"  COLMAP matching {matching_s:.1f} s, its verification {verification_s:.1f} s")
    filters = {}
    runs = {name: (name, name) for name in confs}
    if "mgnet" in confs:  # beside fp32 ("auto"), bf16: its speed and the decisions it changes
        mgnet = match_features.confs["mgnet"]
        runs["mgnet (bf16)"] = ({**mgnet, "model": {**mgnet["model"], "precision": "bf16"}}, "mgnet-bf16")
    for name, (conf, slug) in runs.items():
        stats = colmap_db.main(
            matched, outputs / f"matched-{slug}.db", conf, num_threads=threads, overwrite=True, name=name
        )
        filters[name] = stats
        print(
            f"  {name}: filter {stats['filter_seconds']:.1f} s "
            f"({stats['filter_seconds'] / verification_s:.2f}x COLMAP's verification), "
            f"verification of the kept {stats['verification_seconds']:.1f} s"
        )
    if "mgnet" in confs:
        putative = filters["mgnet"]["input_matches"] - filters["mgnet"]["not_nearest_neighbors"]
        changed = changed_decisions(outputs / "matched-mgnet.db", outputs / "matched-mgnet-bf16.db")
        filters["mgnet (bf16)"]["same_as_fp32"] = 1 - changed / putative
        print(f"  mgnet (bf16): {1 - changed / putative:.2%} of the {putative} keep / reject decisions as fp32")
    return {
        "kind": "colmap_db_benchmark",
        "images": n,
        "keypoints": keypoints,
        "pairs": pairs,
        "threads": threads,
        "colmap": colmap,
        "filters": filters,
    }


def changed_decisions(database0: Path, database1: Path) -> int:
    """How many matches one of two colmap_db outputs of the same putative matches keeps and
    the other does not."""
    import pycolmap

    kept = []
    for database in (database0, database1):
        with pycolmap.Database.open(database) as db:
            ids, matches = db.read_all_matches()
            kept.append({(int(i), int(a), int(b)) for i, m in zip(ids, matches) for a, b in np.asarray(m)})
    return len(kept[0] ^ kept[1])


def training_speed(config: Path, device: str = "cpu", steps: int = 10, outputs: Path | None = None) -> dict:
    """Training steps per second in fp32 and bf16 on one fixed batch, side by side; written to
    outputs/training_speed.json when `outputs` is given."""
    from ..training.data import collate_pairs
    from ..training.data.synthetic import pair_rng, sample_pair
    from ..training.losses import mgnet_loss
    from ..training.train import batch_input, default_conf, read_config

    conf = {**default_conf, **read_config(config)}
    dev = resolve_device(device)
    items = [sample_pair(pair_rng(0, i), conf["num_correspondences"]) for i in range(conf["batch_size"])]
    batch = collate_pairs(items, conf["num_correspondences"], torch.Generator().manual_seed(0))
    generator = torch.Generator().manual_seed(0)
    for key in ("ratio", "mutual"):  # synthetic pairs have no descriptors: plausible stand-ins
        batch[key] = torch.rand(batch["mask"].shape, generator=generator)
    batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
    results = {}
    print(
        f"Training steps, {Path(config).name}: batch {conf['batch_size']}, N = {conf['num_correspondences']}, "
        f"{torch.get_num_threads()} threads, {device}"
    )
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        model = MGNet(conf["model"]).to(dev).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        times = []
        for _ in range(steps + 2):
            start = time.perf_counter()
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                out = model(batch_input(model, batch))
            loss = mgnet_loss(out, batch, conf["loss"])["total"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
        rate = 1 / statistics.median(times[2:])
        results[precision] = {"steps_per_s": rate, "loss": float(loss.detach())}
        print(f"  {precision}: {rate:.2f} steps/s, loss after {steps + 2} steps {float(loss.detach()):.4f}")
    print(f"  bf16 / fp32: {results['bf16']['steps_per_s'] / results['fp32']['steps_per_s']:.2f}x")
    if outputs is not None:
        write_results(
            Path(outputs) / "training_speed.json",
            {"kind": "training_speed", "config": str(config), "steps": steps, "precisions": results},
        )
    return results


def compiled_speed(
    device: str = "cpu", sizes=(1000, 2048, 4096), repeats: int = 5, backend: str = "inductor"
) -> list[dict]:
    """torch.compile(model, dynamic=True, backend) beside the eager model, both in reduced
    precision, on random inputs with the default weights: ms per pair of the network, and the
    share of keep / reject decisions (MGNetMatcher.decide) equal to fp32 eager."""
    from ..matcher import MGNetMatcher, PreparedPair, mgnet_outputs

    dev = resolve_device(device)
    dtype = reduced_dtype(dev)
    model = load_model("default", device)
    compiled = torch.compile(model, dynamic=True, backend=backend)
    matchers = {
        name: MGNetMatcher({"device": device}, model=m) for name, m in (("eager", model), ("compiled", compiled))
    }
    print(
        f"MGNet {str(dtype)[6:]}, B = 1, torch.compile backend {backend}, {torch.get_num_threads()} threads, {device}"
    )
    print(
        f"  {'N':>5} | {'eager ms':>8} {'compiled ms':>11} {'speed-up':>8} | {'first call s':>12} | "
        "same as fp32: eager, compiled"
    )
    rows = []
    for n in sizes:
        corr = make_inputs(n, channels=model.input_channels)[0].to(dev)
        prepared = [PreparedPair(torch.zeros(n, 2, dtype=torch.long, device=dev), corr, n)]
        start = time.perf_counter()
        decisions = {"compiled": matchers["compiled"].decide(prepared, dtype)[0]}
        first_s = time.perf_counter() - start
        decisions["eager"] = matchers["eager"].decide(prepared, dtype)[0]
        reference = matchers["eager"].decide(prepared, None)[0].keep
        with torch.no_grad():
            eager_ms, compiled_ms = (
                timed(lambda m=m, c=corr: mgnet_outputs(m, [c], dtype), dev, repeats) for m in (model, compiled)
            )
        same = {k: float((d.keep == reference).float().mean()) for k, d in decisions.items()}
        row = {
            "N": n,
            "eager_ms": eager_ms,
            "compiled_ms": compiled_ms,
            "first_call_s": first_s,
            **{f"same_{k}": v for k, v in same.items()},
        }
        rows.append(row)
        print(
            f"  {n:>5} | {eager_ms:>8.1f} {compiled_ms:>11.1f} {eager_ms / compiled_ms:>7.2f}x | {first_s:>12.1f} | "
            f"{same['eager']:.2%}, {same['compiled']:.2%}"
        )
    return rows


def compare_plain(sizes=(1000, 2048, 4096), repeats: int = 5, devices=None, outputs: Path | None = None) -> list[dict]:
    """The fast and the plain implementation side by side (B = 1, fp32); the rows are written
    to outputs/compare_plain.json when `outputs` is given."""
    devices = devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    print(
        f"MGNet inference, B = 1, torch {torch.__version__}, {torch.get_num_threads()} CPU threads"
        + (f", {torch.cuda.get_device_name()}" if "cuda" in devices else "")
    )
    header = (
        f"{'device':6} {'N':>5} | {'fast ms':>8} {'plain ms':>9} {'speed-up':>8} | "
        f"{'fast MiB':>8} {'plain MiB':>9} | {'max |d logit|':>13} {'max |d score|':>13}"
    )
    print(header)
    print("-" * len(header))
    rows = []
    for device in devices:
        for n in sizes:
            run = measure_in_subprocess if device == "cpu" else measure
            fast, plain = (run(n, impl, device, repeats) for impl in IMPLEMENTATIONS)
            d_logit = (torch.tensor(fast["logits"]) - torch.tensor(plain["logits"])).abs().max().item()
            d_score = (torch.tensor(fast["scores"]) - torch.tensor(plain["scores"])).abs().max().item()
            row = {
                "device": device,
                "N": n,
                "fast_ms": fast["ms"],
                "plain_ms": plain["ms"],
                "fast_peak_mb": fast["peak_mb"],
                "plain_peak_mb": plain["peak_mb"],
                "max_logit_diff": d_logit,
                "max_score_diff": d_score,
            }
            rows.append(row)
            print(
                f"{device:6} {n:>5} | {fast['ms']:>8.1f} {plain['ms']:>9.1f} {plain['ms'] / fast['ms']:>7.2f}x | "
                f"{fast['peak_mb']:>8.0f} {plain['peak_mb']:>9.0f} | {d_logit:>13.2e} {d_score:>13.2e}"
            )
    if outputs is not None:
        write_results(Path(outputs) / "compare_plain.json", {"kind": "compare_plain", "repeats": repeats, "rows": rows})
    return rows


def parser() -> argparse.ArgumentParser:
    parser = make_parser(MODULE, __doc__)
    parser.add_argument("--device", help=DEVICE_HELP)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 2048, 4096], help="correspondences per pair")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement")
    parser.add_argument("--export_dir", type=Path, default=Path("outputs/benchmark"), help="output folder")
    parser.add_argument(
        "--strecha", type=Path, help="the Strecha fountain-P11 folder (images/): agreement and end to end"
    )
    parser.add_argument(
        "--other_weights", nargs="+", default=[], help="with --strecha: mgnet end to end with these checkpoints too"
    )
    parser.add_argument("--compare_plain", action="store_true", help="the fast beside the plain implementation")
    parser.add_argument("--training", type=Path, metavar="CONFIG", help="training steps per second, fp32 and bf16")
    parser.add_argument("--compile", action="store_true", help="torch.compile beside the eager network")
    parser.add_argument(
        "--colmap_images", type=Path, help="COLMAP's matching and verification beside colmap_db on these images"
    )
    parser.add_argument(
        "--colmap_confs", nargs="+", default=["mgnet"], help="with --colmap_images: the colmap_db confs"
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="where the time goes: the network's blocks and operators at the first of --sizes, "
        "with --strecha the stages of matching its pairs",
    )
    parser.add_argument(
        "--memory", action="store_true", help="peak memory of filter_matches and MGNetMatcher for each of --sizes"
    )
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.evaluation.benchmark` with these arguments (`--worker N IMPLEMENTATION DEVICE
    REPEATS`: one measurement in this process, printed as JSON, for `measure_in_subprocess`;
    `--memory_worker N ENTRY`: peak_memory, for `peak_memory_in_subprocess`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--worker"]:
        n, implementation, device, repeats = argv[1:5]
        print(json.dumps(measure(int(n), implementation, device, int(repeats))))
        return
    if argv[:1] == ["--memory_worker"]:
        print(json.dumps(peak_memory(int(argv[1]), argv[2])))
        return
    args = parser().parse_args(argv)
    args.device = str(resolve_device(args.device))
    if args.training:
        training_speed(args.training, args.device, args.repeats, args.export_dir)
    elif args.colmap_images:
        from ..provenance import run_record

        weights = ["default"] if any("mgnet" in c for c in args.colmap_confs) else None
        provenance = run_record(weights)  # the commit as the run starts
        results = colmap_database_speed(args.colmap_images, args.export_dir, args.colmap_confs)
        write_results(args.export_dir / "results.json", results, provenance=provenance)
    elif args.compile:
        compiled_speed(args.device, args.sizes, args.repeats)
    elif args.profile:
        from ..provenance import run_record

        provenance = run_record("default")  # the commit as the run starts
        results = profile_run(args.strecha, args.export_dir, args.sizes[0], args.repeats, args.device)
        write_results(args.export_dir / "profile.json", results, provenance=provenance)
    elif args.memory:
        memory(args.sizes, args.export_dir)
    elif args.compare_plain:
        compare_plain(args.sizes, args.repeats, [args.device], args.export_dir)
    else:
        main(args.device, args.sizes, args.repeats, args.export_dir, args.strecha, args.other_weights)


if __name__ == "__main__":
    sys.exit(cli())
