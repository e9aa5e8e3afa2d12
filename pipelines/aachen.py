"""Aachen Day-Night end to end: SIFT, matching (MGNet and / or NN baselines), triangulation
from the reference poses, localization of the day and night queries, accuracy report.

`python -m pipelines.aachen --dataset datasets/aachen --export_dir outputs/aachen
--matchers mgnet NN-ratio NN-mutual AdaLAM`. The dataset is Aachen v1.0 (3D-models/*.nvm +
database_intrinsics.txt) or v1.1 (a COLMAP model in 3D-models/aachen_v_1_1/), detected.
Without --dataset it runs on the built-in demo scene (pipelines.demo); `--strecha
path/to/strecha/fountain-P11` runs on pipelines.make_aachen_like of that Strecha scene.
Every stage keeps what exists in --export_dir, so a re-run recomputes nothing done. What each
kept artefact was made from (dataset, input files, counts, options, weights) is part of its
name (the query pairs: `pairs-query-given{num_loc}-{digest of --query_pairs}.txt`) or is
recorded next to it (`<artefact>.provenance.json`): a re-run with other input refuses to
reuse it and names it (delete it or use a new --export_dir). The features are keyed by the
images' content too (pipelines.stage_keys: names, sizes, modification times): images new since
are extracted, the others kept; an image changed since is refused, naming it. The demo scene's
variant (--demo_conf) and the --strecha scene are the dataset folder's key: another is refused.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, ContextManager, Sequence

import numpy as np
import pycolmap

from mgnet_hloc import extract_features, load_model, logger, match_features
from mgnet_hloc.training import adapt as adaptation
from mgnet_hloc.checkpoint import DEFAULT_WEIGHTS
from mgnet_hloc.cli import entry_point, make_parser
from mgnet_hloc.pairs import parse_pairs
from mgnet_hloc.provenance import record_or_compare, run_record
from mgnet_hloc.validation import check_positive_int, finite_number, positive_int

from . import demo, evaluation, localization, make_aachen_like, pairs, triangulation
from .models import add_posed_image, atomic_write_text, read_model, read_nvm
from .results import read_poses
from .stage_keys import StageKey, image_key, log_stage

MATCHERS = tuple(match_features.confs)  # the matchers a run compares: match_features' confs
# MGNet's keep threshold for the query matches by default: None, the weights' own (as for the
# database matches). On the validation scenes made Aachen-like a stricter one raised the
# share of correct 2D-3D correspondences at night and lost night queries on kitchen.
QUERY_THRESHOLD = None


def digest(value) -> str:
    """8 hex digits of the SHA-1 of a file's bytes (a Path) or of a JSON-able value."""
    data = (
        Path(value).read_bytes() if isinstance(value, Path) else json.dumps(value, sort_keys=True, default=str).encode()
    )
    return hashlib.sha1(data).hexdigest()[:8]


def check_provenance(artefact: Path, made_from: dict) -> None:
    """Record what `artefact` is made from (before making it), or refuse, naming it, when it
    was recorded as made from something else. An artefact without a record (kept from an
    older version) is taken as made from `made_from`."""
    record = artefact.with_name(artefact.name + ".provenance.json")
    diff = record_or_compare(record, made_from)
    if diff:
        raise ValueError(
            f"{artefact} was made from other input ({diff}): delete it (and {record.name}) to "
            "recompute it, or use a new --export_dir."
        )


def weights_digest(weights) -> str:
    """What identifies MGNet's weights: the checkpoint's content digest, or "random"."""
    if weights is None:
        return "random"
    return digest(DEFAULT_WEIGHTS if weights == "default" else Path(weights))


def weights_record(weights) -> dict:
    """The checkpoint file of MGNet's weights ("none": untrained) and its digest."""
    path = "none" if weights is None else str(DEFAULT_WEIGHTS if weights == "default" else weights)
    return {"path": path, "sha1": weights_digest(weights)}


