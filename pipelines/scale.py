"""Cost of every stage of pipelines.aachen against the size of the map, extrapolated to Aachen.

`python -m pipelines.scale --sizes 25 50 100 --export_dir outputs/scale` makes, for each size, a
street scene in Aachen v1.0's layout (blocks of the demo's textured planes side by side,
cameras walking along them at constant density, queries in Aachen's proportion: 922 per
4,328 database images, half day, half night; rendered by pipelines.demo at low resolution),
runs the whole pipeline on it (pipelines.aachen.run: extraction, covisibility pairs,
retrieval, matching, triangulation, localization, evaluation) with each matcher and prints
per stage: wall time, peak memory, output size and its count of work items (images, pairs,
queries), the growth exponent b of time ~ items^b fitted across the sizes, and the
extrapolation to Aachen v1.0 and v1.1. Writes scale.json and scale.png (time per stage
against size) into --export_dir.

Extrapolation: each stage's time at the largest size measured, times (Aachen's items /
measured items)^max(b, 1), at the benchmark's resolution. Full-resolution columns (Aachen's
1600 px, 4,096 keypoints) scale extraction by the cost of one 1600 x 1200 image and matching
by the cost of one pair at 4,096 keypoints, both measured in the same run (calibration), and
triangulation and localization by the ratio of keypoints per image. On one GPU: matching
at --gpu_pairs_per_s (what `python -m mgnet_hloc.evaluation.benchmark --device cuda` prints for
match_features end to end), the other stages as on this CPU.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import sys
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pycolmap

from mgnet_hloc import extract_features, logger, match_features
from mgnet_hloc.training import night
from mgnet_hloc.extract_features import write_image
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.provenance import run_record
from mgnet_hloc.validation import positive_int
from mgnet_hloc.io import H5Appender, list_h5_names, open_h5
from mgnet_hloc.pairs import parse_pairs, unique_pairs

from . import aachen, demo
from .make_aachen_like import View, spread_queries, write_layout
from .models import atomic_write_text, read_intrinsics

# Aachen's sizes: database images, queries (day + night), pairs (covisibility 20 per database
# image, retrieval 50 per query: ~130k for v1.0).
AACHEN = {
    "v1.0": {"db": 4328, "queries": 922, "num_covis": 20, "num_loc": 50},
    "v1.1": {"db": 6697, "queries": 1015, "num_covis": 20, "num_loc": 50},
}
QUERY_RATIO = 922 / 4328
BLOCK = 16.0  # metres of street per block of planes
VIEWS_PER_METRE = 1.5
confs = {
    # 256 x 192 (the demo's field of view), up to 1024 SIFT keypoints, 10 covisibility pairs per
    # database image and 10 retrieved per query (so that pairs per image are constant from 25
    # database images on).
    "default": {
        "width": 256,
        "height": 192,
        "focal": 210.0,
        "max_keypoints": 1024,
        "num_covis": 10,
        "num_loc": 10,
        "night_offset": 0.5,
        "seed": 0,
    },
}


def block_planes(block: int, seed: int) -> list[demo.Plane]:
    """The demo's back wall, ground and boxes (no side walls), shifted along x to `block`,
    textures drawn from a generator of (seed, block + 1000) (blocks start at -1)."""
    planes = demo.make_planes(np.random.default_rng([seed, block + 1000]))
    planes = [p for i, p in enumerate(planes) if i not in (1, 2)]  # side walls would close the street
    for p in planes:
        p.origin = p.origin + np.array([BLOCK * block, 0.0, 0.0])
    return planes


def make_street(num_db: int, conf: dict) -> tuple[list[View], list[int], list[View]]:
    """Views along a street (database + day queries) and night views near the day queries.
    Each view is rendered from the planes of its block and the two next to it (textures of
    at most 3 blocks in memory), so making the scene is linear in its size."""
    num_queries = max(1, round(num_db * QUERY_RATIO / 2))
    n = num_db + num_queries
    rng = np.random.default_rng(conf["seed"])
    w, h, f = conf["width"], conf["height"], conf["focal"]
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
    xs = -6.0 + np.arange(n) / VIEWS_PER_METRE
    query_idx = spread_queries(n, num_queries)
    blocks: OrderedDict[int, list] = OrderedDict()

    def planes_near(x: float) -> list:
        b = int(np.floor((x + BLOCK / 2) / BLOCK))
        out = []
        for k in (b - 1, b, b + 1):
            if k not in blocks:
                blocks[k] = block_planes(k, conf["seed"])
                if len(blocks) > 4:
                    blocks.popitem(last=False)
            out += blocks[k]
        return out

    views, night_views = [], []
    for i, x in enumerate(xs):
        planes = planes_near(x)
        center = np.array([x, rng.uniform(-0.4, 0.2), rng.uniform(-0.5, 0.5)])
        target = np.array([x + rng.uniform(-2.0, 2.0), rng.uniform(-0.5, 0.5), 10.0])
        pose = demo.look_at(center, target, rng.uniform(-4, 4))
        views.append(View(f"{i:05d}.jpg", demo.render(planes, camera, pose), camera, pose))
        if i in query_idx:
            center = center + rng.uniform(-1, 1, 3) * conf["night_offset"]
            pose = demo.look_at(center, target + rng.uniform(-1, 1, 3), rng.uniform(-8, 8))
            image = night.render(demo.render(planes, camera, pose), demo.confs["default"]["night"], rng)
            night_views.append(View(f"{i:05d}_night.jpg", image, camera, pose))
    return views, query_idx, night_views


def make_dataset(output_dir: Path, num_db: int, conf: dict) -> Path:
    """The street scene of `num_db` database images in the Aachen layout (kept if complete)."""
    if (output_dir / "ground_truth.txt").exists():
        return output_dir
    views, query_idx, night_views = make_street(num_db, conf)
    return write_layout(
        views,
        query_idx,
        output_dir,
        camera_name="street",
        night_conf=demo.confs["default"]["night"],
        night_views=night_views,
        seed=conf["seed"],
    )


def _children(pid: int) -> list[int]:
    out = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
    except OSError:
        pass
    return out + [d for c in out for d in _children(c)]


def _memory_kib(pid: int, field: str = "Pss", path: str = "smaps_rollup") -> int:
    """A field of /proc/PID/smaps_rollup (Pss: resident memory, pages shared with other
    processes counted pro rata) or of /proc/PID/status (VmHWM: peak resident set)."""
    try:
        with open(f"/proc/{pid}/{path}") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class StageMeter:
    """Wall time, CPU time and peak memory of each stage. CPU: user + system seconds of
    this process and its finished children (feature loaders; not Dask workers), less
    sensitive than wall time to other jobs on a shared machine. Memory: this process's peak
    resident set (reset at the start of each stage through /proc/self/clear_refs, read from
    VmHWM) plus the largest sum of its child processes' proportional set sizes (feature
    loaders, local Dask workers), sampled every 50 ms."""

    def __init__(self, record: Path | None = None):
        self.stages: dict[str, dict] = {}
        self.record = record  # where the stages measured so far are written after each

    @contextmanager
    def __call__(self, name: str):
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            logger.warning("Cannot reset the peak memory (/proc/self/clear_refs): peaks are the process's.")
        children_peak, stop = [0], threading.Event()

        def sample():
            while not stop.wait(0.05):
                children_peak[0] = max(children_peak[0], sum(_memory_kib(c) for c in _children(os.getpid())))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        start, cpu = time.perf_counter(), os.times()
        try:
            yield
        finally:
            elapsed, cpu_end = time.perf_counter() - start, os.times()
            stop.set()
            sampler.join()
            peak = _memory_kib(os.getpid(), "VmHWM", "status") + children_peak[0]
            cpu_s = sum(cpu_end[k] - cpu[k] for k in range(4))
            self.stages[name] = {"seconds": elapsed, "cpu_seconds": cpu_s, "peak_mib": peak / 1024}
            if self.record is not None:
                atomic_write_text(self.record, json.dumps(self.stages, indent=1) + "\n")


def size_of(*paths: Path) -> int:
    """Bytes on disk of files and folders."""
    total = 0
    for path in paths:
        path = Path(path)
        if path.is_file():
            total += path.stat().st_size
        elif path.is_dir():
            total += sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return total


def items_and_outputs(outputs: Path, stage: str, num_db: int, num_queries: int, conf: dict) -> tuple[str, int, list]:
    """(unit, count of work items, output paths) of a stage of a finished run."""
    kind, _, matcher = stage.partition("/")
    db_pairs = outputs / f"pairs-db-covis{conf['num_covis']}.txt"
    loc_pairs = outputs / f"pairs-query-bow{conf['num_loc']}.txt"
    run_dir = outputs / matcher
    if kind == "extraction":
        path = outputs / f"feats-sift-n{conf['max_keypoints']}.h5"
        return "images", len(list_h5_names(path)), [path]
    if kind == "covisibility":
        return "db images", num_db, [db_pairs]
    if kind == "retrieval":
        return "images", num_db + num_queries, [loc_pairs]
    if kind == "matching-db":
        return "pairs", len(unique_pairs(parse_pairs(db_pairs))), [run_dir / "matches-db.h5"]
    if kind == "triangulation":
        return "db pairs", len(unique_pairs(parse_pairs(db_pairs))), [run_dir / "sfm"]
    if kind == "matching-query":
        return "pairs", len(unique_pairs(parse_pairs(loc_pairs))), [run_dir / "matches-query.h5"]
    if kind == "localization":
        return "query pairs", len(parse_pairs(loc_pairs)), list(run_dir.glob("Aachen_*"))
    return (
        "queries",
        num_queries,
        [outputs / "report.md", outputs / "report.json", outputs / "report.png", outputs / "report_full.json"],
    )


def aachen_items(stage: str, version: str) -> int:
    """A stage's count of work items on Aachen. Pairs: the lines of the pairs files (v1.0:
    86,560 covisibility + 46,100 retrieval = 132,660, the usual ~130k), an upper bound on the
    pairs matched, since (a, b) and (b, a) are matched once (about half of the covisibility
    lines on our street)."""
    a = AACHEN[version]
    kind = stage.partition("/")[0]
    return {
        "extraction": a["db"] + a["queries"],
        "covisibility": a["db"],
        "retrieval": a["db"] + a["queries"],
        "matching-db": a["db"] * a["num_covis"],
        "triangulation": a["db"] * a["num_covis"],
        "matching-query": a["queries"] * a["num_loc"],
        "localization": a["queries"] * a["num_loc"],
        "evaluation": a["queries"],
    }[kind]


def fit_exponent(items: list[int], seconds: list[float]) -> float | None:
    """b of seconds ~ a * items^b, least squares in log-log (None below two sizes)."""
    if len(items) < 2 or len(set(items)) < 2:
        return None
    return float(np.polyfit(np.log(items), np.log(np.maximum(seconds, 1e-6)), 1)[0])


def calibrate(outputs: Path, matchers: list[str], conf: dict, weights, device, num_views: int = 6) -> dict:
    """Cost at Aachen's resolution: seconds of extraction per 1600 x 1200 street view (SIFT
    up to 4096 keypoints) and of matching per pair of such views, per matcher (all pairs of
    `num_views` neighbouring views, features loaded in this process)."""
    full = {
        **conf,
        "width": 1600,
        "height": 1200,
        "focal": 1600 * conf["focal"] / conf["width"],
        "seed": conf["seed"] + 1,
    }
    root = outputs / "calibration"
    images = root / "images"
    views, _, _ = make_street(num_views, full)
    for v in views:
        write_image(images / v.name, v.image)
    feature_conf = extract_features.confs["sift-4096"]
    feats = root / "features.h5"
    feats.unlink(missing_ok=True)
    seconds, keypoints = [], []
    with H5Appender(feats) as out:
        for v in views:
            start = time.perf_counter()
            datasets, attrs = extract_features.features_for_file(
                extract_features.read_image(images / v.name), feature_conf
            )
            seconds.append(time.perf_counter() - start)
            keypoints.append(len(datasets["keypoints"]))
            out.add(v.name, datasets, attrs)
    result = {"extraction_s_per_image": float(np.mean(seconds)), "keypoints_per_image": float(np.mean(keypoints))}
    names = sorted(v.name for v in views)
    pairs = root / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1 :]))
    num_pairs = len(names) * (len(names) - 1) // 2
    workers = match_features.NUM_WORKERS
    match_features.NUM_WORKERS = 0  # no loader start-up in so few pairs
    try:
        for name in matchers:
            matches = root / f"matches-{name}.h5"
            matches.unlink(missing_ok=True)
            start = time.perf_counter()
            match_features.main(aachen.matcher_conf(name, weights, device), pairs, feats, matches=matches)
            result[f"matching_s_per_pair/{name}"] = (time.perf_counter() - start) / num_pairs
    finally:
        match_features.NUM_WORKERS = workers
    return result


def street_feature_conf(conf: dict) -> dict:
    """The extraction conf of the street scenes: SIFT with up to conf's max_keypoints."""
    sift = extract_features.confs["sift-4096"]
    return {
        **sift,
        "output": f"feats-sift-n{conf['max_keypoints']}",
        "model": {**sift["model"], "max_keypoints": conf["max_keypoints"]},
    }


