"""Train MGNet: the paper's recipe, resumable, with validation, logs and a loss curve.

    python -m mgnet_hloc.training.train --config configs/train-paper.json --data synthetic \
        --data strecha-train.h5 --export_dir outputs/train

`--data` takes "synthetic" (the unlimited generator) or OANet-layout HDF5 files (the
YFCC100M / SUN3D dumps of OANet, CLNet and U-Match, or files written by
`python -m mgnet_hloc.training.data.build`). `--val` files are real pairs, each validated twice: with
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from .. import logger
from ..checkpoint import read_checkpoint, resolve_device, save_checkpoint
from ..cli import entry_point, make_parser
from .data import INLIER_THRESHOLD, PairCollator, check_padding, with_guessed_intrinsics
from .data.oanet import ITEM_GROUPS, OANetDataset, confs as oanet_confs
from .data.synthetic import SyntheticValidationSet, sample_pair, pair_rng
from ..poses import mean_focal, pose_auc, pose_map, ransac_pose_errors, recover_pose, relative_pose_error
from .losses import mgnet_loss
from ..matcher import keep_mask
from ..model import MGNet, model_input
from ..side_information import MATCH_SOURCES, input_channel_names, side_inputs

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
    # mgnet_hloc's matcher feeds MGNet), "all" nearest neighbours (OANet's input),
    # "mutual+adalam" (the mutual ones and the other ones AdaLAM accepts) or "mutual+ratio"
    # (the mutual ones and the others whose ratio is at most model.SUPERSET_RATIO); the
    # weights' input_matches.
    "file_input": "mutual",
    # share of file items normalized with the guessed pinhole (HLoc passes no intrinsics)
    "guessed_intrinsics_probability": 0.0,
    # "bf16": forward and backward under bfloat16 autocast (eight-point, verification and
    # loss in float32); "fp32": plain float32
    "precision": "fp32",
    # a checkpoint to start from (fine-tuning); input channels it lacks start at zero
    "init_weights": None,
    "ransac_threshold_px": 1.0,  # validation: RANSAC on the kept matches
    # RANSAC runs per validation pair, each a seeded sample (poses.ransac_pose_errors): the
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
                "from: rebuild it with python -m mgnet_hloc.training.data.build (it writes them), "
                "or train without them."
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
        keep = keep_mask(out["scores"], model.conf["keep_threshold"]).cpu() & batch["mask"]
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


@dataclass
class Progress:
    """What a checkpoint saves beside the weights, and a resumed run continues from."""

    step: int = 0
    best: float = -1.0  # the best selection score so far (best.pt's)
    elapsed: float = 0.0  # training seconds, resumed runs included
    decays: int = 0  # learning-rate decays the plateau schedule called for
    stale: int = 0  # validations since the last better one


@dataclass
class Run:
    """A training run once set up: the network, its optimizer and schedule, the data."""

    conf: dict
    output: Path
    device: torch.device
    model: MGNet
    optimizer: torch.optim.Optimizer
    progress: Progress
    scheduler: torch.optim.lr_scheduler.LRScheduler = None
    val_sets: dict = field(default_factory=dict)
    loader: torch.utils.data.DataLoader = None
    metadata: dict = field(default_factory=dict)


def main(
    conf: dict,
    data: list[str],
    output: Path,
    validation_files: list[Path] = (),
    device: str | None = None,
    max_steps: int | None = None,
) -> Path:
    """Train until conf["max_steps"] (or max_steps) or conf["max_minutes"]; returns the path of best.pt."""
    conf = training_conf(conf, data, max_steps)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    run = set_up(conf, data, output, validation_files, resolve_device(device or None))
    train_loop(run)
    if not (output / "best.pt").exists():
        save_progress(run, output / "best.pt")
    logger.info(
        f"Trained {run.progress.step} steps in {run.progress.elapsed / 3600:.2f} h; best validation score "
        f"{run.progress.best:.3f}; checkpoints in {output}."
    )
    return output / "best.pt"


def training_conf(conf: dict, data: list[str], max_steps: int | None = None) -> dict:
    """The recipe with conf's options over it; an error for an unknown option or missing data."""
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
    return conf


