"""mgnet_hloc.colmap_db: a COLMAP database's SIFT read in HLoc's conventions, filtered into a
copy that COLMAP's mapper reads, the input never written."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from mgnet_hloc import colmap_db
from pipelines import demo


def _extract(database: Path, images: Path, max_features: int = 500, mode=pycolmap.CameraMode.SINGLE) -> None:
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 1
    options.sift.max_num_features = max_features
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        pycolmap.extract_features(
            database, images, extraction_options=options, device=pycolmap.Device.cpu, camera_mode=mode
        )
    finally:
        pycolmap.logging.minloglevel = level


def _match(database: Path) -> None:
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = 1
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        pycolmap.match_exhaustive(database, matching_options=options, device=pycolmap.Device.cpu)
    finally:
        pycolmap.logging.minloglevel = level


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """4 views of the demo's tiny scene, their SIFT (<= 500) and COLMAP's exhaustive matches."""
    root = tmp_path_factory.mktemp("colmap_db")
    images = root / "images"
    images.mkdir()
    views, _, _ = demo.make_views(demo.confs["tiny"])
    for view in views[:4]:
        cv2.imwrite(str(images / view.name), cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR))
    database = root / "matched.db"
    _extract(database, images)
    _match(database)
    return root, images, database


def test_scales_and_orientations_follow_a_similarity(tmp_path):
    """An image and its copy under x' = s R(a) x + t: the keypoints read from the database
    map onto each other with pixel centers at integers (the 0.5 shift), their scale ratio is s
    and their orientation difference a; and scale and orientation are pycolmap's own."""
    rng = np.random.default_rng(3)
    image = cv2.cvtColor(demo.make_texture(240, 240, rng), cv2.COLOR_RGB2GRAY)
    s, a = 1.5, np.radians(30.0)
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = np.array([200.0, 200.0]) - A @ np.array([119.5, 119.5])  # the image's center to (200, 200)
    warped = cv2.warpAffine(image, np.hstack([A, t[:, None]]), (400, 400), flags=cv2.INTER_CUBIC)
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), image)
    cv2.imwrite(str(folder / "b.png"), warped)
    _extract(tmp_path / "db.db", folder, 2000, pycolmap.CameraMode.PER_IMAGE)
    with pycolmap.Database.open(tmp_path / "db.db") as db:
        images = {im.name: im for im in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        camera = cameras[images["a.png"].camera_id]
        f0, f1 = (
            colmap_db.read_image_features(db, images[n], cameras[images[n].camera_id]) for n in ("a.png", "b.png")
        )
        raw = np.asarray(db.read_keypoints(images["a.png"].image_id))
    for row, scale, ori in zip(raw[:50], f0["scales"][:50], f0["oris"][:50]):
        keypoint = pycolmap.FeatureKeypoint(**dict(zip(("x", "y", "a11", "a12", "a21", "a22"), map(float, row))))
        assert scale == pytest.approx(keypoint.compute_scale(), rel=1e-5)
        assert ori == pytest.approx(np.degrees(keypoint.compute_orientation()), abs=1e-3)
    np.testing.assert_allclose(f0["keypoints"], raw[:, :2] - 0.5, atol=1e-5)
    projected = f0["keypoints"] @ A.T + t
    dist = np.linalg.norm(projected[:, None] - f1["keypoints"][None], axis=-1)
    j = dist.argmin(1)
    close = dist[np.arange(len(j)), j] < 1.0
    assert close.sum() > 100
    residual = np.median(dist[np.arange(len(j)), j][close])
    assert residual < 0.25  # a 0.5 px convention error would leave about 0.4 px
    log_ratio = np.log(f1["scales"][j[close]] / f0["scales"][close])
    difference = (f1["oris"][j[close]] - f0["oris"][close] + 180) % 360 - 180
    assert np.median(log_ratio) == pytest.approx(np.log(s), abs=0.03)
    assert np.median(difference) == pytest.approx(30.0, abs=1.5)
    assert f0["descriptors"].shape == (128, len(raw))
    np.testing.assert_allclose(np.linalg.norm(f0["descriptors"], axis=0), 1.0, atol=1e-5)
    assert f0["intrinsics"][0, 2] == pytest.approx(camera.principal_point_x - 0.5)


def test_mgnet_filters_the_database_matches_into_a_copy(scene, tmp_path):
    root, _, database = scene
    before = _digest(database)
    output = tmp_path / "filtered.db"
    stats = colmap_db.main(database, output, "mgnet")
    assert _digest(database) == before
    assert stats["pairs"] == 6 and 0 < stats["kept_matches"] <= stats["input_matches"]
    assert (tmp_path / "filtered.db.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["filtered.db", "filtered.db.json"]
    with pycolmap.Database.open(database) as db_in, pycolmap.Database.open(output) as db_out:
        assert db_out.num_images() == db_in.num_images() and db_out.num_keypoints() == db_in.num_keypoints()
        ids, matches = db_out.read_all_matches()
        assert sum(len(m) for m in matches) == stats["kept_matches"]
        for pair_id, kept in zip(ids, matches):
            id0, id1 = pycolmap.pair_id_to_image_pair(pair_id)
            given = {tuple(m) for m in db_in.read_matches(id0, id1)}
            assert {tuple(m) for m in kept} <= given
            geometry = db_out.read_two_view_geometry(id0, id1)
            assert geometry.config != pycolmap.TwoViewGeometryConfiguration.UNDEFINED
            assert {tuple(m) for m in geometry.inlier_matches} <= {tuple(m) for m in kept}
        assert db_out.num_inlier_matches() == stats["inlier_matches"] > 0


def test_an_interrupted_run_leaves_no_output(scene, tmp_path, monkeypatch):
    _, _, database = scene
    before = _digest(database)
    calls = []

    def failing(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        return original(*args)

    original = colmap_db.kept_matches
    monkeypatch.setattr(colmap_db, "kept_matches", failing)
    monkeypatch.setattr(colmap_db, "WINDOW_PAIRS", 1)  # killed after the first pair
    with pytest.raises(KeyboardInterrupt):
        colmap_db.main(database, tmp_path / "out.db", "NN-mutual")
    assert list(tmp_path.iterdir()) == []
    assert _digest(database) == before


def _geometries(database: Path) -> dict:
    with pycolmap.Database.open(database) as db:
        ids, _ = db.read_all_matches()
        pairs = [pycolmap.pair_id_to_image_pair(i) for i in ids]
        return {p: np.asarray(db.read_two_view_geometry(*p).inlier_matches).tolist() for p in pairs}


def test_the_verification_is_seeded_and_can_be_left_out(scene, tmp_path):
    """The same matches and seed give the same two-view geometries, whatever COLMAP verified
    before; verify=False leaves the kept matches without geometries, and verify_matches adds
    those that the filter with verification writes."""
    _, _, database = scene
    first = colmap_db.main(database, tmp_path / "a.db", "NN-mutual", seed=3, num_threads=1)
    colmap_db.main(database, tmp_path / "other.db", "NN-mutual", seed=4, num_threads=2)
    again = colmap_db.main(database, tmp_path / "b.db", "NN-mutual", seed=3, num_threads=2)
    assert first["seed"] == 3 and first["verified_pairs"] == again["verified_pairs"] > 0
    geometries = _geometries(tmp_path / "a.db")
    assert geometries == _geometries(tmp_path / "b.db")
    assert first["verified_pairs"] == sum(len(inliers) > 0 for inliers in geometries.values())
    assert first["inlier_matches"] == sum(len(inliers) for inliers in geometries.values())
    bare = colmap_db.main(database, tmp_path / "c.db", "NN-mutual", verify=False)
    assert "verified_pairs" not in bare and bare["kept_matches"] == first["kept_matches"]
    with pycolmap.Database.open(tmp_path / "c.db") as db:
        assert db.num_matches() == bare["kept_matches"] and db.num_verified_image_pairs() == 0
    verified = colmap_db.verify_matches(tmp_path / "c.db", seed=3, num_threads=1)
    assert verified["inlier_matches"] == first["inlier_matches"]
    assert _geometries(tmp_path / "c.db") == _geometries(tmp_path / "a.db")


def test_new_matches_of_every_pair_reconstruct(scene, tmp_path):
    """--exhaustive with a baseline on a database without matches; the mapper registers every image."""
    root, images, _ = scene
    bare = tmp_path / "bare.db"
    _extract(bare, images)
    with pytest.raises(ValueError, match="no matches"):
        colmap_db.main(bare, tmp_path / "x.db", "NN-ratio")
    output = tmp_path / "bare-NN-ratio.db"
    stats = colmap_db.main(bare, conf="NN-ratio", exhaustive=True)
    assert stats["pairs"] == 6 and stats["verified_pairs"] >= 3
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1
    (tmp_path / "sfm").mkdir()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        models = pycolmap.incremental_mapping(output, images, tmp_path / "sfm", options)
    finally:
        pycolmap.logging.minloglevel = level
    assert max(m.num_reg_images() for m in models.values()) == 4


def test_cli(scene, tmp_path, capsys):
    root, images, database = scene
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("0000.jpg 0001.jpg\n0001.jpg 0000.jpg\n0002.jpg 0003.jpg\n")
    out = tmp_path / "out.db"
    args = ["--database", str(database), "--output", str(out), "--conf", "NN-mutual", "--pairs", str(pairs)]
    assert colmap_db.cli(args) == 0
    with pycolmap.Database.open(out) as db:
        assert db.num_matched_image_pairs() == 2
    assert colmap_db.cli(args) == 1  # exists, no --overwrite
    assert "exists" in capsys.readouterr().err
    assert colmap_db.cli(args + ["--overwrite"]) == 0
    assert colmap_db.cli(["--database", str(database), "--output", str(database), "--overwrite"]) == 1
    assert "never written" in capsys.readouterr().err
    pairs.write_text("0000.jpg missing.jpg\n")
    assert colmap_db.cli(args + ["--overwrite"]) == 1
    assert "missing.jpg" in capsys.readouterr().err


def test_kept_matches_are_mgnet_matchers_own(scene):
    """The one path: kept_matches on a pair's data is MGNetMatcher's forward on it."""
    import torch

    from mgnet_hloc import match_features
    from mgnet_hloc.nearest_neighbor import matches0_to_pairs

    _, _, database = scene
    _, _, feats = colmap_db.read_database(database, None, True, "l1_root")
    model = match_features.build_matcher(match_features.confs["mgnet"]["model"])
    data = colmap_db.pair_data(feats[1], feats[2])
    expected = matches0_to_pairs(model({k: v[None] for k, v in data.items()})["matches0"][0]).numpy()
    np.testing.assert_array_equal(colmap_db.kept_matches(model, [((1, 2), data, None)])[0], expected)
    assert len(expected) > 50 and isinstance(data["keypoints0"], torch.Tensor)


def _all_matches(database: Path) -> dict:
    with pycolmap.Database.open(database) as db:
        ids, matches = db.read_all_matches()
        return {pycolmap.pair_id_to_image_pair(i): np.asarray(m).tolist() for i, m in zip(ids, matches)}


def test_pairs_scored_in_batches_keep_what_each_pair_alone_keeps(scene, tmp_path, monkeypatch):
    """MGNet scores a window's pairs in batches of similar size; the padding changes no decision beyond rounding."""
    _, _, database = scene
    batches = []
    decide = colmap_db.MGNetMatcher.decide
    monkeypatch.setattr(colmap_db.MGNetMatcher, "decide", lambda self, p: batches.append(len(p)) or decide(self, p))
    batched = colmap_db.main(database, tmp_path / "batched.db", "mgnet", verify=False)
    assert sum(batches) == batched["pairs"] and max(batches) > 1
    monkeypatch.setattr(colmap_db, "WINDOW_PAIRS", 1)
    alone = colmap_db.main(database, tmp_path / "alone.db", "mgnet", verify=False)
    assert alone["kept_matches"] > 100
    # the same kept matches, up to a score within float rounding of the threshold (1e-6 here)
    kept = [
        {(p, tuple(m)) for p, ms in _all_matches(tmp_path / f"{n}.db").items() for m in ms}
        for n in ("batched", "alone")
    ]
    assert len(kept[0] ^ kept[1]) <= alone["kept_matches"] // 1000


def test_side_inputs_of_the_database_matches_are_those_mgnet_computes(scene):
    """nearest_neighbor_subset, searching the matched keypoints only, keeps the matches that
    are nearest neighbours with the ratio and mutual flag of the search over every keypoint."""
    import torch

    from mgnet_hloc.nearest_neighbor import nearest_neighbors_with_side_information

    _, _, database = scene
    _, existing, feats = colmap_db.read_database(database, None, False, "l1_root")
    data = colmap_db.pair_data(feats[1], feats[2])
    matches = existing[(1, 2)]
    swapped = matches[:3, ::-1].copy()  # (j, i): not the nearest neighbour of keypoint j of image 0
    given = np.concatenate([matches, swapped])
    nearest, side = colmap_db.nearest_neighbor_subset(data, given)
    nn, ratio, mutual = nearest_neighbors_with_side_information(data["descriptors0"], data["descriptors1"])
    expected = given[nn.numpy()[given[:, 0]] == given[:, 1]]
    np.testing.assert_array_equal(nearest, expected)
    assert len(expected) >= len(matches) - 3 > 50
    first = torch.from_numpy(expected[:, 0]).long()
    torch.testing.assert_close(side["ratio"], ratio[first], atol=1e-5, rtol=0)
    torch.testing.assert_close(side["mutual"], mutual[first].float())
    assert bool(side["mutual"].all())  # COLMAP's cross-checked matches


def test_benchmark_filters_colmaps_own_matches(scene, tmp_path):
    """benchmark --colmap_images: colmap_db filters exactly the matches COLMAP's matching made,
    the verification of the kept ones is timed apart from the filter, and the table renders."""
    from mgnet_hloc.evaluation import benchmark
    from pipelines import render_tables

    _, images, _ = scene
    results = benchmark.colmap_database_speed(images, tmp_path, ["mgnet", "NN-mutual"])
    colmap, mgnet = results["colmap"], results["filters"]["mgnet"]
    assert results["images"] == 4 and results["pairs"] == 6
    assert colmap["matched_pairs"] == 6 and colmap["verified_pairs"] >= 3
    assert mgnet["input_matches"] == colmap["matches"] and 0 < mgnet["kept_matches"] <= colmap["matches"]
    assert results["filters"]["NN-mutual"]["pairs"] == 6
    bf16 = results["filters"]["mgnet (bf16)"]  # beside fp32: the decisions it changes, counted
    changed = benchmark.changed_decisions(tmp_path / "matched-mgnet.db", tmp_path / "matched-mgnet-bf16.db")
    assert changed >= abs(bf16["kept_matches"] - mgnet["kept_matches"])
    putative = mgnet["input_matches"] - mgnet["not_nearest_neighbors"]
    assert bf16["same_as_fp32"] == pytest.approx(1 - changed / putative) and bf16["same_as_fp32"] > 0.9
    assert benchmark.changed_decisions(tmp_path / "matched-mgnet.db", tmp_path / "matched-mgnet.db") == 0
    for stats in results["filters"].values():
        assert 0 < stats["filter_seconds"] and 0 < stats["verification_seconds"]
        assert stats["filter_seconds"] + stats["verification_seconds"] <= stats["seconds"]
    table = render_tables.FORMATTERS[render_tables.kind_of(results)](results, [])
    assert table.splitlines()[0].startswith("| 4 images, 6 pairs, ")
    assert len(table.splitlines()) == 2 + 2 + 3 * 2
    assert "% of the decisions as fp32" in table
    with pytest.raises(FileNotFoundError, match="--colmap_images"):
        benchmark.colmap_database_speed(tmp_path / "missing", tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds 0 images"):
        benchmark.colmap_database_speed(tmp_path / "empty", tmp_path / "out")
