"""Training: schedule, loss terms on small exact cases, a tiny resumable run."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mgnet_hloc import load_model
from mgnet_hloc.checkpoint import read_checkpoint
from mgnet_hloc.training.losses import classification_loss, default_conf as loss_conf, geometric_loss, mgnet_loss
from mgnet_hloc.training.train import lr_factor, main as train, read_config, unknown_options

TINY = {
    "batch_size": 2,
    "num_correspondences": 48,
    "warmup_steps": 2,
    "decay_every": 2,
    "max_steps": 3,
    "geometric_loss_start": 1,
    "validation_every": 3,
    "validation_pairs": 2,
    "checkpoint_every": 1,
    "log_every": 1,
    "num_workers": 0,
}


def test_learning_rate_schedule_is_the_papers():
    conf = {"warmup_steps": 10_000, "decay_every": 20_000, "decay_factor": 0.4}
    assert lr_factor(0, conf) == pytest.approx(1e-4)
    assert lr_factor(4_999, conf) == pytest.approx(0.5)
    assert lr_factor(10_000, conf) == 1.0
    assert lr_factor(29_999, conf) == 1.0
    assert lr_factor(30_000, conf) == pytest.approx(0.4)
    assert lr_factor(50_000, conf) == pytest.approx(0.16)


def test_classification_loss_exact_cases():
    conf = {**loss_conf, "adaptive_temperature": False}
    distance = torch.tensor([[0.0, 0.0, 1.0, 1.0, 1.0, 1.0]])  # 2 inliers, 4 outliers
    mask = torch.ones(1, 6, dtype=torch.bool)
    # zero logits: every term is ln 2, and the balanced mean is ln 2 whatever the ratio
    assert classification_loss(torch.zeros(1, 6), distance, mask, conf).item() == pytest.approx(math.log(2))
    # inliers and outliers weigh half each: a wrong inlier costs as much as all outliers wrong
    logits = torch.tensor([[-20.0, -20.0, -20.0, -20.0, -20.0, -20.0]])
    assert classification_loss(logits, distance, mask, conf).item() == pytest.approx(10.0, rel=1e-4)
    # masked entries do not count
    mask[0, 0] = False
    logits[0, 0] = 1e6
    assert classification_loss(logits, distance, mask, conf).item() == pytest.approx(10.0, rel=1e-4)


def test_adaptive_temperature_scales_inlier_logits_only():
    conf = {**loss_conf, "adaptive_temperature": True}
    tau = conf["inlier_threshold"]
    distance = torch.tensor([[0.0, 1.0]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    logits = torch.tensor([[2.0, -2.0]])
    # inlier at d = 0: logit x exp(-1); the outlier's logit is unchanged
    expected = 0.5 * (math.log1p(math.exp(-2.0 * math.exp(-1))) + math.log1p(math.exp(-2.0)))
    assert classification_loss(logits, distance, mask, conf).item() == pytest.approx(expected, rel=1e-5)
    assert tau == 1e-4


def test_geometric_loss_is_zero_for_the_true_essential_and_clamped():
    # R = I, t = x: inliers have equal y in both images
    E = torch.tensor([[[0.0, 0, 0], [0, 0, -1], [0, 1, 0]]])
    corr = torch.tensor([[[0.1, 0.2, 0.3, 0.2], [0.0, -0.1, 0.4, -0.1], [0.0, 0.0, 0.0, 5.0]]])
    distance = torch.tensor([[0.0, 0.0, 1.0]])  # the third is an outlier: not counted
    mask = torch.ones(1, 3, dtype=torch.bool)
    assert geometric_loss(corr, E, distance, mask, loss_conf).item() == pytest.approx(0.0, abs=1e-12)
    wrong = torch.tensor([[[0.0, 0, 1], [0, 0, 0], [-1, 0, 0]]])  # t = y
    # by hand: (x1^T E x0)^2 * (1 + 1) = 0.2^2 * 2 = 0.08 and 0.4^2 * 2 = 0.32 -> clamped 0.1
    assert loss_conf["geometric_clamp"] == 0.1
    assert geometric_loss(corr, wrong, distance, mask, loss_conf).item() == pytest.approx((0.08 + 0.1) / 2)


def test_total_loss_has_beta_half():
    out = {"logits": [torch.zeros(1, 3)], "essential": torch.tensor([[[0.0, 0, 1], [0, 0, 0], [-1, 0, 0]]])}
    batch = {
        "correspondences": torch.tensor([[[0.1, 0.2, 0.3, 0.2]] * 3]),
        "epipolar_distance": torch.zeros(1, 3),
        "mask": torch.ones(1, 3, dtype=torch.bool),
    }
    losses = mgnet_loss(out, batch, {})
    assert losses["total"].item() == pytest.approx(losses["classification"].item() + 0.5 * losses["geometric"].item())


@pytest.mark.slow
def test_tiny_training_run_writes_everything_and_resumes(tmp_path):
    best = train(TINY, ["synthetic"], tmp_path, device="cpu")
    assert best == tmp_path / "best.pt"
    for name in ("last.pt", "best.pt", "log.jsonl", "loss_curve.png"):
        assert (tmp_path / name).is_file(), name
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3]
    assert any(r["kind"] == "validation" and r["set"] == "synthetic" for r in rows)
    last = read_checkpoint(tmp_path / "last.pt")  # weights_only: optimizer state and metadata are plain data
    assert last["step"] == 3 and last["metadata"]["data"] == ["synthetic"]
    model = load_model(tmp_path / "best.pt", device="cpu")
    with torch.no_grad():
        assert model(torch.randn(1, 30, 4))["scores"].shape == (1, 30)
    # resume: continues from step 3 to 5 with the optimizer state, no step repeated
    train(TINY, ["synthetic"], tmp_path, device="cpu", max_steps=5)
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3, 4, 5]
    assert read_checkpoint(tmp_path / "last.pt")["step"] == 5


def test_time_budget_stops_after_the_step_that_spends_it(tmp_path):
    """max_minutes 0: the first step spends the budget; it is validated and checkpointed."""
    train({**TINY, "max_minutes": 0, "validation_every": 100}, ["synthetic"], tmp_path, device="cpu")
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1]
    assert [r["step"] for r in rows if r["kind"] == "selection"] == [1]
    assert read_checkpoint(tmp_path / "last.pt")["step"] == 1


def test_missing_training_data_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.h5"):
        train(TINY, [str(tmp_path / "nowhere.h5")], tmp_path / "out", device="cpu")


def test_plateau_schedule_decays_only_when_asked():
    conf = {"warmup_steps": 100, "decay_every": 10, "decay_factor": 0.5, "schedule": "plateau"}
    assert lr_factor(49, conf) == pytest.approx(0.5)
    assert lr_factor(5_000, conf) == 1.0  # no decay without a plateau, however long
    assert lr_factor(5_000, conf, decays=2) == pytest.approx(0.25)


def _real_file(path, pairs=6, n=60, seed=0, mutual_share=1.0, keypoints=False, pixels=False):
    """A small OANet-layout file of synthetic pairs written like the real builder's
    output (intrinsics, image sizes, ratios, mutual flags: a random mutual_share mutual;
    with keypoints: the keypoints' scales and orientations, inliers' agreeing; with pixels:
    the matched keypoints in pixels)."""
    import numpy as np

    from mgnet_hloc.training.data.oanet import OANetWriter
    from mgnet_hloc.training.data.synthetic import sample_pair, pair_rng

    rng = np.random.default_rng(seed)
    with OANetWriter(path) as writer:
        for k in range(pairs):
            item = sample_pair(pair_rng(seed, k), n)
            inlier = item["epipolar_distance"] < 1e-4
            ratios = np.where(inlier, rng.uniform(0.3, 0.8, n), rng.uniform(0.7, 1.0, n))
            writer.write(
                f"pair{k}",
                item["correspondences"],
                item["epipolar_distance"],
                item["R"],
                item["t"],
                item["K0"],
                item["K1"],
                ratios,
                (rng.random(n) < mutual_share).astype(float),
                (640, 480),
                (640, 480),
                **(_keypoint_values(rng, inlier) if keypoints else {}),
                **({"pixels": _pixels(item)} if pixels else {}),
            )
    return path


def _keypoint_values(rng, inlier):
    """Scales and orientations (N, 2) of both keypoints: inliers share a similarity."""
    scales0, oris0 = rng.uniform(1, 8, len(inlier)), rng.uniform(-180, 180, len(inlier))
    scales1 = np.where(inlier, 0.7 * scales0, rng.uniform(1, 8, len(inlier)))
    oris1 = np.where(inlier, oris0 + 20, rng.uniform(-180, 180, len(inlier)))
    return {"scales": np.stack([scales0, scales1], 1), "oris": np.stack([oris0, oris1], 1)}


def _pixels(item):
    """(N, 4) pixels of an item's normalized correspondences under its K0, K1."""
    corr = np.asarray(item["correspondences"], np.float64)
    return np.concatenate(
        [corr[:, 2 * i : 2 * i + 2] @ K[:2, :2].T + K[:2, 2] for i, K in enumerate((item["K0"], item["K1"]))], 1
    )


