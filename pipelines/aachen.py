"""Aachen Day-Night end to end: SIFT, matching (MGNet and / or NN baselines), triangulation
from the reference poses, localization of the day and night queries, accuracy report.

`python -m pipelines.aachen --dataset datasets/aachen --outputs outputs/aachen
--matcher mgnet NN-ratio NN-mutual AdaLAM`. The dataset is Aachen v1.0 (3D-models/*.nvm +
database_intrinsics.txt) or v1.1 (a COLMAP model in 3D-models/aachen_v_1_1/), detected.
Without --dataset it runs on the built-in demo scene (pipelines.demo); `--scene
path/to/strecha/fountain-P11` runs on pipelines.make_aachen_like of that Strecha scene.
Every stage keeps what exists in --outputs, so a re-run recomputes nothing done. What each
kept artefact was made from (dataset, input files, counts, options, weights) is part of its
name (the query pairs: `pairs-query-given{num_loc}-{digest of --query_pairs}.txt`) or is
recorded next to it (`<artefact>.provenance.json`): a re-run with other input refuses to
reuse it and names it (delete it or use a new --outputs).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
from pathlib import Path
from typing import Callable, ContextManager

import numpy as np
import pycolmap

from mgnet_hloc import adapt as adaptation, extract_features, load_model, logger, match_features
from mgnet_hloc.checkpoint import DEFAULT_WEIGHTS
from mgnet_hloc.io import parse_pairs
from mgnet_hloc.provenance import record_or_compare, run_record
from mgnet_hloc.validation import add_option, check_positive_int, positive_int

from . import demo, evaluation, localization, make_aachen_like, pairs, triangulation
from .models import add_posed_image, atomic_write_text, read_model, read_nvm
from .results import read_poses

MATCHERS = ("mgnet", "mgnet+adalam", "NN-ratio", "NN-mutual", "AdaLAM")  # confs of mgnet_hloc.match_features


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
            "recompute it, or use a new --outputs."
        )


def weights_digest(weights) -> str:
    """What identifies MGNet's weights: the checkpoint's content digest, or "random"."""
    if weights is None:
        return "random"
    return digest(DEFAULT_WEIGHTS if weights == "default" else Path(weights))


def weights_record(weights) -> dict:
    """The checkpoint file of MGNet's weights ("random": untrained) and its digest."""
    path = "random" if weights is None else str(DEFAULT_WEIGHTS if weights == "default" else weights)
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
    conf = match_features.confs[name]
    if runs_mgnet(name):
        model = dict(conf["model"])
        if weights is not None:
            model["weights"] = None if weights == "random" else weights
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