def measure_size(root: Path, num_db: int, matchers: list[str], conf: dict, weights, device, scheduler) -> dict:
    """Make the scene of `num_db` database images, run the pipeline on it, and return per
    stage seconds, peak MiB, output bytes, unit and items (a finished run is not re-run:
    its measurements are read from measurements.json)."""
    record = root / f"db{num_db}" / "measurements.json"
    if record.exists():
        return json.loads(record.read_text())
    start = time.perf_counter()
    dataset = make_dataset(root / f"db{num_db}" / "dataset", num_db, conf)
    scene_s = time.perf_counter() - start
    outputs = root / f"db{num_db}" / "outputs"
    if outputs.exists():  # an interrupted run: measure from scratch
        shutil.rmtree(outputs)
    feature_conf = street_feature_conf(conf)
    meter = StageMeter(record.with_name("stages.partial.json"))  # kept if the run is stopped
    options = aachen.AachenOptions(
        dataset,
        outputs,
        matchers,
        num_covis=conf["num_covis"],
        num_loc=conf["num_loc"],
        weights=weights,
        device=device,
        feature_conf=feature_conf,
        scheduler=scheduler,
    )
    aachen.run(options, stage=meter)
    num_queries = sum(len(read_intrinsics(q)) for q in (dataset / "queries").glob("*_with_intrinsics.txt"))
    stages = {}
    for name, m in meter.stages.items():
        unit, items, paths = items_and_outputs(outputs, name, num_db, num_queries, conf)
        stages[name] = {**m, "unit": unit, "items": items, "output_bytes": size_of(*paths)}
    features = outputs / f"feats-sift-n{conf['max_keypoints']}.h5"
    with open_h5(features) as fd:
        keypoints = float(np.mean([fd[n]["keypoints"].shape[0] for n in list_h5_names(features)]))
    result = {
        "num_db": num_db,
        "num_queries": num_queries,
        "scene_s": scene_s,
        "keypoints_per_image": keypoints,
        "stages": stages,
    }
    atomic_write_text(record, json.dumps(result, indent=1) + "\n")
    return result


