"""End to end: the built-in demo scene and fountain-P11 made Aachen-like, through
pipelines.aachen (SIFT, NN-ratio and MGNet with an untrained test checkpoint, triangulation,
localization, report). Kept small: few images, at most 512 / 1024 keypoints."""

import json
import os
import re
import shutil

import numpy as np
import pycolmap
import pytest

from mgnet_hloc import extract_features, load_model, save_checkpoint
from mgnet_hloc.training import adapt as adaptation
from mgnet_hloc.checkpoint import read_checkpoint
from mgnet_hloc.geometry import pixel_epipolar_distance, relative_pose
from mgnet_hloc.io import read_features, read_matches
from mgnet_hloc.pairs import parse_pairs
from shared_data import strecha_scene
from pipelines import aachen, demo, make_aachen_like
from pipelines.models import read_intrinsics, read_nvm
from pipelines.results import read_poses


def run(*args, **kwargs):
    """pipelines.aachen.run with AachenOptions(*args, **kwargs)."""
    return aachen.run(aachen.AachenOptions(*args, **kwargs))


def small_sift(n: int) -> dict:
    conf = extract_features.confs["sift-4096"]
    return {**conf, "output": f"feats-sift-n{n}", "model": {**conf["model"], "max_keypoints": n}}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "mgnet_untrained.pt"
    save_checkpoint(path, load_model(None, "cpu"), metadata={"note": "random init, tests only"})
    return path


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory, checkpoint):
    root = tmp_path_factory.mktemp("demo")
    dataset = demo.main(root / "dataset", "tiny")
    outputs = root / "outputs"
    report = run(
        dataset,
        outputs,
        ["NN-ratio", "mgnet"],
        num_covis=4,
        num_loc=3,
        weights=str(checkpoint),
        device="cpu",
        feature_conf=small_sift(512),
    )
    return dataset, outputs, report


@pytest.mark.slow  # demo_run: the tiny demo through pipelines.aachen, ~11 s (once a module)
def test_demo_layout(demo_run):
    dataset, _, _ = demo_run
    db = read_nvm(dataset / "3D-models" / make_aachen_like.NVM_NAME, dataset / "3D-models" / "database_intrinsics.txt")
    assert sorted(im.name for im in db.images.values()) == sorted(
        f"db/{p.name}" for p in (dataset / "images_upright" / "db").glob("*.jpg")
    )
    assert db.num_images() == demo.confs["tiny"]["num_db"]
    day = read_intrinsics(dataset / make_aachen_like.QUERY_LISTS["day"])
    night = read_intrinsics(dataset / make_aachen_like.QUERY_LISTS["night"])
    assert len(day) == len(night) == demo.confs["tiny"]["num_queries"]
    assert all(n.startswith("query/day/demo/") for n in day) and all(n.startswith("query/night/demo/") for n in night)
    for name in list(day) + list(night):
        assert (dataset / "images_upright" / name).exists()
    gt = read_poses(dataset / make_aachen_like.GT_NAME)
    assert sorted(gt) == sorted(n.split("/")[-1] for n in list(day) + list(night))


@pytest.mark.slow  # demo_run
def test_demo_end_to_end(demo_run):
    dataset, outputs, report = demo_run
    tri = report["triangulation"]["NN-ratio"]
    assert tri["num_points3D"] > 50 and tri["mean_reprojection_error"] < 2.0
    # Untrained MGNet keeps few matches; its run must still give a complete results file.
    assert (
        report["triangulation"]["mgnet"]["verified_matches"] < report["triangulation"]["NN-ratio"]["verified_matches"]
    )
    for name in ("NN-ratio", "mgnet"):
        results = outputs / name / "Aachen_mgnet-hloc_{}_pairs-query-bow3.txt".format(name)
        lines = results.read_text().splitlines()
        assert len(lines) == 4 and all(len(line.split()) == 8 and "/" not in line.split()[0] for line in lines)
        log = json.loads(results.with_name(results.stem + "_log.json").read_text())
        assert set(log) == set(read_intrinsics(dataset / make_aachen_like.QUERY_LISTS["day"])) | set(
            read_intrinsics(dataset / make_aachen_like.QUERY_LISTS["night"])
        )
        assert all({"success", "num_inliers", "num_2d3d", "time_s"} <= set(e) for e in log.values())
    acc = report["accuracy"]["NN-ratio"]
    assert acc["day"]["recall"]["0.25m,2deg"] == 100.0
    assert acc["night"]["failures"] == 0
    # Night is harder: fewer inliers than day for the same scene.
    log = json.loads((outputs / "NN-ratio" / "Aachen_mgnet-hloc_NN-ratio_pairs-query-bow3_log.json").read_text())
    day = np.mean([e["num_inliers"] for n, e in log.items() if "/day/" in n])
    night = np.mean([e["num_inliers"] for n, e in log.items() if "/night/" in n])
    assert night < day
    # What each matcher handed the pose solver (the correspondences localization used), and
    # for queries localized within 0.25 m, 2 deg, many of them correct.
    found = acc["day"]["correspondences"]
    assert found["num_queries"] == len([n for n in log if "/day/" in n])
    assert 0 < found["correct"] <= found["correspondences"] and found["median_correct"] >= 10
    assert found["correspondences"] == sum(e["num_2d3d"] for n, e in log.items() if "/day/" in n)
    table = (outputs / "report.md").read_text().splitlines()
    assert table[2].startswith("| NN-ratio | 100.0/100.0/100.0/100.0 |") and table[3].startswith("| mgnet |")
    assert "2D-3D correspondences the ground-truth poses reproject within 12 px:" in table
    assert (outputs / "report.png").exists()


