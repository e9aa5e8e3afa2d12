"""Train MGNet: the paper's recipe, resumable, with validation, logs and a loss curve.

    python -m mgnet_hloc.train --config configs/train-paper.json --data synthetic \
        --data strecha-train.h5 --export_dir outputs/train

`--data` takes "synthetic" (the unlimited generator) or OANet-layout HDF5 files (the
YFCC100M / SUN3D dumps of OANet, CLNet and U-Match, or files written by
`python -m mgnet_hloc.data.build`). `--val` files are real pairs, each validated twice: with
their true intrinsics and with the guessed pinhole (as inside HLoc). The output folder holds
last.pt (resumed from when present), best.pt, log.jsonl and loss_curve.png. best.pt is
chosen by the mean AUC@5 of the pose from RANSAC on the kept matches over the real
validation sets (synthetic mAP@5 when there are none).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .checkpoint import read_checkpoint, resolve_device, save_checkpoint
from .cli import entry_point, make_parser
from .data import INLIER_THRESHOLD, PairCollator, check_padding, with_guessed_intrinsics
from .data.oanet import ITEM_GROUPS, OANetDataset, confs as oanet_confs
from .data.synthetic import SyntheticValidationSet, sample_pair, pair_rng
from .geometry import mean_focal, pose_auc, pose_map, ransac_pose_errors, recover_pose, relative_pose_error
from .losses import mgnet_loss
from .model import MGNet, model_input
from .side_information import MATCH_SOURCES, input_channel_names, side_inputs

# The paper's recipe (Implementation Details): also the GPU preset.
default_conf = {
    "model": {},
    "loss": {"beta": 0.5},
    "batch_size": 32,
    "num_correspondences": 2000,
    # Pairs with fewer correspondences: "repeat" random ones of their own; "zeros": pad,
    # and the network masks the padding, so that it sees each pair's own set as at
    # inference (then the batch norms keep their running statistics: fine-tuning only,
    # batch statistics would count the padding).
    "padding": "repeat",
    "lr": 1e-3,
    "warmup_steps": 10_000,  # linear warm-up
    "decay_every": 20_000,  # then lr x decay_factor every decay_every steps
    "decay_factor": 0.4,
    "max_steps": 500_000,
    "max_minutes": None,  # also stop once this much training time (resumed runs included) is spent
    # "step": x decay_factor every decay_every steps after the warm-up (the paper); "plateau":
    # x decay_factor only after `patience` validations without a better selection score.
    "schedule": "step",
    "patience": 2,
    "geometric_loss_start": 20_000,  # OANet / CLNet start L_e once the classifier is sane
    "data_weights": None,  # sampling weight per --data source (default: equal)
    # Which matches of an OANet-layout file to train on: "mutual" nearest neighbours (what
    # mgnet_hloc's matcher feeds MGNet), "all" nearest neighbours (OANet's input) or
    # "mutual+adalam" (the mutual ones and the other ones AdaLAM accepts); the weights'
    # input_matches.
    "file_input": "mutual",
    # share of file items normalized with the guessed pinhole (HLoc passes no intrinsics)
    "guessed_intrinsics_probability": 0.0,
    # "bf16": forward and backward under bfloat16 autocast (eight-point, verification and
    # loss in float32); "fp32": plain float32
    "precision": "fp32",
    # a checkpoint to start from (fine-tuning); input channels it lacks start at zero
    "init_weights": None,
    "ransac_threshold_px": 1.0,  # validation: RANSAC on the kept matches
    # RANSAC runs per validation pair, each a seeded sample (geometry.ransac_pose_errors): the
    # AUCs count every run, so more runs make the selection score less noisy
    "validation_ransac_runs": 1,
    "validation_every": 5_000,
    "validation_pairs": 200,  # fixed synthetic pairs, plus every --val file
    "checkpoint_every": 1_000,
    "log_every": 50,
    "num_workers": 4,
    "seed": 0,
}


def lr_factor(step: int, conf: dict, decays: int = 0) -> float:
    """Linear warm-up to 1, then x decay_factor every decay_every steps ("step"), or
    x decay_factor per decay that validation called for ("plateau")."""
    if step < conf["warmup_steps"]:
        return (step + 1) / conf["warmup_steps"]
    if conf.get("schedule") == "plateau":
        return conf["decay_factor"] ** decays
    return conf["decay_factor"] ** ((step - conf["warmup_steps"]) // conf["decay_every"])


def load_initial_weights(model: MGNet, path: Path) -> None:
    """Weights of a checkpoint into `model`; the input channels of the perceptrons are
    matched by name (side_information.input_channel_names, then iteration 2's prior), and
    those the checkpoint lacks (side inputs it was not trained with) start at zero, so that
    the network computes what the checkpoint's does. A channel of the checkpoint that this
    network lacks is an error."""
    ckpt = read_checkpoint(path)
    inputs = {
        "checkpoint": input_channel_names(ckpt["conf"].get("side_information", ())),
        "network": input_channel_names(model.conf["side_information"]),
    }
    own = model.state_dict()
    for key, value in ckpt["state_dict"].items():
        if key not in own:
            raise ValueError(f"{path}: parameter {key} does not exist in this network")
        target = own[key]
        if key.endswith("perceptron.weight") and value.shape[0] == target.shape[0]:
            names = {}  # the name of each input channel of this perceptron, in both
            for which, weight in (("checkpoint", value), ("network", target)):
                names[which] = inputs[which] + ["prior"] * (weight.shape[1] - len(inputs[which]))
                if weight.shape[1] not in (len(inputs[which]), len(inputs[which]) + 1):
                    raise ValueError(f"{path}: parameter {key} of the {which} has {weight.shape[1]} input channels")
            dropped = [name for name in names["checkpoint"] if name not in names["network"]]
            if dropped:
                raise ValueError(f"{path}: this network has no input channel {dropped} of the checkpoint ({key})")
            target.zero_()
            for j, name in enumerate(names["network"]):
                if name in names["checkpoint"]:
                    target[:, j] = value[:, names["checkpoint"].index(name)]
        elif value.shape == target.shape:
            target.copy_(value)
        else:
            raise ValueError(
                f"{path}: parameter {key} has shape {tuple(value.shape)}, this network's {tuple(target.shape)}"
            )


def file_conf(file_input: str, side_information: Sequence[str], **options) -> dict:
    """The OANetDataset conf of `file_input` (a key of data.oanet.confs) for a network with these
    side inputs: the items hold what it reads."""
    computed = {name: name in side_information for name in ("neighbor_consistency", "adalam")}
    return {**oanet_confs[file_input], **computed, **options}


class RealPairs(torch.utils.data.Dataset):
    """Real validation pairs of an OANet-layout file: the network's input normalized with
    the true or the guessed intrinsics; "true_correspondences" and "K0", "K1" always the
    true ones (the pose is estimated in the true cameras)."""

    def __init__(self, path: Path, file_input: str, intrinsics: str = "true", side_information: Sequence[str] = ()):
        self.pairs = OANetDataset(path, file_conf(file_input, side_information))
        self.guessed = intrinsics == "guessed"

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        item = self.pairs[index]
        if self.guessed:
            guessed = with_guessed_intrinsics(item, item["image_size0"], item["image_size1"])
            item = {**guessed, "true_correspondences": item["correspondences"], "K0": item["K0"], "K1": item["K1"]}
        return item


class MixedPairs(torch.utils.data.IterableDataset):
    """An endless stream of training items drawn from several sources by weight.

    A source is "synthetic" or an OANet-layout file (items drawn uniformly at random).
    Item i of worker w comes from a generator seeded by (seed, w, i), so a resumed run
    (seed offset by its step) does not replay the same items.
    """

    def __init__(
        self,
        sources: list[str],
        weights: list[float] | None,
        seed: int,
        num_correspondences: int,
        file_input: str = "mutual",
        guessed_intrinsics_probability: float = 0.0,
        side_information: Sequence[str] = (),
    ):
        super().__init__()
        self.sources, self.seed, self.n = list(sources), seed, num_correspondences
        w = np.asarray(weights if weights is not None else [1.0] * len(sources), np.float64)
        if len(w) != len(self.sources) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"data_weights {weights} do not fit the data sources {sources}")
        self.weights = w / w.sum()
        conf = file_conf(file_input, side_information, guessed_intrinsics_probability=guessed_intrinsics_probability)
        self.datasets = {s: OANetDataset(Path(s), conf) for s in self.sources if s != "synthetic"}

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker = 0 if info is None else info.id
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, worker]))
        index = 0
        while True:
            source = self.sources[rng.choice(len(self.sources), p=self.weights)]
            if source == "synthetic":
                yield sample_pair(pair_rng(self.seed * 1000 + worker, index), self.n)
            else:
                dataset = self.datasets[source]
                yield dataset[int(rng.integers(len(dataset)))]
            index += 1


def check_side_inputs(model: MGNet, files: list[OANetDataset]) -> None:
    """Every file holds what the network's side inputs are computed from (an error naming
    the file and the input otherwise, before any training)."""
    for dataset in files:
        missing = [name for name in model.conf["side_information"] if MATCH_SOURCES[name] not in dataset.side_keys]
        if missing:
            groups = sorted({g for name in missing for g in ITEM_GROUPS[MATCH_SOURCES[name]]})
            raise ValueError(
                f"{dataset.path} has no group {groups}, which the side input(s) {missing} of this network are computed "
                "from: rebuild it with python -m mgnet_hloc.data.build (it writes them), or train without them."
            )


def set_training_mode(model: MGNet, conf: dict) -> None:
    """model.train(), with frozen batch-norm statistics when the padding is masked."""
    model.train()
    if conf["padding"] == "zeros":
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()


def batch_input(model: MGNet, batch: dict) -> torch.Tensor:
    """The network input (B, N, 4 + s) of a collated batch."""
    names = model.conf["side_information"]
    return model_input(batch["correspondences"], names, **side_inputs(names, batch, what="The weights being trained"))


@torch.no_grad()
def validate(
    model: MGNet, dataset, device, batch_size: int = 8, ransac_threshold_px: float = 1.0, ransac_runs: int = 1
) -> dict:
    """On held-out pairs: mAP@5/10/20 and AUC@5/10/20 of the pose from the estimated E and
    the kept correspondences, AUC@5/10/20 of the pose from RANSAC on the kept matches
    (real pairs with intrinsics; threshold in pixels over the mean focal; `ransac_runs`
    seeded samples per pair, all counted), and precision /
    recall of the kept ones. Deterministic: the collate's order of each pair's
    correspondences, which RANSAC's result depends on, comes from a fixed seed."""
    model.eval()
    errors, ransac_errors, tp, fp, fn = [], [], 0, 0, 0
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, collate_fn=PairCollator(None))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        batches = list(loader)
    for batch in batches:
        out = model(batch_input(model, batch).to(device))
        keep = (out["scores"] > model.conf["keep_threshold"]).cpu() & batch["mask"]
        label = (batch["epipolar_distance"] < INLIER_THRESHOLD) & batch["mask"]
        tp += int((keep & label).sum())
        fp += int((keep & ~label).sum())
        fn += int((~keep & label).sum())
        for b in range(len(keep)):
            corr = batch["correspondences"][b][keep[b]].numpy()
            pose = recover_pose(out["essential"][b].cpu().numpy(), corr[:, :2], corr[:, 2:])
            R_gt, t_gt = batch["R"][b].numpy(), batch["t"][b].numpy()
            errors.append(max(relative_pose_error(*pose, R_gt, t_gt)) if pose is not None else np.inf)
            if "K0" not in batch:
                continue
            true = batch["true_correspondences"][b] if "true_correspondences" in batch else batch["correspondences"][b]
            true = true[keep[b]].numpy()
            focal = mean_focal(batch["K0"][b].numpy(), batch["K1"][b].numpy())
            runs = ransac_pose_errors(
                true[:, :2], true[:, 2:], R_gt, t_gt, ransac_threshold_px / focal, runs=ransac_runs, seed=0
            )
            ransac_errors.extend(max(e) for e in runs)
    m = pose_map(errors)
    a = pose_auc(errors)
    results = {
        "mAP5": m[0],
        "mAP10": m[1],
        "mAP20": m[2],
        "AUC5": a[0],
        "AUC10": a[1],
        "AUC20": a[2],
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "pairs": len(errors),
    }
    if ransac_errors:
        r = pose_auc(ransac_errors)
        results.update({"AUC5_ransac": r[0], "AUC10_ransac": r[1], "AUC20_ransac": r[2]})
    return results