def find_reference(dataset: Path) -> tuple[str, Path]:
    """("nvm", path to .nvm) for v1.0 or ("colmap", model folder) for v1.1."""
    models = dataset / "3D-models"
    if not models.is_dir():
        raise FileNotFoundError(f"{dataset} has no 3D-models folder: not an Aachen layout")
    for sub in sorted(p for p in models.iterdir() if p.is_dir()):
        if any((sub / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
            return "colmap", sub
    nvms = sorted(models.glob("*.nvm"))
    if nvms:
        if not (models / "database_intrinsics.txt").exists():
            raise FileNotFoundError(f"{nvms[0]} needs {models / 'database_intrinsics.txt'}")
        return "nvm", nvms[0]
    raise FileNotFoundError(f"no NVM or COLMAP model in {models}")


def load_reference(dataset: Path, outputs: Path) -> pycolmap.Reconstruction:
    """The reference poses as a COLMAP model in outputs/sfm_reference (converted once)."""
    path = outputs / "sfm_reference"
    check_provenance(path, {"dataset": str(dataset.resolve())})
    if (path / "images.bin").exists():
        return read_model(path)
    kind, source = find_reference(dataset)
    logger.info("Reference model (%s): %s", "v1.0 NVM" if kind == "nvm" else "v1.1 COLMAP", source)
    if kind == "nvm":
        rec = read_nvm(source, dataset / "3D-models" / "database_intrinsics.txt")
    else:
        rec = read_model(source)
    tmp = outputs / "sfm_reference.tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    rec.write(tmp)
    tmp.rename(path)
    return rec


def overlapping_db_images(
    reference: pycolmap.Reconstruction, queries: dict, gt_poses: dict, num: int = 5
) -> dict[str, set[str]]:
    """For each query with a GT pose, its `num` nearest database images by pose
    (camera center distance among those viewing within 60 degrees)."""
    rec = triangulation.posed_copy(reference)
    names = []
    for name, camera in queries.items():
        base = name.split("/")[-1]
        if base in gt_poses:
            add_posed_image(rec, name, camera, gt_poses[base])
            names.append(name)
    db_names = [im.name for im in reference.images.values()]
    overlap: dict[str, set[str]] = {}
    for q, d in pairs.pose_pairs(rec, num, names=names, candidates=db_names):
        overlap.setdefault(q, set()).add(d)
    return overlap


def runs_mgnet(name: str) -> bool:
    """Whether the match_features conf `name` runs MGNet (and so reads --weights)."""
    return name in match_features.confs and match_features.confs[name]["model"]["name"] == "mgnet"


def matcher_conf(name: str, weights: str | None, device: str | None) -> dict:
    """The match_features conf `name` with MGNet's weights ("none": untrained; None: the conf's) and device."""
    conf = match_features.confs[name]
    if runs_mgnet(name):
        model = dict(conf["model"])
        if weights is not None:
            model["weights"] = None if weights == "none" else weights
        if device is not None:
            model["device"] = device
        conf = {**conf, "model": model}
    return conf


def intrinsics_matrices(reference: pycolmap.Reconstruction, queries: dict) -> dict[str, np.ndarray]:
    """{image name: 3x3 K} for MGNet's keypoint normalization (HLoc pixel convention)."""
    out = {}
    shift = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])  # COLMAP corner origin -> pixel centers
    for im in reference.images.values():
        out[im.name] = shift @ reference.cameras[im.camera_id].calibration_matrix()
    for name, cam in queries.items():
        out[name] = shift @ cam.calibration_matrix()
    return out


@dataclass
class AachenOptions:
    """What `run` does, as `python -m pipelines.aachen` takes it (see `parser`).

    dataset: the Aachen folder; None: `strecha` made Aachen-like, or else the built-in demo
    scene (variant `demo`), in export_dir/dataset. matchers: match_features confs (MATCHERS).
    weights: MGNet's ("default" or None: the package's; "none": untrained; or a checkpoint
    path). scheduler: extraction and matching on a Dask cluster (mgnet_hloc.distributed.client's
    argument: an address, "local:N" or a Client). adapt: that many steps (at most
    adapt_minutes) of mgnet_hloc.training.adapt on the database images before matching; its weights
    run as the matcher "mgnet-adapted", for the database and the query pairs.
    localization_runs: each matcher localizes the queries that many times, with absolute
    pose RANSAC seeded 0, 1, ... (the first run's results file is the one to submit; the
    report pools all runs). other_weights: {NAME: checkpoint}, each run as the matcher
    "mgnet-NAME" (the mgnet conf with those weights) beside the others. query_threshold:
    MGNet's keep threshold for the query pairs (None: the weights' keep_threshold, as for the
    database pairs)."""

    dataset: Path | None = None
    export_dir: Path = Path("outputs/aachen")
    matchers: Sequence[str] = ("mgnet",)
    query_pairs: Path | None = None
    num_covis: int = 20
    num_loc: int = 50
    gt: Path | None = None
    device: str | None = None
    weights: str | None = None
    feature_conf: dict = field(default_factory=lambda: extract_features.confs["sift-4096"])
    triangulation_conf: dict = field(default_factory=lambda: triangulation.confs["poses"])
    localization_conf: dict = field(default_factory=lambda: localization.confs["default"])
    scheduler: object = None
    adapt: int | None = None
    adapt_conf: dict | str = "default"
    adapt_minutes: float | None = None
    localization_runs: int = 1
    strecha: Path | None = None
    strecha_max_size: int | None = None
    demo: str = "default"
    other_weights: dict = field(default_factory=dict)
    query_threshold: float | None = QUERY_THRESHOLD


