"""mgnet_hloc.training.adapt: a tiny map (the "tiny" demo scene's 5 database images) adapts without
its queries, its weights record the map and load in the matcher and in HLoc."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from mgnet_hloc import extract_features, load_model, save_checkpoint
from mgnet_hloc.training import adapt
from mgnet_hloc.checkpoint import DEFAULT_WEIGHTS, read_checkpoint
from mgnet_hloc.training.data.oanet import OANetDataset
from mgnet_hloc.io import read_features
from mgnet_hloc.matcher import MGNetMatcher
from mgnet_hloc.nvm import read_intrinsics
from pipelines import demo, make_aachen_like
from test_hloc_plugin import _run

SIFT = {
    **extract_features.confs["sift-4096"],
    "output": "feats-sift-n512",
    "model": {**extract_features.confs["sift-4096"]["model"], "max_keypoints": 512},
}
TINY = {
    **adapt.confs["default"],
    "build": {**adapt.confs["default"]["build"], "features": SIFT, "augmentations": 1},
    # tiny images keep too few SIFT inliers at night: day-time augmentation for the held-out sets
    "heldout": {**adapt.confs["default"]["heldout"], "augmentation": {"night_probability": 0.0}},
    "train": {
        **adapt.confs["default"]["train"],
        "batch_size": 2,
        "num_correspondences": 128,
        "max_steps": 2,
        "validation_every": 1,
        "checkpoint_every": 1,
        "log_every": 1,
    },
}


@pytest.fixture(scope="module")
def tiny_map(tmp_path_factory):
    """The tiny demo's database only: query images, query lists and ground truth deleted."""
    root = tmp_path_factory.mktemp("adapt")
    dataset = demo.main(root / "dataset", "tiny")
    intrinsics = dataset / "3D-models" / "database_intrinsics.txt"
    features = extract_features.main(
        SIFT, dataset / "images_upright", image_list=list(read_intrinsics(intrinsics)), feature_path=root / "feats.h5"
    )
    shutil.rmtree(dataset / "images_upright" / "query")
    shutil.rmtree(dataset / "queries")
    (dataset / make_aachen_like.GT_NAME).unlink()
    args = (dataset / "3D-models" / make_aachen_like.NVM_NAME, dataset / "images_upright", features)
    out = adapt.main(*args, root / "out", TINY, intrinsics=intrinsics, device="cpu")
    return root, args, intrinsics, out


def test_split_holds_out_every_kth_image_in_name_order():
    names = ["d.jpg", "a.jpg", "c.jpg", "b.jpg", "e.jpg"]
    pairs = [(0, 1), (1, 3), (2, 4), (0, 4), (1, 2)]
    train, heldout, held = adapt.split_pairs(names, pairs, 3)
    assert held == ["b.jpg", "e.jpg"]  # sorted: a b c d e; 1 and 4 held out
    assert train == [(0, 1), (1, 2)] and heldout == [(3, 1), (4, 2), (4, 0)]  # the held-out image first


def test_tiny_map_adapts_without_its_queries(tiny_map):
    root, (reference, images, features), _, out = tiny_map
    assert out == root / "out" / adapt.ADAPTED_NAME
    meta = read_checkpoint(out)["metadata"]["adaptation"]
    assert meta["map"]["num_images"] == demo.confs["tiny"]["num_db"]
    assert meta["map"]["reference"] == adapt.file_digest([reference, reference.parent / "database_intrinsics.txt"])
    db = sorted(p for p in (images / "db").iterdir())
    assert meta["map"]["images"] == adapt.file_digest(db, images)
    assert meta["base_weights"] == {"path": str(DEFAULT_WEIGHTS), "sha1": adapt.file_digest([DEFAULT_WEIGHTS])}
    assert meta["trained_steps"] == 2
    held = f"db/{db[1].name}"  # the second database image in name order
    assert meta["data"]["heldout_images"] == [held]
    # training sets never hold a held-out image; every held-out set holds one
    train = OANetDataset(root / "out" / "data" / "train.h5")
    heldout = OANetDataset(root / "out" / "data" / "heldout.h5")
    train_names = [train[i]["name"] for i in range(len(train))]
    heldout_names = [heldout[i]["name"] for i in range(len(heldout))]
    assert len(train_names) == meta["data"]["training_sets"] > 0
    assert len(heldout_names) == meta["data"]["heldout_sets"] > 0
    assert not any(held in n for n in train_names)
    assert all(n.split(":")[1].split()[0] == held for n in heldout_names)  # the query first
    assert any(n.endswith(" aug1") for n in train_names)
    # a held-out night set: the held-out image augmented, its database partner as it is
    with h5py.File(features) as f:
        original = {n: read_features(f, n)["keypoints"] for n in (held, *(f"db/{p.name}" for p in db))}
    [night, *_] = [heldout[i] for i in range(len(heldout)) if heldout[i]["name"].endswith(" aug1")]
    name0, name1 = night["name"].split(":")[1].split()[:2]

    def among(points, keypoints):
        return np.abs(points[:, None] - keypoints[None]).max(-1).min(1) < 1e-3

    assert among(night["pixels"][:, 2:], original[name1]).all()
    assert not among(night["pixels"][:, :2], original[name0]).all()