CHANNELS = ["ratio", "log_scale_ratio", "orientation_difference"]


@pytest.mark.slow
def test_tiny_run_with_scale_and_orientation_inputs_from_weights_without_them(tmp_path):
    from mgnet_hloc import save_checkpoint
    from mgnet_hloc.model import MGNet

    data = _real_file(tmp_path / "train.h5", keypoints=True)
    val = _real_file(tmp_path / "val.h5", pairs=2, seed=1, keypoints=True)
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init.pt", MGNet({"side_information": ["ratio"]}))
    conf = {**TINY, "precision": "bf16", "model": {"side_information": CHANNELS}, "init_weights": str(init)}
    train({**conf, "max_steps": 0}, [str(data)], tmp_path / "step0", [val], device="cpu")
    step0 = read_checkpoint(tmp_path / "step0" / "best.pt")["state_dict"]
    for k in (0, 1):  # the new channels (5..7) start at zero; iteration 2's prior is its last
        weight = step0[f"iterations.{k}.perceptron.weight"]
        assert weight.shape[1] == 8 + k and (weight[:, 5:8] == 0).all()
        assert torch.equal(
            weight[:, :5], read_checkpoint(init)["state_dict"][f"iterations.{k}.perceptron.weight"][:, :5]
        )
    train(conf, [str(data)], tmp_path / "out", [val], device="cpu")
    model = load_model(tmp_path / "out" / "best.pt", device="cpu")
    assert model.conf["side_information"] == tuple(CHANNELS) and model.input_channels == 8
    end = read_checkpoint(tmp_path / "out" / "last.pt")["state_dict"]["iterations.0.perceptron.weight"]
    assert (end[:, 5:8] != 0).any()  # trained
    # files without the keypoints' scales and orientations are refused by name, before training
    plain = _real_file(tmp_path / "plain.h5")
    with pytest.raises(ValueError, match=r"plain.h5 has no group \['oris', 'scales'\].*log_scale_ratio"):
        train(conf, [str(plain)], tmp_path / "out2", [val], device="cpu")