@dataclass
class _Inputs:
    """What every matcher's run shares: the dataset's files, the reference and the pairs."""

    dataset: Path
    images: Path
    query_lists: list[Path]
    queries: dict
    reference: pycolmap.Reconstruction
    features: Path
    db_pairs: Path
    loc_pairs: Path
    loc_name: str
    intrinsics: dict


def run(options: AachenOptions, stage: Callable[[str], ContextManager] | None = None) -> dict | None:
    """The whole pipeline; returns the report (accuracy per matcher and condition, retrieval
    recall, triangulation summaries) when ground truth is known, else None.

    stage(name): a context manager entered around each stage ("extraction", "covisibility",
    "retrieval", "adaptation", "matching-db/MATCHER", "triangulation/MATCHER",
    "matching-query/MATCHER", "localization/MATCHER", "evaluation"), e.g. pipelines.scale's
    timer."""
    if isinstance(options.scheduler, (str, Path)):  # one cluster for every stage
        from mgnet_hloc import distributed

        with distributed.client(options.scheduler) as client:
            return run(replace(options, scheduler=client), stage)
    stage = stage or (lambda name: contextlib.nullcontext())
    synthetic = options.dataset is None and options.strecha is None  # the built-in demo scene
    options = _checked(options)
    inputs = _prepare(
        options.dataset,
        options.export_dir,
        options.feature_conf,
        options.num_covis,
        options.num_loc,
        options.query_pairs,
        options.scheduler,
        stage,
    )
    mgnet_weights = {"mgnet": options.weights, **{f"mgnet-{k}": str(v) for k, v in options.other_weights.items()}}
    matchers = list(options.matchers) + [f"mgnet-{k}" for k in options.other_weights]
    if options.adapt is not None:
        with stage("adaptation"):
            mgnet_weights["mgnet-adapted"] = str(
                adapt_weights(
                    options.export_dir,
                    inputs.images,
                    inputs.features,
                    options.feature_conf,
                    options.weights,
                    options.adapt,
                    options.adapt_conf,
                    options.adapt_minutes,
                    options.device,
                )
            )
        matchers = matchers + ["mgnet-adapted"] if "mgnet-adapted" not in matchers else matchers
    results, localized_from = {}, {}  # localized_from: (model, query matches) of each matcher
    for name in matchers:
        weights = mgnet_weights.get(name, options.weights)
        conf = matcher_conf("mgnet" if name in mgnet_weights else name, weights, options.device)
        results[name], localized_from[name] = _localize_with(
            options.export_dir / name,
            name,
            conf,
            options.query_threshold,
            options.triangulation_conf,
            options.localization_conf,
            options.localization_runs,
            inputs,
            options.scheduler,
            stage,
        )
    gt = Path(options.gt) if options.gt else inputs.dataset / make_aachen_like.GT_NAME
    if not gt.exists():
        logger.info(
            "No ground truth (%s): submit %s to visuallocalization.net.",
            gt,
            ", ".join(str(paths[0]) for paths in results.values()),
        )
        return None
    with stage("evaluation"):
        max_error = options.localization_conf["estimation"]["ransac"]["max_error"]
        note = demo.SYNTHETIC_NOTE if synthetic else None
        report = _evaluate(options.export_dir, max_error, inputs, gt, results, localized_from, note)
    report["weights"] = {  # which MGNet weights localized what
        n: weights_record(matcher_conf("mgnet", mgnet_weights.get(n, options.weights), None)["model"]["weights"])
        for n in matchers
        if n in mgnet_weights or runs_mgnet(n)
    }
    report["provenance"] = run_record(sorted({r["path"] for r in report["weights"].values() if r["path"] != "none"}))
    atomic_write_text(options.export_dir / "report_full.json", json.dumps(report, indent=2) + "\n")
    return report