def test_the_choice_keeps_the_base_weights_unless_beaten():
    assert adapt.choose_weights(0.30, {"best": 0.41, "step": 2}) == ("adapted", 2)
    assert adapt.choose_weights(0.41, {"best": 0.41, "step": 2}) == ("base", 0)  # a tie keeps the base
    assert adapt.choose_weights(0.50, {"best": 0.41, "step": 2}) == ("base", 0)


@pytest.mark.slow  # ~5 s each (the quick run has test_the_choice_keeps_the_base_weights_unless_beaten)
@pytest.mark.parametrize(
    "base_score, chosen, step",
    [(0.30, "adapted", 2), (0.41, "base", 0), (0.50, "base", 0)],
    ids=["beaten", "tie", "not-beaten"],
)
def test_the_map_gets_the_best_checkpoint_or_the_base(tiny_map, tmp_path, monkeypatch, base_score, chosen, step):
    """Held-out selection scores 0.25, 0.41, 0.38 at steps 1, 2, 3: the adapted weights are
    step 2's when they beat the base weights' score, else the base weights themselves."""
    import mgnet_hloc.training.train as train_module

    root, args, intrinsics, _ = tiny_map
    for name in ("data", "reference", "base_validation.json"):  # the built sets: no rebuilding
        copy = shutil.copytree if (root / "out" / name).is_dir() else shutil.copy
        copy(root / "out" / name, tmp_path / "out" / name)
    scores = iter([base_score, 0.25, 0.41, 0.38])  # the base weights', then steps 1, 2, 3
    monkeypatch.setattr(adapt, "selection_score", lambda results: next(scores))
    monkeypatch.setattr(train_module, "selection_score", lambda results: next(scores))
    conf = {**TINY, "train": {**TINY["train"], "max_steps": 3}}
    out = adapt.main(*args, tmp_path / "out", conf, intrinsics=intrinsics, device="cpu")
    assert next(scores, None) is None  # scored once each
    ckpt = read_checkpoint(out)
    meta = ckpt["metadata"]["adaptation"]
    assert (meta["chosen"], meta["steps"], meta["trained_steps"]) == (chosen, step, 3)
    assert meta["heldout_score"] == {"base": base_score, "adapted": 0.41}
    train_dir = tmp_path / "out" / "train"
    assert read_checkpoint(train_dir / "best.pt")["step"] == 2
    weights = {"adapted": train_dir / "best.pt", "base": DEFAULT_WEIGHTS}[chosen]
    expected = read_checkpoint(weights)["state_dict"]
    assert all(torch.equal(v, expected[k]) for k, v in ckpt["state_dict"].items())
    last = read_checkpoint(train_dir / "last.pt")["state_dict"]
    assert not all(torch.equal(v, last[k]) for k, v in ckpt["state_dict"].items())  # not the last step's