def set_up(conf: dict, data: list[str], output: Path, validation_files: list[Path], device: torch.device) -> Run:
    """The network (resumed from output/last.pt, else from conf["init_weights"] if any), its
    optimizer and learning-rate schedule, the validation sets and the training stream."""
    torch.manual_seed(conf["seed"])
    check_padding(conf["padding"])  # before any work, not in the first batch
    model = MGNet({**conf["model"], "input_matches": conf["file_input"]}).to(device)
    set_training_mode(model, conf)
    optimizer = torch.optim.Adam(model.parameters(), lr=conf["lr"])
    run = Run(conf, output, device, model, optimizer, resume(model, optimizer, output / "last.pt", conf))
    # step 0: a fresh schedule; on resume, continue from the saved step (the optimizer state
    # holds each group's initial_lr)
    run.scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, conf, run.progress.decays), last_epoch=run.progress.step - 1
    )
    run.val_sets = validation_sets(conf, model, validation_files)
    run.loader = training_loader(conf, model, data, run.progress.step, run.val_sets)
    run.metadata = {
        "conf": conf,
        "data": list(data),
        "device": str(device),
        "torch": str(torch.__version__),
        "machine": f"{platform.machine()} {platform.processor() or ''} {torch.get_num_threads()} threads".strip(),
    }
    return run


def resume(model: MGNet, optimizer: torch.optim.Optimizer, last: Path, conf: dict) -> Progress:
    """Load last.pt's weights, optimizer state and progress when it exists (else the
    initial weights of conf["init_weights"], if any); returns the progress."""
    if last.exists():
        ckpt = read_checkpoint(last)
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        logger.info(f"Resuming from {last} at step {ckpt['step']}.")
        return Progress(
            ckpt["step"], ckpt["best"], ckpt.get("elapsed_s", 0.0), ckpt.get("decays", 0), ckpt.get("stale", 0)
        )
    if conf["init_weights"]:
        load_initial_weights(model, Path(conf["init_weights"]))
        logger.info(f"Starting from the weights of {conf['init_weights']}.")
    return Progress()


def validation_sets(conf: dict, model: MGNet, validation_files: list[Path]) -> dict:
    """The fixed synthetic pairs (for a network without side inputs) and every real file."""
    sets = {}
    if not model.conf["side_information"]:  # synthetic pairs have no descriptors
        sets["synthetic"] = SyntheticValidationSet(
            conf["validation_pairs"], num_correspondences=conf["num_correspondences"]
        )
    sets.update(real_validation_sets(validation_files, conf["file_input"], model.conf["side_information"]))
    if not sets:
        raise ValueError("a network with side information needs real validation pairs (--val)")
    return sets


def training_loader(
    conf: dict, model: MGNet, data: list[str], step: int, val_sets: dict
) -> torch.utils.data.DataLoader:
    """Batches of the sources' stream, seeded by the step resumed from; every file checked
    to hold what the network's side inputs are computed from."""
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
    return torch.utils.data.DataLoader(
        stream,
        batch_size=conf["batch_size"],
        num_workers=conf["num_workers"],
        collate_fn=PairCollator(conf["num_correspondences"], conf["padding"]),
        persistent_workers=conf["num_workers"] > 0,
    )


def save_progress(run: Run, path: Path) -> None:
    """A checkpoint of the network, the optimizer and the progress."""
    p = run.progress
    save_checkpoint(
        path,
        run.model,
        {**run.metadata, "step": p.step, "elapsed_s": p.elapsed},
        optimizer=run.optimizer.state_dict(),
        step=p.step,
        best=p.best,
        elapsed_s=p.elapsed,
        decays=p.decays,
        stale=p.stale,
    )


def out_of_budget(conf: dict, progress: Progress) -> bool:
    """Whether max_steps are done or max_minutes of training time spent."""
    return progress.step >= conf["max_steps"] or (
        conf["max_minutes"] is not None and progress.elapsed > 60 * conf["max_minutes"]
    )


def train_loop(run: Run) -> None:
    """Train step by step, logging the losses every log_every steps, validating (and
    writing best.pt when better) every validation_every steps and writing last.pt every
    checkpoint_every steps, each also once the budget is spent."""
    conf, progress, output = run.conf, run.progress, run.output
    t_last, running = time.time(), []
    with (
        open(output / "log.jsonl", "a") as log,
        tqdm(total=conf["max_steps"], initial=progress.step, desc="train", dynamic_ncols=True) as bar,
    ):
        for batch in run.loader:
            if out_of_budget(conf, progress):
                break
            running.append(train_step(run, batch))
            now = time.time()
            progress.elapsed += now - t_last
            t_last = now
            bar.update(1)
            if progress.step % conf["log_every"] == 0:
                row = log_losses(run, log, running)
                running = []
                bar.set_postfix(loss=f"{row['total']:.3f}", lr=f"{row['lr']:.1e}")
            done = out_of_budget(conf, progress)
            if progress.step % conf["validation_every"] == 0 or done:
                if record_score(progress, validation_round(run, log), conf):
                    save_progress(run, output / "best.pt")
                plot_log(output / "log.jsonl", output / "loss_curve.png")
            if progress.step % conf["checkpoint_every"] == 0 or done:
                save_progress(run, output / "last.pt")
            if done:
                break