@pytest.mark.slow
def test_tiny_run_with_neighbor_consistency_and_adalam(tmp_path):
    """The training and validation items of a network that reads neighbor_consistency and
    AdaLAM's decision hold them (computed per item on its whole set): the run trains and
    validates."""
    data = _real_file(tmp_path / "train.h5", keypoints=True, pixels=True, mutual_share=0.7)
    val = _real_file(tmp_path / "val.h5", pairs=2, seed=1, keypoints=True, pixels=True)
    torch.manual_seed(0)
    cues = [*CHANNELS, "neighbor_consistency", "adalam"]
    conf = {**TINY, "precision": "bf16", "model": {"side_information": cues}}
    train(conf, [str(data)], tmp_path / "out", [val], device="cpu")
    model = load_model(tmp_path / "out" / "best.pt", device="cpu")
    assert model.conf["side_information"][-2:] == ("neighbor_consistency", "adalam") and model.input_channels == 11
    from mgnet_hloc.training.data.oanet import OANetDataset
    from mgnet_hloc.training.train import file_conf

    item = OANetDataset(data, file_conf("mutual", cues))[0]
    assert item["adalam"].shape == (len(item["correspondences"]), 2) and set(item["adalam"][:, 0]) <= {0.0, 1.0}
    log = [json.loads(line) for line in (tmp_path / "out" / "log.jsonl").read_text().splitlines()]
    assert {r["set"] for r in log if r["kind"] == "validation"} == {"val", "val-guessed"}