def test_adapted_weights_load_in_the_matcher(tiny_map):
    out = tiny_map[3]
    model = load_model(out, "cpu")
    assert model.conf == load_model("default", "cpu").conf
    matcher = MGNetMatcher({"weights": str(out), "device": "cpu"})
    torch.manual_seed(0)
    desc = torch.nn.functional.normalize(torch.randn(1, 128, 40), dim=1)
    data = {
        "keypoints0": torch.rand(1, 40, 2) * 300,
        "keypoints1": torch.rand(1, 40, 2) * 300,
        "descriptors0": desc,
        "descriptors1": desc + 0.01 * torch.randn(1, 128, 40),
        "image_size0": torch.tensor([[320.0, 240.0]]),
        "image_size1": torch.tensor([[320.0, 240.0]]),
    }
    for i in (0, 1):  # the SIFT cues the default weights, and so the adapted ones, take
        data[f"scales{i}"], data[f"oris{i}"] = 1 + 3 * torch.rand(1, 40), 360 * torch.rand(1, 40)
    with torch.no_grad():
        assert matcher(data)["matches0"].shape == (1, 40)


def test_adapted_weights_are_hloc_conf_weights(tiny_map, tmp_path):
    out = tiny_map[3]
    result, _ = _run(
        f"""
        import json, torch
        from hloc import matchers
        from hloc.utils.base_model import dynamic_load
        conf = {{"model": {{"name": "mgnet", "weights": {str(out)!r}}}}}
        model = dynamic_load(matchers, conf["model"]["name"])(conf["model"]).eval()
        net = model.matcher.model
        adapted = torch.load({str(out)!r}, weights_only=True)["state_dict"]
        print(json.dumps({{"same": all(torch.equal(v, adapted[k]) for k, v in net.state_dict().items()),
                           "eval": net.training is False}}))
        """,
        tmp_path,
    )
    assert result == {"same": True, "eval": True}


def test_rerun_resumes_and_other_input_is_refused(tiny_map, tmp_path):
    root, args, intrinsics, out = tiny_map
    before = read_checkpoint(root / "out" / "train" / "last.pt")["step"]
    again = adapt.main(*args, root / "out", TINY, intrinsics=intrinsics, device="cpu")
    assert again == out and read_checkpoint(root / "out" / "train" / "last.pt")["step"] == before
    other = save_checkpoint(tmp_path / "other.pt", load_model("default", "cpu"), {"note": "another base"})
    with pytest.raises(ValueError, match="adapted from other input.*base_weights"):
        adapt.main(*args, root / "out", TINY, weights=other, intrinsics=intrinsics, device="cpu")
    with pytest.raises(ValueError, match="intrinsics"):
        adapt.main(*args, tmp_path / "out", TINY, device="cpu")


def test_missing_database_features_are_named(tiny_map, tmp_path):
    root, (reference, images, _), intrinsics, _ = tiny_map
    features = tmp_path / "feats.h5"
    with h5py.File(features, "w"):
        pass
    with pytest.raises(ValueError, match="lacks 5 database images.*db/0000.jpg"):
        adapt.main(reference, images, features, tmp_path / "out", TINY, intrinsics=intrinsics, device="cpu")


@pytest.mark.slow  # ~7-10 s
def test_weights_on_mutual_and_adalam_accepted_matches_adapt_on_their_input(tiny_map, tmp_path):
    """Base weights with input_matches "mutual+adalam" are adapted on that input and keep it."""
    from mgnet_hloc.model import MGNet

    root, args, intrinsics, _ = tiny_map
    default = load_model("default", "cpu")
    conf = {
        **default.conf,
        "input_matches": "mutual+adalam",
        "side_information": [*default.conf["side_information"], "mutual"],
    }
    torch.manual_seed(0)
    base = save_checkpoint(tmp_path / "base.pt", MGNet(conf))
    out = adapt.main(*args, tmp_path / "out", TINY, weights=base, intrinsics=intrinsics, device="cpu")
    ckpt = read_checkpoint(out)
    assert ckpt["conf"]["input_matches"] == "mutual+adalam"
    assert json.loads((tmp_path / "out" / "adapt.json").read_text())["train"]["file_input"] == "mutual+adalam"
    assert MGNetMatcher({"weights": str(out), "device": "cpu"}).runs_adalam