@pytest.mark.slow  # demo_run
def test_demo_rerun_recomputes_nothing(demo_run, checkpoint):
    dataset, outputs, report = demo_run
    done = [outputs / "feats-sift-n512.h5", outputs / "pairs-db-covis4.txt", outputs / "pairs-query-bow3.txt"]
    for name in ("NN-ratio", "mgnet"):
        done += [
            outputs / name / "matches-db.h5",
            outputs / name / "matches-query.h5",
            outputs / name / "sfm" / "summary.json",
            outputs / name / f"Aachen_mgnet-hloc_{name}_pairs-query-bow3_log.json",
        ]
    before = {p: os.stat(p).st_mtime_ns for p in done}
    again = run(
        dataset,
        outputs,
        ["NN-ratio", "mgnet"],
        num_covis=4,
        num_loc=3,
        weights=str(checkpoint),
        device="cpu",
        feature_conf=small_sift(512),
    )
    assert {p: os.stat(p).st_mtime_ns for p in done} == before
    assert again["accuracy"] == report["accuracy"]


@pytest.mark.slow  # demo_run
def test_more_localization_runs_are_seeded_and_pooled(demo_run, checkpoint, tmp_path):
    """localization_runs=2: the seed-0 results stay as they were, a second file localized with
    seed 1 joins them in the report, and that file comes out the same when localized again."""
    dataset, outputs, report = demo_run
    first = outputs / "NN-ratio" / "Aachen_mgnet-hloc_NN-ratio_pairs-query-bow3.txt"
    before = first.read_text()
    kwargs = dict(num_covis=4, num_loc=3, weights=str(checkpoint), device="cpu", feature_conf=small_sift(512))
    pooled = run(dataset, outputs, ["NN-ratio"], localization_runs=2, **kwargs)
    assert first.read_text() == before
    second = first.with_name("Aachen_mgnet-hloc_NN-ratio_pairs-query-bow3_seed1.txt")
    for cond in ("day", "night"):
        assert (
            pooled["accuracy"]["NN-ratio"][cond]["num_queries"]
            == 2 * report["accuracy"]["NN-ratio"][cond]["num_queries"]
        )
    again = aachen.localization.main(
        outputs / "NN-ratio" / "sfm" / "model",
        sorted((dataset / "queries").glob("*_queries_with_intrinsics.txt")),
        outputs / "pairs-query-bow3.txt",
        outputs / "feats-sift-n512.h5",
        outputs / "NN-ratio" / "matches-query.h5",
        tmp_path / "seed1.txt",
        aachen.localization.with_seed(aachen.localization.confs["default"], 1),
    )
    assert again.read_text() == second.read_text()
    with pytest.raises(ValueError, match="localization_runs"):
        run(dataset, outputs, ["NN-ratio"], localization_runs=0, **kwargs)


@pytest.mark.slow
@pytest.mark.shared_data
def test_fountain_p11_end_to_end(tmp_path, checkpoint):
    scene = strecha_scene("fountain-P11")
    dataset = make_aachen_like.main(scene, tmp_path / "dataset", num_queries=2, max_size=640)
    report = run(
        dataset,
        tmp_path / "outputs",
        ["NN-ratio", "mgnet"],
        num_covis=5,
        num_loc=4,
        weights=str(checkpoint),
        device="cpu",
        feature_conf=small_sift(1024),
    )
    nn = report["accuracy"]["NN-ratio"]
    assert nn["day"]["recall"]["0.5m,5deg"] == 100.0
    assert nn["day"]["median_position_m"] < 0.1
    assert report["triangulation"]["NN-ratio"]["num_points3D"] > 500
    assert set(report["accuracy"]["mgnet"]) == {"day", "night"}


