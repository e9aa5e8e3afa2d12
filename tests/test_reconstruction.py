"""pipelines.reconstruction: pose accuracy of a model against ground truth, and the pipeline
end to end on a synthetic scene (slow)."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pycolmap
import pytest

from mgnet_hloc import extract_features
from pipelines import demo, reconstruction, render_tables


def _random_poses(n: int, rng) -> dict:
    poses = {}
    for i in range(n):
        R = pycolmap.Rotation3d(rng.normal(size=3) * 0.3).matrix()
        poses[f"{i:04d}.jpg"] = (R, rng.normal(size=3))
    return poses


def test_relative_pose_errors_are_invariant_to_a_similarity_and_count_unregistered_images():
    rng = np.random.default_rng(0)
    gt = _random_poses(4, rng)
    # the same cameras in another world frame: X' = s Q X + c, so R' = R Q^T, t' = s t - R' c
    Q, s, c = pycolmap.Rotation3d(np.array([0.3, -0.2, 1.0])).matrix(), 2.5, np.array([1.0, 2.0, -3.0])
    moved = {n: (R @ Q.T, s * t - R @ Q.T @ c) for n, (R, t) in gt.items()}
    errors = reconstruction.relative_pose_errors(gt, moved)
    assert len(errors) == 6 and max(errors) < 1e-5
    assert reconstruction.pose_accuracy_of(gt, moved)["auc"] == pytest.approx({"@3": 1, "@5": 1, "@10": 1})
    del moved["0002.jpg"]
    errors = reconstruction.relative_pose_errors(gt, moved)
    assert sum(np.isinf(errors)) == 3
    assert reconstruction.pose_accuracy_of(gt, moved)["auc"]["@10"] == pytest.approx(0.5, abs=1e-5)
    flipped = {n: (R, -t) for n, (R, t) in gt.items()}  # mirrored translations: 180 degrees off
    assert min(reconstruction.relative_pose_errors(gt, flipped)) == pytest.approx(180.0)


def test_covisible_pairs_share_enough_points_of_the_ground_truth(tmp_path):
    """Images 0 and 1 share 20 points, image 2 sees 5 of them: only (0, 1) is co-visible; a
    Strecha ground truth (cameras, no points) has no such pairs."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100.0, 100, 100))
    for i in range(3):
        image = pycolmap.Image(name=f"{i}.jpg", camera_id=1, image_id=i + 1)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(np.array([1.0, 2.0])) for _ in range(20)])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    for j in range(20):
        track = pycolmap.Track()
        for image_id in (1, 2, 3) if j < 5 else (1, 2):
            track.add_element(image_id, j)
        rec.add_point3D(np.zeros(3), track)
    rec.write(tmp_path)
    assert reconstruction.covisible_pairs(tmp_path) == {("0.jpg", "1.jpg")}
    (tmp_path / "strecha" / "gt_dense_cameras").mkdir(parents=True)
    assert reconstruction.covisible_pairs(tmp_path / "strecha") is None


def test_extraction_options_follow_the_feature_conf():
    options = reconstruction.extraction_options(extract_features.confs["sift-4096"])
    assert options.sift.max_num_features == 4096 and options.max_image_size == 1600
    assert options.sift.peak_threshold == pytest.approx(0.02 / 3)
    assert options.sift.normalization == pycolmap.Normalization.L1_ROOT
    with pytest.raises(ValueError, match="SIFT only"):
        reconstruction.extraction_options(extract_features.confs["orb-4000"])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """5 views of the demo's tiny scene and their ground-truth COLMAP model."""
    root = tmp_path_factory.mktemp("reconstruction")
    (root / "images").mkdir()
    (root / "gt").mkdir()
    views, _, _ = demo.make_views(demo.confs["tiny"])
    rec = pycolmap.Reconstruction()
    camera = views[0].camera
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    for i, view in enumerate(views[:5]):
        cv2.imwrite(str(root / "images" / view.name), cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR))
        image = pycolmap.Image(name=view.name, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, view.cam_from_world)
    rec.write(root / "gt")
    return root


