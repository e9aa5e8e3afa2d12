"""Adapt MGNet to a map before localizing in it: fine-tune on the map's own database pairs.

    python -m mgnet_hloc.training.adapt --reference sfm_reference --image_dir images_upright \\
        --features feats-sift-4096.h5 --export_dir outputs/adapt --steps 300 --minutes 6

The reference model (a COLMAP model folder, or an NVM file with --intrinsics, as
mgnet_hloc.nvm reads them) gives the database images with their poses and cameras. Every
covisible pair of them (relative rotation <= max_rotation_deg, and at least min_covisible
shared 3D points where the model has points) is a training pair labelled by its known
poses (mgnet_hloc.training.data.build), once from the given features and once per augmentation
(SIFT re-extracted on an image made query-like: darker, blurred, noisy, scaled by 0.5 to
1, rotated; mgnet_hloc.training.data.augment). Every `heldout_every`-th database image is held
out: its pairs are never trained on and choose the stopping point (mgnet_hloc.training.train's
selection score: RANSAC AUC@5 of the held-out pairs, with true and with guessed
intrinsics), each pair as it is and with the held-out image made a night query. The
base weights are scored on the same pairs first, so the result is never worse there
than the base. Only the database images named by the reference model and
their entries in the features file are read; queries and their ground truth never.

Written to --export_dir: data/ (the training and held-out sets, the augmented SIFT), train/
(mgnet_hloc.training.train's last.pt, best.pt, log.jsonl, loss_curve.png), base_validation.json
and mgnet_adapted.pt, a checkpoint whose metadata["adaptation"] records the map (digests
of the reference model and of the database images), the steps, the data and the base
weights. A re-run resumes where a killed one stopped; a re-run with other input into the
same folder is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pprint
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py

from .. import logger
from .. import extract_features
from ..atomic import atomic_write_text
from ..cli import entry_point, make_parser
from ..checkpoint import DEFAULT_WEIGHTS, model_from_checkpoint, read_checkpoint, resolve_device, save_checkpoint
from .data import build
from .data.oanet import OANetWriter
from .data.scenes import load_colmap_scene, select_pairs
from ..nvm import read_nvm
from ..provenance import record_or_compare
from .train import default_conf as train_defaults, main as train, real_validation_sets, selection_score, validate

ADAPTED_NAME = "mgnet_adapted.pt"

NIGHTS = {"night_probability": 0.5}  # phone nights drawn by mgnet_hloc.training.night.training_conf
confs = {
    # For the CPU: short bf16 fine-tuning of the whole network on each pair's full set of
    # mutual matches (zero padding masked, batch norms frozen).
    "default": {
        "build": {
            **build.confs["sift-nn"],
            "augmentations": 3,
            "augmentation": NIGHTS,
            "min_inliers": 15,
        },
        "heldout_every": 4,  # database images 1, 5, 9, ... (in name order) are held out
        # Held-out sets: each pair as given and once with its held-out image made a night
        # query (augmented, darkened) against the other, as database image, unchanged.
        "heldout": {
            "augmentations": 1,
            "augmented_views": "first",
            "augmentation": {**NIGHTS, "night_probability": 1.0},
            "min_inliers": 8,
            "both_directions": False,
        },
        "train": {
            "batch_size": 4,
            "num_correspondences": 2048,
            "padding": "zeros",
            "lr": 1e-4,
            "warmup_steps": 10,
            "schedule": "plateau",
            "patience": 3,
            "decay_factor": 0.5,
            "max_steps": 300,
            "max_minutes": 6.0,
            "geometric_loss_start": 0,
            "validation_every": 25,
            # RANSAC runs per held-out pair: a held-out set has tens of pairs, and with one
            # run the scores of successive checkpoints differ by RANSAC's noise alone
            "validation_ransac_runs": 5,
            "checkpoint_every": 25,
            "log_every": 5,
            "num_workers": 0,
            "precision": "bf16",
            "guessed_intrinsics_probability": 0.5,
        },
    },
}
# For a GPU: bigger batches, more steps, the same recipe otherwise.
confs["gpu"] = {
    **confs["default"],
    "train": {**confs["default"]["train"], "batch_size": 16, "max_steps": 2000, "max_minutes": 10.0, "num_workers": 4},
}


def file_digest(paths: list[Path], root: Path | None = None) -> str:
    """SHA-1 over the files' names (relative to root) and bytes, in the given order."""
    sha = hashlib.sha1()
    for path in paths:
        sha.update((path.relative_to(root) if root else Path(path.name)).as_posix().encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                sha.update(block)
    return sha.hexdigest()


def reference_model(reference: Path, output: Path, intrinsics: Path | None = None) -> tuple[Path, list[Path]]:
    """(COLMAP model folder, the files that define the reference): the folder itself, or
    an NVM file and its intrinsics list converted once into output/reference."""
    reference = Path(reference)
    if reference.is_dir():
        files = sorted(p for p in reference.iterdir() if p.stem in ("cameras", "images", "points3D", "rigs", "frames"))
        if not files:
            raise FileNotFoundError(f"Reference model {reference} holds no COLMAP model (cameras/images.bin or .txt).")
        return reference, files
    if reference.suffix.lower() != ".nvm":
        raise FileNotFoundError(f"Reference model {reference}: not a COLMAP model folder nor an .nvm file.")
    if intrinsics is None:
        raise ValueError(f"Reference model {reference} is an NVM file: give its intrinsics list (--intrinsics).")
    model_dir = output / "reference"
    if not (model_dir / "images.bin").exists():
        tmp = output / "reference.tmp"
        tmp.mkdir(parents=True, exist_ok=True)
        read_nvm(reference, intrinsics, skip_points=True).write(tmp)
        tmp.rename(model_dir)
    return model_dir, [reference, Path(intrinsics)]


def split_pairs(names: list[str], pairs: list[tuple[int, int]], every: int) -> tuple[list, list, list[str]]:
    """(training pairs, held-out pairs, held-out image names): images 1, 1 + every, ...
    of the sorted names are held out; a pair with one of them is a held-out pair, with a
    held-out image first (the query)."""
    order = sorted(range(len(names)), key=lambda k: names[k])
    heldout = {order[k] for k in range(1, len(order), every)}
    train_pairs = [p for p in pairs if not set(p) & heldout]
    heldout_pairs = [p if p[0] in heldout else p[::-1] for p in pairs if set(p) & heldout]
    return train_pairs, heldout_pairs, sorted(names[k] for k in heldout)


def check_record(path: Path, record: dict) -> None:
    """Write what the output folder is made from, or refuse when it was made from other input."""
    diff = record_or_compare(path, record)
    if diff:
        raise ValueError(f"{path.parent} was adapted from other input ({diff}): use a new --output.")


@dataclass
class MapSets:
    """The training and held-out sets built from a map's covisible database pairs."""

    data: Path  # train.h5 and heldout.h5, and their augmented features
    summaries: dict  # build.build_scene's summary of each, with its "total" of sets
    train_pairs: list
    heldout_pairs: list
    heldout_images: list[str]

    def record(self, features: Path, build_conf: dict) -> dict:
        """What the adapted checkpoint's metadata says of its data."""
        return {
            "features": str(features),
            "build": build_conf,
            "training_sets": self.summaries["train"]["total"],
            "training_pairs": len(self.train_pairs),
            "heldout_sets": self.summaries["heldout"]["total"],
            "heldout_pairs": len(self.heldout_pairs),
            "heldout_images": self.heldout_images,
        }


def main(
    reference: Path,
    images: Path,
    features: Path,
    output: Path,
    conf: dict | str = "default",
    weights: str | Path = "default",
    intrinsics: Path | None = None,
    steps: int | None = None,
    minutes: float | None = None,
    device: str | None = None,
) -> Path:
    """Adapt `weights` to the map of `reference` (its database images in `images`, their
    features in `features`); returns the path of the adapted checkpoint."""
    conf = confs[conf] if isinstance(conf, str) else conf
    train_conf = train_options(conf, steps, minutes)
    reference, images, features, output = Path(reference), Path(images), Path(features), Path(output)
    base = DEFAULT_WEIGHTS if weights == "default" else Path(weights)
    base_ckpt = read_checkpoint(base)
    train_conf["file_input"] = base_ckpt["conf"]["input_matches"]  # train on what the weights take
    check_inputs(images, features)
    output.mkdir(parents=True, exist_ok=True)
    logger.info(f"Adapting {base} to {reference} with configuration:\n{pprint.pformat(train_conf)}")

    views, covisible, the_map = read_map(reference, images, features, output, intrinsics)
    check_record(output / "adapt.json", input_record(the_map, features, base, conf, train_conf))
    sets = build_sets(conf, reference, views, covisible, images, features, output / "data")

    device = resolve_device(device)
    heldout = sets.data / "heldout.h5"
    base_results = base_validation(base, base_ckpt, heldout, train_conf, device, output / "base_validation.json")
    base_score = selection_score(base_results)
    best_path = fine_tune(base, base_ckpt, train_conf, sets.data / "train.h5", heldout, output / "train", device)
    best, last = read_checkpoint(best_path), read_checkpoint(output / "train" / "last.pt")
    chosen, chosen_step = choose_weights(base_score, best)
    model, _ = model_from_checkpoint(best_path if chosen == "adapted" else base)
    adaptation = {
        "map": {**the_map, "reference_path": str(reference), "images_path": str(images)},
        "base_weights": {"path": str(base), "sha1": file_digest([base])},
        "chosen": chosen,
        "steps": chosen_step,
        "trained_steps": last["step"],
        "train_seconds": last["elapsed_s"],
        "device": str(device),
        "data": sets.record(features, conf["build"]),
        "train": train_conf,
        "heldout_score": {"base": base_score, "adapted": best["best"]},
        "heldout": {"base": base_results, "adapted": validation_at(output / "train" / "log.jsonl", best["step"])},
    }
    out = save_checkpoint(
        output / ADAPTED_NAME, model, {"adaptation": adaptation, "base_metadata": base_ckpt.get("metadata", {})}
    )
    logger.info(
        f"Held-out pairs' selection score (RANSAC AUC@5): base {base_score:.3f}, adapted {best['best']:.3f} "
        f"at step {best['step']} of {last['step']} ({last['elapsed_s'] / 60:.1f} min); wrote the "
        f"{chosen} weights to {out}."
    )
    return out


def train_options(conf: dict, steps: int | None, minutes: float | None) -> dict:
    """conf["train"] with the given step and time budgets over its own."""
    train_conf = dict(conf["train"])
    if steps is not None:
        train_conf["max_steps"] = int(steps)
    if minutes is not None:
        train_conf["max_minutes"] = float(minutes)
    if train_conf["max_steps"] < 1:
        raise ValueError(f"--steps must be at least 1, got {train_conf['max_steps']}")
    return train_conf


def check_inputs(images: Path, features: Path) -> None:
    """The image folder and the features file exist."""
    if not images.is_dir():
        raise FileNotFoundError(f"Image folder {images} does not exist (--images).")
    if not features.is_file():
        raise FileNotFoundError(f"Features file {features} does not exist (--features).")


def read_map(
    reference: Path, images: Path, features: Path, output: Path, intrinsics: Path | None
) -> tuple[list, dict, dict]:
    """(views, covisibility, the map's digests) of the reference's database images; an
    error naming those the features file lacks."""
    model_dir, model_files = reference_model(reference, output, intrinsics)
    views, covisible = load_colmap_scene(model_dir, images)
    names = [v.image_path.relative_to(images).as_posix() for v in views]
    with h5py.File(features, "r") as f:
        missing = [n for n in names if n not in f]
    if missing:
        raise ValueError(
            f"Features file {features} lacks {len(missing)} database images of {reference}: "
            f"{', '.join(missing[:5])}" + (" ..." if len(missing) > 5 else "")
        )
    the_map = {
        "reference": file_digest(model_files),
        "images": file_digest([v.image_path for v in views], images),
        "num_images": len(views),
    }
    return views, covisible, the_map


def input_record(the_map: dict, features: Path, base: Path, conf: dict, train_conf: dict) -> dict:
    """What an output folder is adapted from (the budgets aside: a re-run may extend them)."""
    return {
        "map": the_map,
        "features": features.name,
        "base_weights": file_digest([base]),
        "build": conf["build"],
        "heldout_every": conf["heldout_every"],
        "heldout": conf["heldout"],
        "train": {k: v for k, v in train_conf.items() if k not in ("max_steps", "max_minutes")},
    }


def build_sets(
    conf: dict, reference: Path, views: list, covisible: dict, images: Path, features: Path, data: Path
) -> MapSets:
    """Split the covisible database pairs into training and held-out ones and write their
    sets into `data` (resuming what is there); an error when either is empty."""
    build_conf = conf["build"]
    names = [v.image_path.relative_to(images).as_posix() for v in views]
    pairs = select_pairs(
        views, build_conf["max_rotation_deg"], covisible, build_conf["min_covisible"] if covisible else 0
    )
    train_pairs, heldout_pairs, heldout_images = split_pairs(names, pairs, conf["heldout_every"])
    if not train_pairs or not heldout_pairs:
        raise ValueError(
            f"Reference model {reference}: {len(pairs)} covisible database pairs, {len(train_pairs)} to train on "
            f"and {len(heldout_pairs)} held out; adaptation needs both (more database images)."
        )
    heldout_conf = {**build_conf, **conf["heldout"]}
    summaries = {}
    for name, subset, subset_conf in (("train", train_pairs, build_conf), ("heldout", heldout_pairs, heldout_conf)):
        with OANetWriter(data / f"{name}.h5", flush_items=64) as writer:
            augmented = data / f"{name}-augmented-features.h5"
            summaries[name] = build.build_scene(
                writer, "map", views, images, features, subset_conf, covisible, subset, augmented
            )
            summaries[name]["total"] = writer.length + len(writer.buffer)
    for name, s in summaries.items():
        if not s["total"]:
            raise ValueError(
                f"Reference model {reference}: none of the {s['sets']} {name} sets has {build_conf['min_inliers']} "
                "ground-truth inliers among its mutual nearest neighbours (wrong poses, cameras or features?)."
            )
    logger.info(
        f"{summaries['train']['total']} training sets from {len(train_pairs)} pairs, {summaries['heldout']['total']} "
        f"held-out sets from {len(heldout_pairs)} pairs (held-out images: {', '.join(heldout_images)})."
    )
    return MapSets(data, summaries, train_pairs, heldout_pairs, heldout_images)


def base_validation(base: Path, base_ckpt: dict, heldout: Path, train_conf: dict, device, path: Path) -> dict:
    """The base weights' results on the held-out sets, validated as train.main validates the
    adapted ones; computed once and kept in `path`."""
    if path.exists():
        return json.loads(path.read_text())
    val_sets = real_validation_sets([heldout], train_conf["file_input"], base_ckpt["conf"]["side_information"])
    model, _ = model_from_checkpoint(base)
    model = model.to(device)
    full = {**train_defaults, **train_conf}
    results = {
        n: validate(model, ds, device, 1, *(full[k] for k in ("ransac_threshold_px", "validation_ransac_runs")))
        for n, ds in val_sets.items()
    }
    atomic_write_text(path, json.dumps(results, indent=1) + "\n")
    return results


def fine_tune(
    base: Path, base_ckpt: dict, train_conf: dict, train_file: Path, heldout: Path, output: Path, device
) -> Path:
    """train.main from the base weights on the training sets, validated on the held-out
    ones (its best.pt is the best held-out checkpoint); returns best.pt's path."""
    model_conf = {k: v for k, v in base_ckpt["conf"].items() if k != "input_matches"}
    return train(
        {**train_conf, "model": model_conf, "init_weights": str(base)},
        [str(train_file)],
        output,
        [heldout],
        str(device),
    )


def choose_weights(base_score: float, best: dict) -> tuple[str, int]:
    """Which weights the map gets: ("adapted", its step) when the best checkpoint's held-out
    selection score (best["best"]) beats the base weights', else ("base", 0): on a tie the
    base weights stay."""
    if best["best"] > base_score:
        return "adapted", best["step"]
    return "base", 0


def validation_at(log_path: Path, step: int) -> dict:
    """{set: results} of the validation at `step` in a train.main log."""
    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    return {r["set"]: r for r in rows if r["kind"] == "validation" and r["step"] == step}


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.training.adapt", __doc__)
    parser.add_argument("--reference", type=Path, required=True, help="COLMAP model folder, or an .nvm file")
    parser.add_argument("--intrinsics", type=Path, help="the NVM's intrinsics list (database_intrinsics.txt)")
    parser.add_argument("--image_dir", type=Path, required=True, help="the folder the model's image names start at")
    parser.add_argument("--features", type=Path, required=True, help="HLoc-layout features of the database images")
    parser.add_argument("--export_dir", type=Path, required=True, help="output folder (data/, train/, the weights)")
    parser.add_argument("--weights", default="default", help="checkpoint to adapt ('default': the package's)")
    parser.add_argument("--conf", default="default", choices=list(confs), help="the adaptation recipe")
    parser.add_argument(
        "--feature_conf",
        default="sift-4096",
        choices=list(extract_features.confs),
        help="the extraction conf of --features, for the augmented images",
    )
    parser.add_argument("--steps", type=int, help="training steps (default: the conf's)")
    parser.add_argument("--minutes", type=float, help="training time budget (default: the conf's)")
    parser.add_argument("--device", help="MGNet's device (default: CUDA when available)")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.training.adapt` with these arguments."""
    args = parser().parse_args(argv)
    conf = confs[args.conf]
    conf = {**conf, "build": {**conf["build"], "features": args.feature_conf}}
    main(
        args.reference,
        args.image_dir,
        args.features,
        args.export_dir,
        conf,
        args.weights,
        args.intrinsics,
        args.steps,
        args.minutes,
        args.device,
    )


if __name__ == "__main__":
    sys.exit(cli())