def train_step(run: Run, batch: dict) -> dict[str, float]:
    """One optimizer and schedule step on a batch; returns its loss terms."""
    conf, model = run.conf, run.model
    batch = {k: v.to(run.device) if torch.is_tensor(v) else v for k, v in batch.items()}
    with torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=conf["precision"] == "bf16"):
        out = model(batch_input(model, batch), batch["mask"] if conf["padding"] == "zeros" else None)
    losses = mgnet_loss(out, batch, conf["loss"], use_geometric=run.progress.step >= conf["geometric_loss_start"])
    run.optimizer.zero_grad()
    losses["total"].backward()
    run.optimizer.step()
    run.scheduler.step()
    run.progress.step += 1
    return {k: float(v.detach()) for k, v in losses.items()}


def log_losses(run: Run, log, running: list[dict[str, float]]) -> dict:
    """Write the mean loss terms of the steps since the last row (an error when one is not
    finite: training diverged); returns the row."""
    step = run.progress.step
    row = {k: float(np.mean([r[k] for r in running])) for k in running[0]}
    if not all(math.isfinite(v) for v in row.values()):
        raise FloatingPointError(f"training diverged at step {step}: {row}")
    row.update(kind="train", step=step, lr=run.scheduler.get_last_lr()[0], elapsed_s=run.progress.elapsed)
    log.write(json.dumps(row) + "\n")
    log.flush()
    return row


def validation_round(run: Run, log) -> float:
    """Validate on every set and log the results and their selection score; returns the score."""
    conf, step = run.conf, run.progress.step
    results = {
        name: validate(
            run.model,
            ds,
            run.device,
            8 if name == "synthetic" else 1,
            conf["ransac_threshold_px"],
            conf["validation_ransac_runs"],
        )
        for name, ds in run.val_sets.items()
    }
    set_training_mode(run.model, conf)
    score = selection_score(results)
    for name, r in results.items():
        log.write(json.dumps({"kind": "validation", "set": name, "step": step, **r}) + "\n")
        scores = ", ".join(f"{k} {v:.3f}" for k, v in r.items() if k != "pairs")
        logger.info(f"step {step} validation {name}: {scores}")
    log.write(json.dumps({"kind": "selection", "step": step, "score": score}) + "\n")
    log.flush()
    return score


def record_score(progress: Progress, score: float, conf: dict) -> bool:
    """The choice of best.pt: True when a validation's selection score beats the best so
    far (a tie keeps the earlier checkpoint). Otherwise, after the warm-up, one more stale
    validation; with the "plateau" schedule `patience` of them decay the learning rate."""
    if score > progress.best:
        progress.best, progress.stale = score, 0
        return True
    if progress.step >= conf["warmup_steps"]:
        progress.stale += 1
        if conf["schedule"] == "plateau" and progress.stale >= conf["patience"]:
            progress.decays += 1
            progress.stale = 0
            logger.info(
                f"step {progress.step}: no better validation for {conf['patience']} rounds, "
                f"learning rate x{conf['decay_factor']}"
            )
    return False


def parser() -> argparse.ArgumentParser:
    parser = make_parser("mgnet_hloc.training.train", __doc__)
    parser.add_argument("--config", type=Path, help="JSON file of options over the paper's recipe")
    parser.add_argument(
        "--data", action="append", required=True, help='"synthetic" or an OANet-layout .h5 (repeatable)'
    )
    parser.add_argument("--val", action="append", type=Path, default=[], help="held-out OANet-layout .h5 (repeatable)")
    parser.add_argument(
        "--export_dir", type=Path, required=True, help="output folder (last.pt, best.pt, log.jsonl, loss_curve.png)"
    )
    parser.add_argument("--device", help="MGNet's device (default: CUDA when available)")
    parser.add_argument("--init_weights", type=Path, help="checkpoint to start from (fine-tuning)")
    parser.add_argument("--max_steps", type=int, default=None, help="training steps (default: the config's)")
    return parser


@entry_point
def cli(argv: list[str] | None = None) -> None:
    """`python -m mgnet_hloc.training.train` with these arguments."""
    args = parser().parse_args(argv)
    conf = read_config(args.config) if args.config else {}
    if args.init_weights:
        conf["init_weights"] = str(args.init_weights)
    main(conf, args.data, args.export_dir, args.val, args.device, args.max_steps)


if __name__ == "__main__":
    sys.exit(cli())