def _checked(options: AachenOptions) -> AachenOptions:
    """`options` with the dataset ready (pipelines.demo or make_aachen_like when not given)
    and paths as Path; a bad option is an error naming it."""
    export_dir = Path(options.export_dir)
    dataset = prepare_dataset(options.dataset, options.strecha, export_dir, options.strecha_max_size, options.demo)
    for name in ("num_covis", "num_loc", "localization_runs"):
        check_positive_int(getattr(options, name), f"{name} (--{name})")
    if options.query_pairs is not None and not Path(options.query_pairs).is_file():
        raise FileNotFoundError(f"Query pairs file {options.query_pairs} does not exist (--query_pairs).")
    unknown = [m for m in options.matchers if m not in MATCHERS and m != "mgnet-adapted"]
    if unknown:
        raise ValueError(f"Unknown matcher(s) {', '.join(unknown)} (--matchers): choose from {', '.join(MATCHERS)}.")
    if any(runs_mgnet(m) for m in options.matchers):
        # a missing or broken checkpoint fails now, not after extraction
        model_conf = matcher_conf("mgnet", options.weights, options.device)["model"]
        load_model(model_conf["weights"], model_conf.get("device"))
    if options.query_threshold is not None:
        finite_number(options.query_threshold, "query_threshold (--query_threshold)")
    for name, weights in options.other_weights.items():
        if not name or "/" in name or f"mgnet-{name}" in (*MATCHERS, "mgnet-adapted"):
            raise ValueError(f"--other_weights {name}={weights}: NAME must be a new matcher name without '/'.")
        if not Path(weights).is_file():
            raise FileNotFoundError(f"MGNet weights {weights} (--other_weights {name}) do not exist.")
        load_model(str(weights), options.device or "cpu")
    return replace(options, dataset=dataset, export_dir=export_dir)


def _prepare(
    dataset: Path,
    outputs: Path,
    feature_conf: dict,
    num_covis: int,
    num_loc: int,
    query_pairs: Path | None,
    scheduler,
    stage,
) -> _Inputs:
    """The reference model, the features of every image (feature_conf), the database pairs
    (num_covis co-visible) and query pairs (num_loc: from query_pairs if given, else retrieved)."""
    outputs.mkdir(parents=True, exist_ok=True)
    images = dataset / "images_upright"
    query_lists = sorted((dataset / "queries").glob("*_queries_with_intrinsics.txt"))
    if not query_lists:
        raise FileNotFoundError(f"no queries/*_queries_with_intrinsics.txt in {dataset}")
    queries = localization.read_query_lists(query_lists)
    reference = load_reference(dataset, outputs)
    db_names = sorted(im.name for im in reference.images.values())
    with stage("extraction"):
        features = extract(feature_conf, images, db_names + list(queries), outputs, scheduler)
    with stage("covisibility"):
        db_pairs = pairs.main(outputs / f"pairs-db-covis{num_covis}.txt", num_covis, model=reference)
    if query_pairs:
        loc_name = f"pairs-query-given{num_loc}-{digest(Path(query_pairs))}.txt"
    else:
        loc_name = f"pairs-query-bow{num_loc}.txt"
        check_provenance(outputs / loc_name, {"features": features.name, "retrieval": pairs.confs["bow-rootsift"]})
    with stage("retrieval"):
        loc_pairs = pairs.main(
            outputs / loc_name,
            num_loc,
            features=features,
            query_names=list(queries),
            db_names=db_names,
            pairs_file=query_pairs,
        )
    intrinsics = intrinsics_matrices(reference, queries)
    return _Inputs(
        dataset, images, query_lists, queries, reference, features, db_pairs, loc_pairs, loc_name, intrinsics
    )