@pytest.mark.slow
def test_tiny_run_on_mutual_and_adalam_accepted_matches(tmp_path):
    """file_input "mutual+adalam": the run trains and validates on the mutual nearest
    neighbours and the other ones AdaLAM accepts, and its weights say so (the matcher builds
    that input for them)."""
    from mgnet_hloc.matcher import MGNetMatcher

    data = _real_file(tmp_path / "train.h5", keypoints=True, pixels=True, mutual_share=0.7)
    val = _real_file(tmp_path / "val.h5", pairs=2, seed=1, keypoints=True, pixels=True, mutual_share=0.7)
    torch.manual_seed(0)
    conf = {**TINY, "file_input": "mutual+adalam", "model": {"side_information": [*CHANNELS, "mutual"]}}
    train(conf, [str(data)], tmp_path / "out", [val], device="cpu")
    matcher = MGNetMatcher({"weights": str(tmp_path / "out" / "best.pt"), "device": "cpu"})
    assert matcher.model.conf["input_matches"] == "mutual+adalam" and matcher.runs_adalam
    log = [json.loads(line) for line in (tmp_path / "out" / "log.jsonl").read_text().splitlines()]
    assert {r["set"] for r in log if r["kind"] == "validation"} == {"val", "val-guessed"}


@pytest.mark.slow
def test_tiny_real_run_bf16_side_information_from_initial_weights(tmp_path):
    from mgnet_hloc import save_checkpoint
    from mgnet_hloc.model import MGNet

    data, val = _real_file(tmp_path / "train.h5"), _real_file(tmp_path / "val.h5", pairs=3, seed=1)
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init.pt", MGNet())
    conf = {
        **TINY,
        "precision": "bf16",
        "model": {"side_information": ["ratio"]},
        "init_weights": str(init),
        "schedule": "plateau",
        "patience": 1,
        "validation_every": 1,
        "warmup_steps": 0,
        "guessed_intrinsics_probability": 0.5,
    }
    train(conf, [str(data)], tmp_path / "out", [val], device="cpu")
    rows = [json.loads(line) for line in (tmp_path / "out" / "log.jsonl").read_text().splitlines()]
    sets = {r["set"] for r in rows if r["kind"] == "validation"}
    assert sets == {"val", "val-guessed"}  # no synthetic validation: it has no descriptors
    assert all("AUC5_ransac" in r for r in rows if r["kind"] == "validation")
    selection = [r["score"] for r in rows if r["kind"] == "selection"]
    assert len(selection) == 3
    model = load_model(tmp_path / "out" / "best.pt", device="cpu")
    assert model.conf["side_information"] == ("ratio",) and model.conf["input_matches"] == "mutual"
    last = read_checkpoint(tmp_path / "out" / "last.pt")
    assert {"decays", "stale"} <= set(last)  # the plateau schedule's state resumes with the run
    with pytest.raises(ValueError, match="real validation"):
        train(conf, [str(data)], tmp_path / "out2", [], device="cpu")


@pytest.mark.slow
def test_zero_padding_trains_with_the_mask_and_frozen_batch_norms(tmp_path, monkeypatch):
    from mgnet_hloc import save_checkpoint
    from mgnet_hloc.model import MGNet

    # pairs of 30 to 50 mutual matches and N = 4096: batches padded with zeros
    data = _real_file(tmp_path / "train.h5", mutual_share=0.7)
    val = _real_file(tmp_path / "val.h5", pairs=2, seed=1)
    masks = []
    forward = MGNet.forward

    def recording_forward(self, x, mask=None):
        if self.training:
            masks.append(mask)
        return forward(self, x, mask)

    monkeypatch.setattr(MGNet, "forward", recording_forward)
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init.pt", MGNet({"side_information": ["ratio"]}))
    conf = {
        **TINY,
        "num_correspondences": 4096,
        "padding": "zeros",
        "model": {"side_information": ["ratio"]},
        "init_weights": str(init),
        "validation_every": 2,
    }
    train(conf, [str(data)], tmp_path / "out", [val], device="cpu")
    start, end = read_checkpoint(init)["state_dict"], read_checkpoint(tmp_path / "out" / "last.pt")["state_dict"]
    stats = [k for k in start if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(start[k], end[k]) for k in stats)  # through validation too
    assert len(masks) == 3 and all(m is not None and not m.all() and m.any(1).all() for m in masks)
    assert not torch.equal(start["iterations.0.perceptron.weight"], end["iterations.0.perceptron.weight"])
    with pytest.raises(ValueError, match="padding"):
        train({**conf, "padding": "none"}, [str(data)], tmp_path / "out2", [val], device="cpu")