@pytest.mark.slow
def test_pipeline_end_to_end_and_resume(synthetic, tmp_path):
    out = tmp_path / "out"
    args = ["--image_dir", str(synthetic / "images"), "--export_dir", str(out), "--gt", str(synthetic / "gt")]
    args += ["--matchers", "mgnet", "NN-ratio", "colmap", "--num_threads", "1", "--camera_mode", "single"]
    assert reconstruction.cli(args + ["--seeds", "0", "1"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "reconstruction" and report["pairs"] == 10 and report["seeds"] == [0, 1]
    for name in ("mgnet", "NN-ratio", "colmap"):
        entry = report["matchers"][name]
        assert entry["matching"]["kept_matches"] > 0 and [r["seed"] for r in entry["runs"]] == [0, 1]
        for run in entry["runs"]:
            assert run["mapping"]["registered_images"] == 5 and run["mapping"]["seconds"] > 0
            assert run["accuracy"]["auc"]["@10"] > 0.8 and run["accuracy"]["pairs"] == 10
            assert 0 < run["verification"]["inlier_matches"] <= entry["matching"]["kept_matches"]
            assert (out / name / f"seed-{run['seed']}" / "sfm" / "model").is_dir()
    table = (out / "report.md").read_text()
    assert (out / "report.png").stat().st_size > 0 and "| mgnet | 5/5 |" in table and "AUC@5 per seed" in table
    kept = {p: p.stat().st_mtime_ns for p in out.rglob("*.db")}
    assert reconstruction.cli(args + ["--seeds", "0", "1"]) == 0  # resumed: nothing recomputed
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.db")} == kept
    again = json.loads((out / "report.json").read_text())
    assert again["matchers"] == report["matchers"]
    assert reconstruction.cli(args + ["--seeds", "1"]) == 0  # one seed of those: its runs reused
    one = json.loads((out / "report.json").read_text())
    assert one["matchers"]["mgnet"]["runs"] == report["matchers"]["mgnet"]["runs"][1:]
    assert "AUC@5 per seed" not in (out / "report.md").read_text()
    table = render_tables.FORMATTERS[render_tables.kind_of(report)](report, [])
    assert table.startswith("| matcher | registered") and "AUC@3/5/10" in table
    model = out / "colmap" / "seed-1" / "sfm" / "model"  # a ground truth with points: co-visibility judged
    assert reconstruction.cli(args[:5] + [str(model)] + args[6:] + ["--seeds", "1"]) == 0
    judged = json.loads((out / "report.json").read_text())
    assert judged["covisible_pairs"] > 0 and judged["matchers"]["mgnet"]["runs"][0]["verified_not_covisible"] >= 0
    assert "not co-visible in GT" in (out / "report.md").read_text()
    assert reconstruction.cli(args[:-4] + ["--feature_conf", "sift", "--camera_mode", "single"]) == 1
    assert reconstruction.cli(args + ["--seeds", "1", "1"]) == 1


def test_the_same_seed_verifies_and_maps_the_same(synthetic, tmp_path):
    """Two export folders, the same matches and seed: the same geometries and the same model,
    whatever ran before in the process."""
    options = reconstruction.ReconstructionOptions(
        image_dir=synthetic / "images", matchers=["NN-ratio"], num_threads=1, camera_mode="single", seeds=[3]
    )
    reports = []
    for name in ("a", "b"):
        report = reconstruction.run(replace(options, export_dir=tmp_path / name, seeds=[4, 3]))
        reports.append(report["matchers"]["NN-ratio"]["runs"][1])
    for key in ("verification", "mapping"):
        for r in reports:
            r[key] = {k: v for k, v in r[key].items() if not k.endswith("seconds")}
    assert reports[0] == reports[1] and reports[0]["seed"] == 3


def _copy_images(source, folder, names):
    folder.mkdir(exist_ok=True)
    for name in names:
        (folder / name).write_bytes((source / name).read_bytes())


def test_a_folder_without_readable_image_is_an_error_naming_it(tmp_path, capsys, caplog):
    """Issue 43 item 6: not a 0/0 report with exit status 0; the skipped files in one line."""
    images = tmp_path / "images"
    images.mkdir()
    (images / "notes.txt").write_text("not an image")
    (images / "broken.jpg").write_bytes(b"not a JPEG")
    out = tmp_path / "out"
    args = ["--image_dir", str(images), "--export_dir", str(out), "--matchers", "NN-ratio", "--num_threads", "1"]
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert reconstruction.cli(args) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]  # after the log
    assert line == f"error: Image folder {images} holds no readable image (2 files skipped) (--image_dir)."
    skipped = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert skipped == [f"Image folder {images}: 2 files skipped, not readable images: broken.jpg, notes.txt."]
    assert not (out / "database.db").exists() and not (out / "report.json").exists()


def test_features_and_pairs_follow_the_images_of_the_folder(synthetic, tmp_path, caplog):
    """Issue 43 item 6: images added to the folder (or changed) are extracted on the next run,
    the pairs follow; the same images keep the database as it is."""
    names = sorted(p.name for p in (synthetic / "images").iterdir())
    images, out = tmp_path / "images", tmp_path / "out"
    _copy_images(synthetic / "images", images, names[:2])
    (images / "notes.txt").write_text("not an image")  # skipped, counted
    options = reconstruction.ReconstructionOptions(
        image_dir=images, export_dir=out, matchers=["NN-ratio"], num_threads=1, camera_mode="single"
    )

    def stages():
        colmap = reconstruction.ColmapConf(out, options.num_threads, options.verbose)
        database, features = reconstruction.extract(colmap, images, options.feature_conf, options.camera_mode)
        pairs = reconstruction.select_pairs(None, out, database, features)
        return reconstruction.image_names(database), len(pairs.output.read_text().splitlines())

    out.mkdir()
    assert stages() == (names[:2], 1)
    _copy_images(synthetic / "images", images, names[2:])
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert stages() == (names, 10)
    added = ", ".join(names[2:])
    assert f"Features in {out / 'database.db'}: 3 images added ({added}); redone." in caplog.messages
    kept = (out / "database.db").stat().st_mtime_ns
    caplog.clear()
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert stages() == (names, 10)
    assert f"Features in {out / 'database.db'} exist, kept." in caplog.messages
    assert (out / "database.db").stat().st_mtime_ns == kept
    changed = images / names[0]  # rewritten in place: another size and time
    changed.write_bytes(changed.read_bytes() + b"\0")
    caplog.clear()
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert stages() == (names, 10)
    assert f"Features in {out / 'database.db'}: 1 image changed ({names[0]}); redone." in caplog.messages
    assert f"Pairs in {out / 'pairs-exhaustive.txt'} exist, kept." in caplog.messages  # the same names


def test_a_rerun_after_adding_images_reconstructs_them(synthetic, tmp_path, caplog):
    """Issue 43 item 6, the newcomer's finding: a run on a folder, then 3 images added: the
    report has them all, each stage after the features redone (not "exist, kept")."""
    names = sorted(p.name for p in (synthetic / "images").iterdir())
    images, out = tmp_path / "images", tmp_path / "out"
    _copy_images(synthetic / "images", images, names[:2])
    args = ["--image_dir", str(images), "--export_dir", str(out), "--matchers", "NN-ratio"]
    args += ["--num_threads", "1", "--camera_mode", "single"]
    assert reconstruction.cli(args) == 0
    first = json.loads((out / "report.json").read_text())
    assert first["images"] == 2 and first["pairs"] == 1
    _copy_images(synthetic / "images", images, names[2:])
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        assert reconstruction.cli(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["images"] == 5 and report["pairs"] == 10 and report["extraction"]["images"] == 5
    run = report["matchers"]["NN-ratio"]["runs"][0]
    assert run["mapping"]["images"] == 5 and run["mapping"]["registered_images"] == 5
    redone = [m for m in caplog.messages if m.endswith("; redone.")]
    assert len(redone) == 5, redone  # features, pairs, matches, verification, model
    assert not [m for m in caplog.messages if m.endswith("exist, kept.")]
    assert reconstruction.cli(args + ["--mapper", "global"]) == 1  # another mapper: refused, the model kept
    assert json.loads((out / "NN-ratio" / "seed-0" / "sfm" / "summary.json").read_text())["images"] == 5