def extract(conf: dict, images: Path, names: list[str], outputs: Path, scheduler=None) -> Path:
    """Stage extraction: outputs/<conf's output>.h5, keyed by the images' names, sizes and
    modification times (stage_keys). HLoc's skip-existing: images new since the last run are
    extracted, the others kept (the log says "extended"); an image changed since is refused,
    naming it, since the matches made from its old features would be kept beside new ones."""
    path = outputs / f"{conf['output']}.h5"
    found = image_key(images, names, option="--dataset")
    key = StageKey(path, {"images": found.images})
    record = key.recorded() if path.exists() else None
    if record is not None:
        old = record.get("key", {}).get("images", {})
        changed = sorted(n for n, v in found.images.items() if n in old and old[n] != v)
        if changed:
            raise ValueError(
                f"{path} holds features of {len(changed)} images changed since ({', '.join(changed[:5])}"
                f"{', ...' if len(changed) > 5 else ''}): delete it and the matches made from it (the matchers' "
                "folders) to recompute them, or use a new --export_dir."
            )
    log_stage("Features", path, key.reason(path.exists()), extended=True)
    features = extract_features.main(conf, images, image_list=found.names, feature_path=path, scheduler=scheduler)
    key.done()
    return features


def _localize_with(
    run_dir: Path,
    name: str,
    conf: dict,
    query_threshold: float | None,
    triangulation_conf: dict,
    localization_conf: dict,
    localization_runs: int,
    inputs: _Inputs,
    scheduler,
    stage,
) -> tuple[list, tuple]:
    """One matcher's chain in run_dir: database matches, triangulation, query matches (MGNet's
    keep threshold query_threshold), localization (localization_runs seeds); returns its
    results files and (model, query matches)."""
    made_from = {  # the weights by content; the device changes no result
        "matcher": {k: v for k, v in conf["model"].items() if k not in ("weights", "device")},
        "weights": weights_digest(conf["model"]["weights"]) if conf["model"]["name"] == "mgnet" else None,
        "features": inputs.features.name,
    }
    query_conf = conf
    if conf["model"]["name"] == "mgnet":  # the query pairs' keep threshold (None: the weights')
        made_from["query_threshold"] = query_threshold
        if query_threshold is not None:
            query_conf = {**conf, "model": {**conf["model"], "threshold": query_threshold}}
    check_provenance(run_dir, made_from)
    check_provenance(run_dir / "sfm", {"pairs": inputs.db_pairs.name, "triangulation": triangulation_conf})
    results_path = run_dir / f"Aachen_mgnet-hloc_{name}_{inputs.loc_name}"
    seeded = {  # results file -> its localization conf (RANSAC seed k)
        results_path if k == 0 else results_path.with_name(f"{results_path.stem}_seed{k}.txt"): (
            localization.with_seed(localization_conf, k)
        )
        for k in range(localization_runs)
    }
    for path, loc_conf in seeded.items():
        check_provenance(path, {"localization": loc_conf})
    features = inputs.features
    with stage(f"matching-db/{name}"):
        sfm_matches = match_features.main(
            conf,
            inputs.db_pairs,
            features,
            matches=run_dir / "matches-db.h5",
            intrinsics=inputs.intrinsics,
            scheduler=scheduler,
        )
    with stage(f"triangulation/{name}"):
        sfm = triangulation.main(
            run_dir / "sfm",
            inputs.reference,
            inputs.images,
            inputs.db_pairs,
            features,
            sfm_matches,
            triangulation_conf,
        )
    with stage(f"matching-query/{name}"):
        loc_matches = match_features.main(
            query_conf,
            inputs.loc_pairs,
            features,
            matches=run_dir / "matches-query.h5",
            intrinsics=inputs.intrinsics,
            scheduler=scheduler,
        )
    with stage(f"localization/{name}"):
        results = [
            localization.main(sfm, inputs.query_lists, inputs.loc_pairs, features, loc_matches, path, loc_conf)
            for path, loc_conf in seeded.items()
        ]
    return results, (sfm, loc_matches)