def extrapolate(
    measured: list[dict], calibration: dict | None, gpu_pairs_per_s: float | None, use_wall: bool = False
) -> dict:
    """Per stage: the exponents fitted to wall and CPU time and the wall seconds extrapolated
    to each Aachen version, at the benchmark's resolution ("bench"), at full resolution on
    this CPU ("cpu") and on one GPU ("gpu"; with gpu_pairs_per_s). The growth applied is the
    CPU time's exponent (wall time's with use_wall, e.g. with Dask workers whose CPU time is
    not counted), at least 1."""
    largest = max(measured, key=lambda m: m["num_db"])
    out = {}
    for stage, last in largest["stages"].items():
        series = [m["stages"][stage] for m in measured if stage in m["stages"]]
        items = [s["items"] for s in series]
        b = fit_exponent(items, [s["seconds"] for s in series])
        b_cpu = None if use_wall else fit_exponent(items, [s["cpu_seconds"] for s in series])
        growth = max(b_cpu if b_cpu is not None else b if b is not None else 1.0, 1.0)
        kind, _, matcher = stage.partition("/")
        entry = {"exponent": b, "exponent_cpu": b_cpu, "unit": last["unit"]}
        for version in AACHEN:
            bench = last["seconds"] * (aachen_items(stage, version) / last["items"]) ** growth
            entry[version] = {"bench": bench}
            if calibration is None:
                continue
            factor = 1.0  # full resolution / benchmark resolution, per item
            if kind == "extraction":
                per_item = last["seconds"] / last["items"]
                factor = calibration["extraction_s_per_image"] / per_item
            elif kind.startswith("matching"):
                per_item = last["seconds"] / last["items"]
                factor = calibration[f"matching_s_per_pair/{matcher}"] / per_item
            elif kind in ("triangulation", "localization"):
                factor = calibration["keypoints_per_image"] / largest["keypoints_per_image"]
            entry[version]["cpu"] = bench * factor
            entry[version]["gpu"] = (
                bench * factor
                if not kind.startswith("matching")
                else aachen_items(stage, version) / gpu_pairs_per_s
                if gpu_pairs_per_s
                else None
            )
        out[stage] = entry
    return out