def run(
    dataset: Path,
    outputs: Path,
    matchers: list[str],
    query_pairs: Path | None = None,
    num_covis: int = 20,
    num_loc: int = 50,
    gt: Path | None = None,
    device: str | None = None,
    weights: str | None = None,
    feature_conf: dict = extract_features.confs["sift-4096"],
    triangulation_conf: dict = triangulation.confs["poses"],
    localization_conf: dict = localization.confs["default"],
    scheduler=None,
    stage: Callable[[str], ContextManager] | None = None,
    adapt: int | None = None,
    adapt_conf: dict | str = "default",
    adapt_minutes: float | None = None,
    localization_runs: int = 1,
) -> dict | None:
    """The whole pipeline; returns the report (accuracy per matcher and condition, retrieval
    recall, triangulation summaries) when ground truth is known, else None.

    scheduler: extraction and matching on a Dask cluster (mgnet_hloc.distributed.client's
    argument: an address, "local:N" or a Client). stage(name): a context manager entered
    around each stage ("extraction", "covisibility", "retrieval", "adaptation",
    "matching-db/MATCHER", "triangulation/MATCHER", "matching-query/MATCHER",
    "localization/MATCHER", "evaluation"), e.g. pipelines.scale's timer. adapt: that many
    steps (at most adapt_minutes) of mgnet_hloc.adapt on the database images before
    matching; its weights run as the matcher "mgnet-adapted", for the database and the
    query pairs. localization_runs: each matcher localizes the queries that many times,
    with absolute pose RANSAC seeded 0, 1, ... (the first run's results file is the one to
    submit; the report pools all runs)."""
    if isinstance(scheduler, (str, Path)):  # one cluster for every stage
        from mgnet_hloc import distributed

        with distributed.client(scheduler) as client:
            return run(
                dataset,
                outputs,
                matchers,
                query_pairs,
                num_covis,
                num_loc,
                gt,
                device,
                weights,
                feature_conf,
                triangulation_conf,
                localization_conf,
                client,
                stage,
                adapt,
                adapt_conf,
                adapt_minutes,
                localization_runs,
            )
    stage = stage or (lambda name: contextlib.nullcontext())
    dataset, outputs = Path(dataset), Path(outputs)
    if not dataset.is_dir():
        raise FileNotFoundError(
            f"Dataset folder {dataset} does not exist (--dataset)"
            if not dataset.exists()
            else f"Dataset {dataset} is not a folder (--dataset)"
        )
    num_covis = check_positive_int(num_covis, "num_covis (--num_covis)")
    num_loc = check_positive_int(num_loc, "num_loc (--num_loc)")
    localization_runs = check_positive_int(localization_runs, "localization_runs (--localization_runs)")
    if query_pairs is not None and not Path(query_pairs).is_file():
        raise FileNotFoundError(f"Query pairs file {query_pairs} does not exist (--query_pairs).")
    if any(runs_mgnet(m) for m in matchers):
        # a missing or broken checkpoint fails now, not after extraction
        model_conf = matcher_conf("mgnet", weights, device)["model"]
        load_model(model_conf["weights"], model_conf.get("device"))
    outputs.mkdir(parents=True, exist_ok=True)
    images = dataset / "images_upright"
    query_lists = sorted((dataset / "queries").glob("*_queries_with_intrinsics.txt"))
    if not query_lists:
        raise FileNotFoundError(f"no queries/*_queries_with_intrinsics.txt in {dataset}")
    queries = localization.read_query_lists(query_lists)
    reference = load_reference(dataset, outputs)
    db_names = sorted(im.name for im in reference.images.values())

    with stage("extraction"):
        features = extract_features.main(
            feature_conf,
            images,
            image_list=db_names + list(queries),
            feature_path=outputs / f"{feature_conf['output']}.h5",
            scheduler=scheduler,
        )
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

    mgnet_weights = {"mgnet": weights}
    if adapt is not None:
        with stage("adaptation"):
            mgnet_weights["mgnet-adapted"] = str(
                adapt_weights(
                    outputs, images, features, feature_conf, weights, adapt, adapt_conf, adapt_minutes, device
                )
            )
        matchers = [*matchers, "mgnet-adapted"] if "mgnet-adapted" not in matchers else list(matchers)
    results, localized_from = {}, {}  # localized_from: (model, query matches) of each matcher
    for name in matchers:
        conf = matcher_conf("mgnet" if name in mgnet_weights else name, mgnet_weights.get(name, weights), device)
        run_dir = outputs / name
        check_provenance(
            run_dir,
            {  # the weights by content; the device changes no result
                "matcher": {k: v for k, v in conf["model"].items() if k not in ("weights", "device")},
                "weights": weights_digest(conf["model"]["weights"]) if conf["model"]["name"] == "mgnet" else None,
                "features": features.name,
            },
        )
        check_provenance(run_dir / "sfm", {"pairs": db_pairs.name, "triangulation": triangulation_conf})
        results_path = run_dir / f"Aachen_mgnet-hloc_{name}_{loc_name}"
        seeded = {  # results file -> its localization conf (RANSAC seed k)
            results_path if k == 0 else results_path.with_name(f"{results_path.stem}_seed{k}.txt"): (
                localization.with_seed(localization_conf, k)
            )
            for k in range(localization_runs)
        }
        for path, loc_conf in seeded.items():
            check_provenance(path, {"localization": loc_conf})
        with stage(f"matching-db/{name}"):
            sfm_matches = match_features.main(
                conf, db_pairs, features, matches=run_dir / "matches-db.h5", intrinsics=intrinsics, scheduler=scheduler
            )
        with stage(f"triangulation/{name}"):
            sfm = triangulation.main(
                run_dir / "sfm", reference, images, db_pairs, features, sfm_matches, triangulation_conf
            )
        with stage(f"matching-query/{name}"):
            loc_matches = match_features.main(
                conf,
                loc_pairs,
                features,
                matches=run_dir / "matches-query.h5",
                intrinsics=intrinsics,
                scheduler=scheduler,
            )
        with stage(f"localization/{name}"):
            results[name] = [
                localization.main(sfm, query_lists, loc_pairs, features, loc_matches, path, loc_conf)
                for path, loc_conf in seeded.items()
            ]
        localized_from[name] = (sfm, loc_matches)

    gt = Path(gt) if gt else dataset / make_aachen_like.GT_NAME
    if not gt.exists():
        logger.info(
            "No ground truth (%s): submit %s to visuallocalization.net.",
            gt,
            ", ".join(str(paths[0]) for paths in results.values()),
        )
        return None
    with stage("evaluation"):
        max_error = localization_conf["estimation"]["ransac"]["max_error"]
        gt_poses = read_poses(gt)
        correspondences = {
            n: evaluation.correspondence_accuracy(sfm, queries, loc_pairs, features, m, gt_poses, max_error)
            for n, (sfm, m) in localized_from.items()
        }
        summaries = evaluation.main(
            results, gt, outputs, query_lists, correspondences=correspondences, max_error_px=max_error
        )
        retrieval = evaluation_of_retrieval(reference, queries, gt_poses, loc_pairs)
    report = {
        "accuracy": summaries,
        "retrieval": retrieval,
        "triangulation": {n: json.loads((outputs / n / "sfm" / "summary.json").read_text()) for n in matchers},
        "weights": {  # which MGNet weights localized what
            n: weights_record(matcher_conf("mgnet", mgnet_weights.get(n, weights), None)["model"]["weights"])
            for n in matchers
            if n in mgnet_weights or runs_mgnet(n)
        },
    }
    report["provenance"] = run_record(sorted({r["path"] for r in report["weights"].values() if r["path"] != "random"}))
    atomic_write_text(outputs / "report_full.json", json.dumps(report, indent=2) + "\n")
    return report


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
    """mgnet_hloc.adapt of `weights` to the reference model in outputs/sfm_reference (its
    database images only), in outputs/adapt-STEPS; the augmented images' SIFT is
    `feature_conf`, the features' own."""
    conf = adaptation.confs[conf] if isinstance(conf, str) else conf
    conf = {**conf, "build": {**conf["build"], "features": feature_conf}}
    base = weights or "default"
    if base == "random":
        raise ValueError("--adapt needs trained weights to start from, not --weights random.")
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
    """The dataset folder: given, the demo scene, or a Strecha scene made Aachen-like."""
    if dataset is not None:
        if not Path(dataset).is_dir():
            raise FileNotFoundError(f"Dataset folder {dataset} does not exist or is not a folder (--dataset).")
        return Path(dataset)
    if scene is None:
        return demo.main(outputs / "dataset", demo_conf)
    target = outputs / "dataset"
    if not (target / make_aachen_like.GT_NAME).exists():
        if not Path(scene).is_dir():
            raise FileNotFoundError(f"Strecha scene folder {scene} does not exist (--scene).")
        make_aachen_like.main(Path(scene), target, max_size=scene_max_size)
    return target


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, help="Aachen v1.0 / v1.1 folder (default: the built-in demo)")
    parser.add_argument(
        "--scene",
        type=Path,
        help="instead of --dataset: a Strecha scene folder made Aachen-like, e.g. strecha/fountain-P11",
    )
    add_option(
        parser,
        "--scene_max_size",
        "--scene-max-size",
        type=int,
        help="downscale the scene's images to this longer side",
    )
    parser.add_argument("--demo", default="default", choices=list(demo.confs), help="demo scene variant (no --dataset)")
    parser.add_argument("--outputs", type=Path, default=Path("outputs/aachen"))
    parser.add_argument("--matcher", nargs="+", default=["mgnet"], choices=MATCHERS)
    add_option(
        parser, "--query_pairs", "--query-pairs", type=Path, help="retrieval pairs, e.g. pairs-query-netvlad50.txt"
    )
    add_option(
        parser,
        "--num_covis",
        "--num-covis",
        type=positive_int,
        default=20,
        help="covisibility pairs per database image",
    )
    add_option(
        parser, "--num_loc", "--num-loc", type=positive_int, default=50, help="retrieved database images per query"
    )
    parser.add_argument("--gt", type=Path, help="ground-truth poses in the results format")
    parser.add_argument("--device", help="MGNet's device (default: CUDA when available)")
    parser.add_argument("--weights", help="MGNet checkpoint path ('random': untrained; default: the package's)")
    parser.add_argument("--features", default="sift-4096", choices=list(extract_features.confs))
    parser.add_argument(
        "--verification",
        default="poses",
        choices=list(triangulation.confs),
        help="two-view verification before triangulation (default: epipolar, known poses)",
    )
    add_option(
        parser,
        "--ransac_thresh",
        "--ransac-thresh",
        type=float,
        default=12.0,
        help="absolute pose RANSAC max error (px)",
    )
    add_option(
        parser,
        "--covisibility_clustering",
        "--covisibility-clustering",
        action="store_true",
        help="localize against each cluster of co-visible retrieved images, keep the best",
    )
    parser.add_argument(
        "--scheduler",
        help="extraction and matching on a Dask cluster: the scheduler's address (tcp://host:8786) "
        "or local:N for N local worker processes",
    )
    add_option(
        parser,
        "--adapt",
        nargs="?",
        type=positive_int,
        const=adaptation.confs["default"]["train"]["max_steps"],
        metavar="STEPS",
        help="adapt MGNet to the database images first (mgnet_hloc.adapt, STEPS training steps, default "
        f"{adaptation.confs['default']['train']['max_steps']}) and localize with it too, as mgnet-adapted",
    )
    add_option(
        parser,
        "--adapt_minutes",
        "--adapt-minutes",
        type=float,
        help=f"the adaptation's training time budget (default {adaptation.confs['default']['train']['max_minutes']})",
    )
    add_option(
        parser,
        "--localization_runs",
        "--localization-runs",
        type=positive_int,
        default=1,
        help="localize each query this many times with RANSAC seeds 0, 1, ...; the report pools them",
    )
    add_option(
        parser,
        "--adapt_conf",
        "--adapt-conf",
        default="default",
        choices=list(adaptation.confs),
        help="the adaptation's recipe (mgnet_hloc.adapt.confs; gpu: bigger batches, more steps)",
    )
    args = parser.parse_args(argv)
    dataset = prepare_dataset(args.dataset, args.scene, args.outputs, args.scene_max_size, args.demo)
    loc_conf = localization.conf_from_options(args.ransac_thresh, args.covisibility_clustering)
    run(
        dataset,
        args.outputs,
        args.matcher,
        args.query_pairs,
        args.num_covis,
        args.num_loc,
        args.gt,
        args.device,
        args.weights,
        extract_features.confs[args.features],
        triangulation.confs[args.verification],
        loc_conf,
        scheduler=args.scheduler,
        adapt=args.adapt,
        adapt_conf=args.adapt_conf,
        adapt_minutes=args.adapt_minutes,
        localization_runs=args.localization_runs,
    )


if __name__ == "__main__":
    main()