def _evaluate(
    outputs: Path,
    max_error: float,
    inputs: _Inputs,
    gt: Path,
    results: dict,
    localized_from: dict,
    note: str | None,
) -> dict:
    """The report in outputs: accuracy and 2D-3D correspondences (inliers within max_error
    pixels) per matcher, retrieval, triangulation; `note` opens report.md and titles report.png."""
    gt_poses = read_poses(gt)
    correspondences = {
        n: evaluation.correspondence_accuracy(
            sfm, inputs.queries, inputs.loc_pairs, inputs.features, m, gt_poses, max_error
        )
        for n, (sfm, m) in localized_from.items()
    }
    summaries = evaluation.main(
        results,
        gt,
        outputs,
        inputs.query_lists,
        correspondences=correspondences,
        max_error_px=max_error,
        note=note,
    )
    retrieval = evaluation_of_retrieval(inputs.reference, inputs.queries, gt_poses, inputs.loc_pairs)
    return {
        "accuracy": summaries,
        "max_error_px": max_error,
        "retrieval": retrieval,
        "triangulation": {n: json.loads((outputs / n / "sfm" / "summary.json").read_text()) for n in results},
    }


def adapt_weights(
    outputs: Path,
    images: Path,
    features: Path,
    feature_conf: dict,
    weights: str | None,
    steps: int,
    conf: dict | str = "default",
    minutes: float | None = None,
    device: str | None = None,
) -> Path:
    """mgnet_hloc.training.adapt of `weights` to the reference model in outputs/sfm_reference (its
    database images only), in outputs/adapt-STEPS; the augmented images' SIFT is
    `feature_conf`, the features' own."""
    conf = adaptation.confs[conf] if isinstance(conf, str) else conf
    conf = {**conf, "build": {**conf["build"], "features": feature_conf}}
    base = weights or "default"
    if base == "none":
        raise ValueError("--adapt needs trained weights to start from, not --weights none.")
    output = outputs / f"adapt-{steps}"
    check_provenance(
        output,
        {"features": features.name, "weights": weights_digest(base), "adaptation": conf, "minutes": minutes},
    )
    return adaptation.main(
        outputs / "sfm_reference", images, features, output, conf, base, steps=steps, minutes=minutes, device=device
    )


def evaluation_of_retrieval(reference, queries, gt_poses: dict, loc_pairs: Path) -> dict:
    """Recall of the 5 GT-nearest database images among the retrieved ones (gt_poses: by file name)."""
    overlap = overlapping_db_images(reference, queries, gt_poses)
    recall = pairs.retrieval_recall(parse_pairs(loc_pairs), overlap)
    logger.info("Retrieval (%s): recall of the 5 GT-nearest database images %.2f.", loc_pairs.name, recall)
    return {"pairs": loc_pairs.name, "recall_of_5_nearest": recall}


def prepare_dataset(
    dataset: Path | None,
    scene: Path | None,
    outputs: Path,
    scene_max_size: int | None = None,
    demo_conf: str = "default",
) -> Path:
    """The dataset folder: given, the demo scene (of the variant demo_conf; a folder holding
    another variant's is refused, pipelines.demo.main), or a Strecha scene made Aachen-like
    (another scene or size than the folder's is refused)."""
    if dataset is not None:
        if not Path(dataset).is_dir():
            raise FileNotFoundError(f"Dataset folder {dataset} does not exist or is not a folder (--dataset).")
        return Path(dataset)
    if scene is None:
        return demo.main(outputs / "dataset", demo_conf)
    target = outputs / "dataset"
    # the scene is part of the dataset's key: another scene or size is refused, naming the folder
    check_provenance(target, {"strecha": str(Path(scene).resolve()), "max_size": scene_max_size})
    if not (target / make_aachen_like.GT_NAME).exists():
        if not Path(scene).is_dir():
            raise FileNotFoundError(f"Strecha scene folder {scene} does not exist (--strecha).")
        make_aachen_like.main(Path(scene), target, max_size=scene_max_size)
    return target