def hours(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return (
        f"{seconds / 3600:.1f} h"
        if seconds >= 3600
        else f"{seconds / 60:.1f} min"
        if seconds >= 60
        else f"{seconds:.1f} s"
    )


def format_report(measured: list[dict], extrapolated: dict, calibration: dict | None) -> str:
    """Markdown: per stage and size seconds / peak MiB / output MiB, exponent, Aachen."""
    sizes = [m["num_db"] for m in measured]
    stages = list(max(measured, key=lambda m: m["num_db"])["stages"])
    head = ["stage", "unit"] + [f"db {n}: s / peak MiB / out MiB (items)" for n in sizes] + ["exponent wall / cpu"]
    versions = list(AACHEN)
    kinds = ["bench", "cpu", "gpu"] if calibration else ["bench"]
    head += [f"{v} {k}" for v in versions for k in kinds]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for stage in stages:
        cells = [stage, extrapolated[stage]["unit"]]
        for m in measured:
            s = m["stages"].get(stage)
            cells.append(
                f"{s['seconds']:.2f} / {s['peak_mib']:.0f} / {s['output_bytes'] / 2**20:.2f} ({s['items']})"
                if s
                else "-"
            )
        cells.append(
            " / ".join(
                "-" if b is None else f"{b:.2f}"
                for b in (extrapolated[stage]["exponent"], extrapolated[stage]["exponent_cpu"])
            )
        )
        cells += [hours(extrapolated[stage][v].get(k)) for v in versions for k in kinds]
        rows.append("| " + " | ".join(cells) + " |")
    matchers = list(dict.fromkeys(stage.split("/")[1] for stage in stages if "/" in stage))
    for matcher in matchers:  # the shared stages and this matcher's
        chain = [e for stage, e in extrapolated.items() if "/" not in stage or stage.endswith(f"/{matcher}")]
        total = {(v, k): sum(e[v].get(k) or 0.0 for e in chain) for v in versions for k in kinds}
        rows.append(
            f"| total with {matcher} | | "
            + " | ".join("" for _ in sizes)
            + " | | "
            + " | ".join(hours(total[(v, k)]) for v in versions for k in kinds)
            + " |"
        )
    return "\n".join(rows) + "\n"


def plot(measured: list[dict], path: Path) -> None:
    """Seconds per stage against database images, log-log, one line per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    stages = list(max(measured, key=lambda m: m["num_db"])["stages"])
    colours = plt.get_cmap("tab20")
    for k, stage in enumerate(stages):
        xs = [m["num_db"] for m in measured if stage in m["stages"]]
        ys = [m["stages"][stage]["seconds"] for m in measured if stage in m["stages"]]
        ax.plot(xs, ys, "o-", label=stage, color=colours(k % 20))
    xs = np.array(sorted(m["num_db"] for m in measured), float)
    ax.plot(xs, xs / xs[0] * 0.1, "k:", label="linear (reference)")
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="database images",
        ylabel="seconds",
        title="pipelines.aachen: time per stage against map size",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def equal_items(path0: Path, path1: Path) -> tuple[int, int]:
    """Items (images or pairs: groups holding datasets) of two h5 files whose datasets
    (dtype, shape, bytes) and attributes are equal, and the items of either file."""

    def contents(path):
        out = {}

        def visit(name, obj):
            if hasattr(obj, "dtype"):
                item, _, key = name.rpartition("/")
                out.setdefault(item, {})[key] = (obj.dtype.str, obj.shape, obj[()].tobytes(), dict(obj.attrs))

        with open_h5(path) as fd:
            fd.visititems(visit)
        return out

    items0, items1 = contents(path0), contents(path1)
    return sum(items0[k] == items1.get(k) for k in items0), len(set(items0) | set(items1))


def compare_scheduler(root: Path, num_db: int, scheduler: str, matchers: list[str], conf: dict, weights, device):
    """Extraction of the scene's images and matching of its covisibility pairs, in this
    process and on the Dask `scheduler`, side by side: seconds of each, and whether the
    files are equal, item by item (MGNet's scores depend on the thread count: one process
    runs torch's default threads, a local:N worker one). The scene of `num_db` database
    images is made and measured first when it is not there."""
    from mgnet_hloc import distributed

    measure_size(root, num_db, matchers, conf, weights, device, None)
    images = root / f"db{num_db}" / "dataset" / "images_upright"
    pairs = root / f"db{num_db}" / "outputs" / f"pairs-db-covis{conf['num_covis']}.txt"
    feature_conf = street_feature_conf(conf)
    work = root / f"db{num_db}" / "compare-scheduler"
    shutil.rmtree(work, ignore_errors=True)
    rows = {}
    label = scheduler if isinstance(scheduler, str) else "Dask cluster"
    start = time.perf_counter()
    with distributed.client(scheduler) as client:
        start_s = time.perf_counter() - start
        workers = len(client.scheduler_info().get("workers", {}))
        for mode, where in (("one process", None), (label, client)):
            out = work / ("single" if where is None else "spread")
            start = time.perf_counter()
            features = extract_features.main(feature_conf, images, feature_path=out / "features.h5", scheduler=where)
            rows.setdefault("extraction", {})[mode] = (time.perf_counter() - start, features)
            for name in matchers:
                start = time.perf_counter()
                matches = match_features.main(
                    aachen.matcher_conf(name, weights, device),
                    pairs,
                    work / "single" / "features.h5",  # the same input for both
                    matches=out / f"matches-{name}.h5",
                    scheduler=where,
                )
                rows.setdefault(f"matching/{name}", {})[mode] = (time.perf_counter() - start, matches)
    num_images, num_pairs = len(list_h5_names(work / "single" / "features.h5")), len(unique_pairs(parse_pairs(pairs)))
    lines = [
        f"{num_images} images, {num_pairs} pairs; {label}: {workers} workers, started in {start_s:.1f} s",
        f"| stage | one process s | {label} s | speed-up | equal items |",
        "|---|---|---|---|---|",
    ]
    for stage, r in rows.items():
        (t0, f0), (t1, f1) = r["one process"], r[label]
        equal, items = equal_items(f0, f1)
        lines.append(f"| {stage} | {t0:.1f} | {t1:.1f} | {t0 / t1:.2f}x | {equal} of {items} |")
    report = "\n".join(lines)
    atomic_write_text(work / "report.md", report + "\n")
    record = {
        "label": label,
        "workers": workers,
        "start_s": start_s,
        "images": num_images,
        "pairs": num_pairs,
        "stages": {
            stage: {
                "one_process_s": r["one process"][0],
                "scheduler_s": r[label][0],
                **dict(zip(("equal", "items"), equal_items(r["one process"][1], r[label][1]))),
            }
            for stage, r in rows.items()
        },
        "provenance": run_record(weights or "default"),
    }
    atomic_write_text(work / "report.json", json.dumps(record, indent=1) + "\n")
    logger.info("One process against %s:\n%s", label, report)
    return rows


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.scale", __doc__)
    default = confs["default"]
    parser.add_argument(
        "--sizes", type=positive_int, nargs="+", default=[25, 50, 100], help="database images per scene"
    )
    parser.add_argument("--export_dir", type=Path, default=Path("outputs/scale"), help="output folder")
    parser.add_argument(
        "--matchers", nargs="+", default=["mgnet", "NN-mutual"], choices=aachen.MATCHERS, help="matchers to measure"
    )
    parser.add_argument("--width", type=positive_int, default=default["width"], help="image width (4:3)")
    parser.add_argument(
        "--max_keypoints", type=positive_int, default=default["max_keypoints"], help="SIFT keypoints per image"
    )
    parser.add_argument(
        "--num_covis", type=positive_int, default=default["num_covis"], help="covisibility pairs per database image"
    )
    parser.add_argument(
        "--num_loc", type=positive_int, default=default["num_loc"], help="retrieved database images per query"
    )
    parser.add_argument("--device", help="MGNet's device (default: CUDA when available)")
    parser.add_argument(
        "--weights", help="MGNet's weights: a checkpoint path, 'default' or 'none' (default: the package's)"
    )
    parser.add_argument(
        "--scheduler", help="extraction and matching on a Dask cluster (address or local:N; default: none)"
    )
    parser.add_argument(
        "--gpu_pairs_per_s",
        type=float,
        help="match_features pairs/s on one GPU at 4096 keypoints (python -m "
        "mgnet_hloc.evaluation.benchmark --device cuda prints it; default: none, no GPU extrapolation)",
    )
    parser.add_argument("--no_calibration", action="store_true", help="skip the full-resolution calibration")
    parser.add_argument(
        "--compare_scheduler",
        metavar="SCHEDULER",
        help="only: extraction and matching of the (first) size's scene in one process and on this Dask "
        "scheduler (local:N or an address), side by side",
    )
    return parser


def conf_for(width: int, max_keypoints: int, num_covis: int, num_loc: int) -> dict:
    """The default conf at another image width (4:3, focal scaled), keypoints and pair counts."""
    base = confs["default"]
    return {
        **base,
        "width": width,
        "height": width * 3 // 4,
        "focal": base["focal"] * width / base["width"],
        "max_keypoints": max_keypoints,
        "num_covis": num_covis,
        "num_loc": num_loc,
    }


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.scale` with these arguments."""
    args = parser().parse_args(argv)
    conf = conf_for(args.width, args.max_keypoints, args.num_covis, args.num_loc)
    main(
        args.export_dir,
        args.sizes,
        args.matchers,
        conf,
        args.weights,
        args.device,
        args.scheduler,
        args.gpu_pairs_per_s,
        not args.no_calibration,
        args.compare_scheduler,
    )


def main(
    export_dir: Path,
    sizes: list[int],
    matchers: list[str],
    conf: dict,
    weights: str | None = None,
    device: str | None = None,
    scheduler: str | None = None,
    gpu_pairs_per_s: float | None = None,
    calibration: bool = True,
    compare_with: str | None = None,
):
    """Measure each size (or, with compare_with, compare one process with that scheduler),
    extrapolate to Aachen, write scale.json, scale.md and scale.png; returns the summary."""
    export_dir = Path(export_dir)
    export_dir.mkdir(parents=True, exist_ok=True)
    tag = f"w{conf['width']}-k{conf['max_keypoints']}-c{conf['num_covis']}-l{conf['num_loc']}"
    root = export_dir / tag
    if compare_with:  # only that: no calibration, no other size
        return compare_scheduler(root, sizes[0], compare_with, matchers, conf, weights, device)
    calibrated = None
    if calibration:
        record = root / "calibration.json"
        if not record.exists():
            atomic_write_text(record, json.dumps(calibrate(root, matchers, conf, weights, device), indent=1))
        calibrated = json.loads(record.read_text())
    measured = [
        measure_in_process(root, num_db, matchers, conf, weights, device, scheduler) for num_db in sorted(set(sizes))
    ]
    extrapolated = extrapolate(measured, calibrated, gpu_pairs_per_s, use_wall=scheduler is not None)
    report = format_report(measured, extrapolated, calibrated)
    summary = {
        "conf": conf,
        "measured": measured,
        "calibration": calibrated,
        "gpu_pairs_per_s": gpu_pairs_per_s,
        "extrapolated": extrapolated,
        "aachen": AACHEN,
        "provenance": run_record(weights or "default"),
    }
    atomic_write_text(export_dir / "scale.json", json.dumps(summary, indent=1) + "\n")
    atomic_write_text(export_dir / "scale.md", report)
    plot(measured, export_dir / "scale.png")
    logger.info(
        "Per stage (seconds / peak MiB / output MiB (items) per size; Aachen: bench = at this "
        "resolution, cpu = at 1600 px and 4096 keypoints on this CPU, gpu = matching at "
        "--gpu_pairs_per_s%s):\n%s",
        "" if gpu_pairs_per_s else ", not given",
        report,
    )
    return summary


def measure_in_process(root: Path, num_db: int, matchers, conf: dict, weights, device, scheduler) -> dict:
    """measure_size in a fresh process (its memory is not what an earlier size left behind)."""
    logger.info("Scale benchmark: %d database images (%s).", num_db, root)
    process = multiprocessing.get_context("spawn").Process(
        target=measure_size, args=(root, num_db, matchers, conf, weights, device, scheduler)
    )
    process.start()
    process.join()
    record = root / f"db{num_db}" / "measurements.json"
    if process.exitcode != 0 or not record.exists():
        raise RuntimeError(
            f"The run on {num_db} database images failed (exit code {process.exitcode}); see its log above."
        )
    return json.loads(record.read_text())


if __name__ == "__main__":
    sys.exit(cli())