def test_training_speed_benchmark_runs_both_precisions(tmp_path):
    from mgnet_hloc.evaluation.benchmark import training_speed

    config = tmp_path / "c.json"
    config.write_text(
        json.dumps({"batch_size": 2, "num_correspondences": 32, "model": {"side_information": ["ratio"]}})
    )
    results = training_speed(config, "cpu", steps=1)
    assert set(results) == {"fp32", "bf16"}
    assert all(r["steps_per_s"] > 0 and math.isfinite(r["loss"]) for r in results.values())


def test_real_validation_pairs_keep_the_true_cameras(tmp_path):
    import numpy as np

    from mgnet_hloc.training.data.oanet import OANetDataset
    from mgnet_hloc.training.train import RealPairs

    path = _real_file(tmp_path / "val.h5", pairs=2)
    true = OANetDataset(path)[1]
    guessed = RealPairs(path, "all", "guessed")[1]
    # the network's input in the guessed pinhole, the RANSAC threshold's focal from the true K
    assert not np.allclose(guessed["correspondences"], true["correspondences"])
    np.testing.assert_array_equal(guessed["true_correspondences"], true["correspondences"])
    np.testing.assert_array_equal(guessed["K0"], true["K0"])


def test_misspelt_options_are_refused_and_committed_configs_are_known(tmp_path):
    with pytest.raises(ValueError, match=r"Unknown training options \['patiense'\]"):
        train({"patiense": 3}, ["synthetic"], tmp_path, max_steps=1)
    assert not (tmp_path / "last.pt").exists()
    root = Path(__file__).parents[1]
    presets, runs = sorted(root.glob("configs/train-*.json")), sorted(root.glob("training/*/config.json"))
    assert presets and runs
    for path in presets + runs:
        assert not unknown_options(read_config(path)), path.relative_to(root)


def test_validation_is_deterministic_and_leaves_the_global_rng_alone(tmp_path):
    """The collate shuffles each pair's correspondences (RANSAC depends on their order):
    validate draws that order from its own seed, the same on every call."""
    from mgnet_hloc.model import MGNet
    from mgnet_hloc.training.train import real_validation_sets, validate

    path = _real_file(tmp_path / "val.h5", pairs=4, n=80)
    torch.manual_seed(0)
    model = MGNet({"side_information": ["ratio"]})
    [true, guessed] = real_validation_sets([path], "mutual").values()
    torch.manual_seed(1)
    untouched = torch.rand(1)
    torch.manual_seed(1)
    first = validate(model, true, "cpu", 1)
    validate(model, guessed, "cpu", 1)
    assert torch.equal(torch.rand(1), untouched)  # the global RNG is where it was
    torch.manual_seed(2)
    assert validate(model, true, "cpu", 1) == first


def test_validation_counts_every_ransac_run(tmp_path, monkeypatch):
    """validation_ransac_runs seeded samples per pair, every one in the RANSAC AUCs."""
    import mgnet_hloc.training.train as train_module
    from mgnet_hloc.poses import pose_auc
    from mgnet_hloc.model import MGNet
    from mgnet_hloc.training.train import real_validation_sets, validate

    path = _real_file(tmp_path / "val.h5", pairs=3, n=80)
    torch.manual_seed(0)
    model = MGNet({"side_information": ["ratio"]})
    true = real_validation_sets([path], "mutual")["val"]
    calls = []
    angles = [2.0, 3.0, 30.0, 1.0, 4.0, 0.5, 6.0, 2.5, 3.5]  # per call, per run
    errors = iter([(a, a / 2) for a in angles])

    def fake(x0, x1, R, t, threshold, runs=1, seed=0):
        calls.append((runs, seed))
        return [next(errors) for _ in range(runs)]

    monkeypatch.setattr(train_module, "ransac_pose_errors", fake)
    result = validate(model, true, "cpu", 1, ransac_runs=3)
    assert calls == [(3, 0)] * 3
    assert result["AUC5_ransac"] == pytest.approx(pose_auc(angles)[0])  # all nine, not one per pair
    assert pose_auc(angles)[0] != pytest.approx(pose_auc(angles[::3])[0])