def real_validation_sets(
    paths: list[Path], file_input: str, side_information: Sequence[str] = ()
) -> dict[str, RealPairs]:
    """Each real validation file twice: "<stem>" with its true intrinsics and
    "<stem>-guessed" with the guessed pinhole (as inside HLoc), for a network with these
    side inputs."""
    sets = {}
    for path in paths:
        sets[Path(path).stem] = RealPairs(Path(path), file_input, "true", side_information)
        sets[Path(path).stem + "-guessed"] = RealPairs(Path(path), file_input, "guessed", side_information)
    return sets


def selection_score(results: dict[str, dict]) -> float:
    """What best.pt maximizes: mean RANSAC AUC@5 over the real sets, else synthetic mAP@5."""
    real = [r["AUC5_ransac"] for name, r in results.items() if name != "synthetic"]
    return float(np.mean(real)) if real else results["synthetic"]["mAP5"]


def plot_log(log_path: Path, png_path: Path):
    """Loss terms, and per validation set its pose score (RANSAC AUC@5 on real sets, mAP@5
    on synthetic ones) and kept-match precision, against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    train = [r for r in rows if r["kind"] == "train"]
    val = [r for r in rows if r["kind"] == "validation"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    for key in ("total", "classification", "geometric"):
        ax0.plot([r["step"] for r in train], [r[key] for r in train], label=key)
    ax0.set_xlabel("step")
    ax0.set_ylabel("loss")
    ax0.set_yscale("log")
    ax0.legend()
    ax0.grid(alpha=0.3)
    for k, name in enumerate(dict.fromkeys(r["set"] for r in val)):
        rows_set = [r for r in val if r["set"] == name]
        key = "AUC5_ransac" if "AUC5_ransac" in rows_set[0] else "mAP5"
        steps = [r["step"] for r in rows_set]
        ax1.plot(steps, [r[key] for r in rows_set], marker="o", color=f"C{k}", label=f"{name} {key}")
        ax1.plot(steps, [r["precision"] for r in rows_set], ls="--", color=f"C{k}", label=f"{name} precision")
    ax1.set_xlabel("step")
    ax1.set_ylim(0, 1)
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    ax1.set_title("validation")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def read_config(path: Path) -> dict:
    """A JSON file of training options; keys that start with "_" are comments and dropped."""
    return {k: v for k, v in json.loads(Path(path).read_text()).items() if not k.startswith("_")}


def unknown_options(conf: dict) -> list[str]:
    """The keys of conf that are no training option (comments, "_..." keys, aside)."""
    return sorted(k for k in conf if k not in default_conf and not k.startswith("_"))


def main(
    conf: dict,
    data: list[str],
    output: Path,
    validation_files: list[Path] = (),
    device: str | None = None,
    max_steps: int | None = None,
) -> Path:
    """Train until conf["max_steps"] (or max_steps) or conf["max_minutes"]; returns the path of best.pt."""
    unknown = unknown_options(conf)
    if unknown:  # a misspelt option would silently train with the default
        raise ValueError(f"Unknown training options {unknown}; known: {sorted(default_conf)}.")
    conf = {**default_conf, **conf}
    if max_steps is not None:
        conf["max_steps"] = max_steps
    if not data:
        raise ValueError("no training data: pass --data synthetic and/or OANet-layout .h5 files")
    for source in data:
        if source != "synthetic" and not Path(source).is_file():
            raise FileNotFoundError(f"training data file {source} does not exist")
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    device = resolve_device(device or None)
    torch.manual_seed(conf["seed"])
    check_padding(conf["padding"])  # before any work, not in the first batch
    model = MGNet({**conf["model"], "input_matches": conf["file_input"]}).to(device)
    set_training_mode(model, conf)
    optimizer = torch.optim.Adam(model.parameters(), lr=conf["lr"])
    step, best, elapsed, decays, stale = 0, -1.0, 0.0, 0, 0
    last = output / "last.pt"
    if last.exists():
        ckpt = read_checkpoint(last)
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, best, elapsed = ckpt["step"], ckpt["best"], ckpt.get("elapsed_s", 0.0)
        decays, stale = ckpt.get("decays", 0), ckpt.get("stale", 0)
        logger.info(f"Resuming from {last} at step {step}.")
    elif conf["init_weights"]:
        load_initial_weights(model, Path(conf["init_weights"]))
        logger.info(f"Starting from the weights of {conf['init_weights']}.")
    # step 0: a fresh schedule; on resume, continue from the saved step (the optimizer state
    # holds each group's initial_lr)
    schedule = {"decays": decays}
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, conf, schedule["decays"]), last_epoch=step - 1
    )
    val_sets = {}
    if not model.conf["side_information"]:  # synthetic pairs have no descriptors
        val_sets["synthetic"] = SyntheticValidationSet(
            conf["validation_pairs"], num_correspondences=conf["num_correspondences"]
        )
    val_sets.update(real_validation_sets(validation_files, conf["file_input"], model.conf["side_information"]))
    if not val_sets:
        raise ValueError("a network with side information needs real validation pairs (--val)")
    stream = MixedPairs(
        data,
        conf["data_weights"],
        conf["seed"] + step,
        conf["num_correspondences"],
        conf["file_input"],
        conf["guessed_intrinsics_probability"],
        model.conf["side_information"],
    )
    check_side_inputs(
        model, [*stream.datasets.values(), *(v.pairs for v in val_sets.values() if isinstance(v, RealPairs))]
    )
    loader = torch.utils.data.DataLoader(
        stream,
        batch_size=conf["batch_size"],
        num_workers=conf["num_workers"],
        collate_fn=PairCollator(conf["num_correspondences"], conf["padding"]),
        persistent_workers=conf["num_workers"] > 0,
    )
    metadata = {
        "conf": conf,
        "data": list(data),
        "device": str(device),
        "torch": str(torch.__version__),
        "machine": f"{platform.machine()} {platform.processor() or ''} {torch.get_num_threads()} threads".strip(),
    }

    def checkpoint(path: Path):
        save_checkpoint(
            path,
            model,
            {**metadata, "step": step, "elapsed_s": elapsed},
            optimizer=optimizer.state_dict(),
            step=step,
            best=best,
            elapsed_s=elapsed,
            decays=schedule["decays"],
            stale=stale,
        )

    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=conf["precision"] == "bf16")
    log = open(output / "log.jsonl", "a")
    progress = tqdm(total=conf["max_steps"], initial=step, desc="train", dynamic_ncols=True)
    t_last = time.time()
    running = []

    def out_of_budget() -> bool:
        return step >= conf["max_steps"] or (conf["max_minutes"] is not None and elapsed > 60 * conf["max_minutes"])

    for batch in loader:
        if out_of_budget():
            break
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        with autocast:
            out = model(batch_input(model, batch), batch["mask"] if conf["padding"] == "zeros" else None)
        losses = mgnet_loss(out, batch, conf["loss"], use_geometric=step >= conf["geometric_loss_start"])
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
        scheduler.step()
        step += 1
        now = time.time()
        elapsed += now - t_last
        t_last = now
        running.append({k: float(v.detach()) for k, v in losses.items()})
        progress.update(1)
        if step % conf["log_every"] == 0:
            row = {k: float(np.mean([r[k] for r in running])) for k in running[0]}
            if not all(math.isfinite(v) for v in row.values()):
                raise FloatingPointError(f"training diverged at step {step}: {row}")
            running = []
            row.update(kind="train", step=step, lr=scheduler.get_last_lr()[0], elapsed_s=elapsed)
            log.write(json.dumps(row) + "\n")
            log.flush()
            progress.set_postfix(loss=f"{row['total']:.3f}", lr=f"{row['lr']:.1e}")
        done = out_of_budget()
        if step % conf["validation_every"] == 0 or done:
            results = {
                name: validate(
                    model,
                    ds,
                    device,
                    8 if name == "synthetic" else 1,
                    conf["ransac_threshold_px"],
                    conf["validation_ransac_runs"],
                )
                for name, ds in val_sets.items()
            }
            set_training_mode(model, conf)
            score = selection_score(results)
            for name, r in results.items():
                log.write(json.dumps({"kind": "validation", "set": name, "step": step, **r}) + "\n")
                logger.info(
                    f"step {step} validation {name}: " + ", ".join(f"{k} {v:.3f}" for k, v in r.items() if k != "pairs")
                )
            log.write(json.dumps({"kind": "selection", "step": step, "score": score}) + "\n")
            log.flush()
            if score > best:
                best, stale = score, 0
                checkpoint(output / "best.pt")
            elif step >= conf["warmup_steps"]:
                stale += 1
                if conf["schedule"] == "plateau" and stale >= conf["patience"]:
                    schedule["decays"] += 1
                    stale = 0
                    logger.info(
                        f"step {step}: no better validation for {conf['patience']} rounds, "
                        f"learning rate x{conf['decay_factor']}"
                    )
            plot_log(output / "log.jsonl", output / "loss_curve.png")
        if step % conf["checkpoint_every"] == 0 or done:
            checkpoint(last)
        if done:
            break
    progress.close()
    log.close()
    if not (output / "best.pt").exists():
        checkpoint(output / "best.pt")
    logger.info(
        f"Trained {step} steps in {elapsed / 3600:.2f} h; best validation score {best:.3f}; checkpoints in {output}."
    )
    return output / "best.pt"


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.train", __doc__)
    parser.add_argument("--config", type=Path, help="JSON file of options over the paper's recipe")
    parser.add_argument(
        "--data", action="append", required=True, help='"synthetic" or an OANet-layout .h5 (repeatable)'
    )
    parser.add_argument("--val", action="append", type=Path, default=[], help="held-out OANet-layout .h5 (repeatable)")
    parser.add_argument(
        "--export_dir", type=Path, required=True, help="output folder (last.pt, best.pt, log.jsonl, loss_curve.png)"
    )
    parser.add_argument("--device", default=None, help="default: CUDA when available")
    parser.add_argument("--init_weights", type=Path, help="checkpoint to start from (fine-tuning)")
    parser.add_argument("--max_steps", type=int, default=None, help="training steps (default: the config's)")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.train` with these arguments."""
    args = parser().parse_args(argv)
    conf = read_config(args.config) if args.config else {}
    if args.init_weights:
        conf["init_weights"] = str(args.init_weights)
    main(conf, args.data, args.export_dir, args.val, args.device, args.max_steps)


if __name__ == "__main__":
    sys.exit(cli())