def parser() -> argparse.ArgumentParser:
    parser = make_parser("pipelines.aachen", __doc__)
    add = parser.add_argument
    add("--dataset", type=Path, help="Aachen v1.0 / v1.1 folder (default: the built-in demo scene)")
    add("--strecha", type=Path, help="instead of --dataset: a Strecha scene folder made Aachen-like")
    add("--strecha_max_size", type=int, help="downscale the --strecha scene's images to this longer side")
    add("--demo_conf", default="default", choices=list(demo.confs), help="demo scene variant (no --dataset)")
    add("--export_dir", type=Path, default=Path("outputs/aachen"), help="output folder")
    add("--matchers", nargs="+", default=["mgnet"], choices=MATCHERS, help="match_features confs to compare")
    add("--query_pairs", type=Path, help="retrieval pairs, e.g. pairs-query-netvlad50.txt (default: bag of words)")
    add("--num_covis", type=positive_int, default=20, help="covisibility pairs per database image")
    add("--num_loc", type=positive_int, default=50, help="retrieved database images per query")
    add("--gt", type=Path, help="ground-truth poses in the results format (default: the dataset's, if any)")
    add("--device", help="MGNet's device (default: CUDA when available)")
    add("--weights", default="default", help="MGNet's weights: 'default', a checkpoint path or 'none' (untrained)")
    add("--feature_conf", default="sift-4096", choices=list(extract_features.confs), help="extraction conf")
    add(
        "--triangulation_conf",
        default="poses",
        choices=list(triangulation.confs),
        help="two-view verification before triangulation (poses: epipolar, known poses)",
    )
    add("--ransac_thresh", type=float, default=12.0, help="absolute pose RANSAC max error (px)")
    add(
        "--covisibility_clustering",
        action="store_true",
        help="localize against each cluster of co-visible retrieved images, keep the best",
    )
    add(
        "--scheduler",
        help="extraction and matching on a Dask cluster: the scheduler's address (tcp://host:8786) "
        "or local:N for N local worker processes (default: this process)",
    )
    steps = adaptation.confs["default"]["train"]["max_steps"]
    add(
        "--adapt",
        nargs="?",
        type=positive_int,
        const=steps,
        metavar="STEPS",
        help="adapt MGNet to the database images first (mgnet_hloc.training.adapt, STEPS training steps, "
        f"default {steps}) and localize with it too, as mgnet-adapted",
    )
    add(
        "--adapt_minutes",
        type=float,
        help=f"the adaptation's training time budget (default {adaptation.confs['default']['train']['max_minutes']})",
    )
    add(
        "--adapt_conf",
        default="default",
        choices=list(adaptation.confs),
        help="the adaptation's recipe (mgnet_hloc.training.adapt.confs; gpu: bigger batches, more steps)",
    )
    add(
        "--query_threshold",
        type=query_threshold,
        default=QUERY_THRESHOLD,
        help="MGNet's keep threshold for the query matches (default, 'none': the weights' own, as for the database)",
    )
    add(
        "--other_weights",
        nargs="+",
        default=[],
        metavar="NAME=PATH",
        help="other MGNet checkpoints, each localizing as the matcher mgnet-NAME beside --matchers",
    )
    add(
        "--localization_runs",
        type=positive_int,
        default=1,
        help="localize each query this many times with RANSAC seeds 0, 1, ...; the report pools them",
    )
    return parser


def query_threshold(value: str) -> float | None:
    """--query_threshold: a number, or 'none'."""
    if value.lower() == "none":
        return None
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {value!r}") from None


def other_weights(item: str) -> tuple[str, Path]:
    """NAME=PATH of --other_weights -> (NAME, PATH)."""
    name, sep, path = item.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"--other_weights takes NAME=PATH, not {item!r}.")
    return name, Path(path)


def options_from_arguments(args: argparse.Namespace) -> AachenOptions:
    """The options of `run` from parsed command-line arguments."""
    return AachenOptions(
        dataset=args.dataset,
        export_dir=args.export_dir,
        matchers=args.matchers,
        query_pairs=args.query_pairs,
        num_covis=args.num_covis,
        num_loc=args.num_loc,
        gt=args.gt,
        device=args.device,
        weights=args.weights,
        feature_conf=extract_features.confs[args.feature_conf],
        triangulation_conf=triangulation.confs[args.triangulation_conf],
        localization_conf=localization.conf_from_options(args.ransac_thresh, args.covisibility_clustering),
        scheduler=args.scheduler,
        adapt=args.adapt,
        adapt_conf=args.adapt_conf,
        adapt_minutes=args.adapt_minutes,
        localization_runs=args.localization_runs,
        other_weights=dict(other_weights(item) for item in args.other_weights),
        query_threshold=args.query_threshold,
        strecha=args.strecha,
        strecha_max_size=args.strecha_max_size,
        demo=args.demo_conf,
    )


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m pipelines.aachen` with these arguments."""
    run(options_from_arguments(parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(cli())