def kept_match_precision(outputs, matcher: str, threshold_px: float = 4.0) -> float:
    """Share of the matches `matcher` kept between database images whose symmetric
    epipolar distance under the reference poses is below threshold_px (eval_pose's
    inlier_threshold_px)."""
    reference = pycolmap.Reconstruction(outputs / "sfm_reference")
    images = {im.name: im for im in reference.images.values()}
    K = aachen.intrinsics_matrices(reference, {})
    correct = total = 0
    for name0, name1 in parse_pairs(next(outputs.glob("pairs-db-covis*.txt"))):
        m, _ = read_matches(outputs / matcher / "matches-db.h5", name0, name1)
        kp0, kp1 = (read_features(outputs / "feats-sift-n4096.h5", n)["keypoints"] for n in (name0, name1))
        pose0, pose1 = (images[n].cam_from_world() for n in (name0, name1))
        R, t = relative_pose(pose0.rotation.matrix(), pose0.translation, pose1.rotation.matrix(), pose1.translation)
        d = pixel_epipolar_distance(kp0[m[:, 0]], kp1[m[:, 1]], K[name0], K[name1], R, t)
        correct, total = correct + int((d < threshold_px).sum()), total + len(m)
    return correct / total


@pytest.mark.slow
@pytest.mark.shared_data
def test_fountain_p11_default_weights(tmp_path):
    """The shipped weights on fountain-P11 made Aachen-like, through the CLI: every day
    query within (0.5 m, 5 deg), and the matches MGNet keeps at least as precise as
    NN-ratio's (up to 0.02)."""
    out = tmp_path / "outputs"
    assert (
        aachen.cli(
            [
                "--strecha",
                str(strecha_scene("fountain-P11")),
                "--strecha_max_size",
                "640",
                "--export_dir",
                str(out),
                "--matchers",
                "NN-ratio",
                "mgnet",
                "--num_covis",
                "5",
                "--num_loc",
                "4",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    report = json.loads((out / "report_full.json").read_text())
    assert report["accuracy"]["mgnet"]["day"]["recall"]["0.5m,5deg"] == 100.0
    precision = {m: kept_match_precision(out, m) for m in ("NN-ratio", "mgnet")}
    assert precision["mgnet"] >= precision["NN-ratio"] - 0.02, precision


def test_cli_on_tiny_demo(tmp_path):
    out = tmp_path / "outputs"
    assert (
        aachen.cli(
            [
                "--demo_conf",
                "tiny",
                "--export_dir",
                str(out),
                "--matchers",
                "NN-ratio",
                "NN-mutual",
                "--num_covis",
                "2",
                "--num_loc",
                "2",
                "--triangulation_conf",
                "estimate",
                "--ransac_thresh",
                "8",
            ]
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert list(report) == ["NN-ratio", "NN-mutual"] and set(report["NN-ratio"]) == {"day", "night"}
    assert len((out / "pairs-query-bow2.txt").read_text().splitlines()) == 2 * 4
    assert (out / "dataset" / make_aachen_like.GT_NAME).exists()
    md = (out / "report.md").read_text()  # issue 31 item 9: the query counts, the scene synthetic
    assert md.startswith(demo.SYNTHETIC_NOTE) and "day (2 queries)" in md and "night (2 queries)" in md
    assert not list(out.rglob("*.lock"))


def _copy_outputs(demo_run, tmp_path):
    dataset, outputs, _ = demo_run
    shutil.copytree(outputs, tmp_path / "outputs")
    return dataset, tmp_path / "outputs"


@pytest.mark.slow  # demo_run
def test_query_pairs_are_keyed_on_the_given_file(demo_run, tmp_path):
    """Issue 10 case 5: a pairs file with other names is refused before anything is kept,
    and the corrected file is then used (not an empty cache)."""
    dataset, outputs = _copy_outputs(demo_run, tmp_path)
    queries = sorted(read_intrinsics(dataset / make_aachen_like.QUERY_LISTS["day"]))
    db = sorted(
        im.name
        for im in read_nvm(
            dataset / "3D-models" / make_aachen_like.NVM_NAME, dataset / "3D-models" / "database_intrinsics.txt"
        ).images.values()
    )
    wrong = tmp_path / "netvlad-wrong.txt"
    wrong.write_text("".join(f"{q.split('/')[-1]} {d.split('/')[-1]}\n" for q in queries for d in db[:2]))
    kwargs = dict(num_covis=4, num_loc=2, feature_conf=small_sift(512))
    with pytest.raises(ValueError, match=r"netvlad-wrong.txt has no pair between the .* queries"):
        run(dataset, outputs, ["NN-ratio"], query_pairs=wrong, **kwargs)
    assert not list(outputs.glob("pairs-query-given*"))
    right = tmp_path / "netvlad.txt"
    right.write_text("".join(f"{q} {d}\n" for q in queries for d in db[:2]))
    run(dataset, outputs, ["NN-ratio"], query_pairs=right, **kwargs)
    [kept] = outputs.glob("pairs-query-given2-*.txt")
    assert kept.name == f"pairs-query-given2-{aachen.digest(right)}.txt"
    assert kept.read_text() == right.read_text()
    assert (outputs / "NN-ratio" / f"Aachen_mgnet-hloc_NN-ratio_{kept.name}").exists()


@pytest.mark.slow  # demo_run
def test_other_weights_or_options_do_not_reuse_outputs(demo_run, tmp_path):
    """Issue 10 case 5: matches, model and results are kept only for what made them."""
    dataset, outputs = _copy_outputs(demo_run, tmp_path)
    kwargs = dict(num_covis=4, num_loc=3, device="cpu", feature_conf=small_sift(512))
    with pytest.raises(
        ValueError, match=r"outputs/mgnet was made from other input \(weights: '[0-9a-f]{8}', now 'random'"
    ):
        run(dataset, outputs, ["mgnet"], weights="none", **kwargs)
    loc = {**aachen.localization.confs["default"], "estimation": {"ransac": {"max_error": 3.0}}}
    with pytest.raises(
        ValueError, match=r"Aachen_mgnet-hloc_NN-ratio_pairs-query-bow3.txt was made from other input \(localization"
    ):
        run(dataset, outputs, ["NN-ratio"], localization_conf=loc, **kwargs)
    other = tmp_path / "other-dataset"
    shutil.copytree(dataset, other)
    with pytest.raises(ValueError, match=r"sfm_reference was made from other input \(dataset"):
        run(other, outputs, ["NN-ratio"], **kwargs)


@pytest.mark.slow  # ~32 s with one thread
def test_adapt_localizes_with_the_adapted_weights_and_records_them(demo_run, checkpoint, tmp_path):
    """--adapt: the adapted weights of the database images run as "mgnet-adapted"; the
    report and the provenance name them; another base is refused by the kept adaptation."""
    dataset, outputs = _copy_outputs(demo_run, tmp_path)
    conf = adaptation.confs["default"]
    conf = {
        **conf,
        "build": {**conf["build"], "augmentations": 1},
        "heldout": {**conf["heldout"], "augmentations": 0},
        "train": {**conf["train"], "batch_size": 2, "num_correspondences": 128, "validation_every": 1},
    }
    kwargs = dict(num_covis=4, num_loc=3, device="cpu", feature_conf=small_sift(512), adapt=2, adapt_conf=conf)
    report = run(dataset, outputs, ["mgnet"], weights=str(checkpoint), **kwargs)
    adapted = outputs / "adapt-2" / adaptation.ADAPTED_NAME
    meta = read_checkpoint(adapted)["metadata"]["adaptation"]
    assert meta["base_weights"]["path"] == str(checkpoint) and meta["trained_steps"] == 2
    assert meta["map"]["num_images"] == demo.confs["tiny"]["num_db"]
    assert set(report["accuracy"]) == {"mgnet", "mgnet-adapted"}
    assert report["weights"] == {
        "mgnet": {"path": str(checkpoint), "sha1": aachen.digest(checkpoint)},
        "mgnet-adapted": {"path": str(adapted), "sha1": aachen.digest(adapted)},
    }
    made_from = json.loads((outputs / "mgnet-adapted.provenance.json").read_text())
    assert made_from["weights"] == aachen.digest(adapted)
    assert json.loads((outputs / "adapt-2.provenance.json").read_text())["weights"] == aachen.digest(checkpoint)
    assert (outputs / "mgnet-adapted" / "sfm").is_dir() and (outputs / "mgnet-adapted" / "matches-query.h5").exists()
    with pytest.raises(ValueError, match=r"adapt-2 was made from other input \(weights"):
        run(dataset, outputs, ["NN-ratio"], **kwargs)


def test_counts_and_dataset_are_checked_first(tmp_path, capsys):
    """Issue 10 cases 5 and 7: --num_covis 0, --num_loc -3, a missing --dataset."""
    for flag, value in (("--num_covis", "0"), ("--num_loc", "-3")):
        with pytest.raises(SystemExit):
            aachen.cli(["--export_dir", str(tmp_path / "o"), flag, value])
        assert f"argument {flag}: expected an integer >= 1, got {int(value)}" in capsys.readouterr().err
    assert aachen.cli(["--dataset", str(tmp_path / "absent"), "--export_dir", str(tmp_path / "o")]) == 1
    assert re.fullmatch(r"error: Dataset folder .*absent does not exist.*\n", capsys.readouterr().err)
    with pytest.raises(FileNotFoundError, match=r"Dataset folder .*absent does not exist"):
        run(tmp_path / "absent", tmp_path / "o", ["NN-ratio"])
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match=r"num_loc \(--num_loc\) must be an integer >= 1, got -3"):
        run(tmp_path / "d", tmp_path / "o", ["NN-ratio"], num_loc=-3)
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # demo_run
def test_other_weights_localize_beside_the_matchers(demo_run, checkpoint):
    """other_weights {"copy": the same checkpoint}: a matcher mgnet-copy in the report, whose
    query matches are mgnet's (the same weights and conf)."""
    dataset, outputs, report = demo_run
    kwargs = dict(num_covis=4, num_loc=3, weights=str(checkpoint), device="cpu", feature_conf=small_sift(512))
    both = run(dataset, outputs, ["mgnet"], other_weights={"copy": checkpoint}, **kwargs)
    assert set(both["accuracy"]) == {"mgnet", "mgnet-copy"}
    assert both["accuracy"]["mgnet-copy"] == report["accuracy"]["mgnet"]
    mine, theirs = (outputs / m / "matches-query.h5" for m in ("mgnet", "mgnet-copy"))
    pairs = parse_pairs(outputs / "pairs-query-bow3.txt")
    for a, b in pairs[:5]:
        np.testing.assert_array_equal(read_matches(mine, a, b)[0], read_matches(theirs, a, b)[0])


def test_other_weights_are_checked_first(tmp_path, capsys):
    assert aachen.other_weights("new=a/b.pt") == ("new", aachen.Path("a/b.pt"))
    for bad in ("new", "=a.pt", "new="):
        with pytest.raises(ValueError, match="--other_weights takes NAME=PATH"):
            aachen.other_weights(bad)
    dataset = demo.main(tmp_path / "dataset", "tiny")
    with pytest.raises(FileNotFoundError, match=r"absent.pt \(--other_weights new\) do not exist"):
        run(dataset, tmp_path / "o", ["NN-ratio"], other_weights={"new": tmp_path / "absent.pt"})
    with pytest.raises(ValueError, match="NAME must be a new matcher name"):
        run(dataset, tmp_path / "o", ["NN-ratio"], other_weights={"adapted": tmp_path / "absent.pt"})


@pytest.mark.slow  # demo_run, and the tiny demo once more (~10 s)
def test_query_threshold_applies_to_the_query_matches_only(demo_run, checkpoint, tmp_path):
    """query_threshold -1 keeps every putative query match (the mutual nearest neighbours),
    while the database matches keep the weights' rule; an export dir made with another query
    threshold is refused, naming it."""
    import torch

    from mgnet_hloc.nearest_neighbor import match_nearest_neighbor

    dataset, outputs, report = demo_run
    kwargs = dict(num_covis=4, num_loc=3, weights=str(checkpoint), device="cpu", feature_conf=small_sift(512))
    other = tmp_path / "o"
    run(dataset, other, ["mgnet"], query_threshold=-1.0, **kwargs)
    features = other / "feats-sift-n512.h5"
    for a, b in parse_pairs(other / "pairs-query-bow3.txt")[:4]:
        kept, _ = read_matches(other / "mgnet" / "matches-query.h5", a, b)
        desc0, desc1 = (torch.from_numpy(read_features(features, n)["descriptors"]) for n in (a, b))
        assert len(kept) == len(match_nearest_neighbor(desc0, desc1, None, True))
    db_pair = parse_pairs(outputs / "pairs-db-covis4.txt")[0]
    np.testing.assert_array_equal(
        read_matches(outputs / "mgnet" / "matches-db.h5", *db_pair)[0],
        read_matches(other / "mgnet" / "matches-db.h5", *db_pair)[0],
    )
    with pytest.raises(ValueError, match="query_threshold: None, now 0.9"):
        run(dataset, outputs, ["mgnet"], query_threshold=0.9, **kwargs)
    with pytest.raises(ValueError, match="query_threshold"):
        run(dataset, tmp_path / "p", ["mgnet"], query_threshold=float("nan"), **kwargs)
