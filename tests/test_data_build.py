"""Strecha / COLMAP scene parsing and the correspondence builder."""

import dataclasses

import numpy as np
import pycolmap
import pytest

from mgnet_hloc.training.data import INLIER_THRESHOLD
from mgnet_hloc.training.data import build
from mgnet_hloc.training.data.augment import resize_and_rotation
from mgnet_hloc.training.data.build import main as build_main, pair_correspondences
from mgnet_hloc.training.data.oanet import OANetDataset, confs as oanet_confs
from mgnet_hloc.training.data.scenes import (
    View,
    load_colmap_scene,
    load_strecha_scene,
    read_strecha_camera,
    select_pairs,
)
from mgnet_hloc.geometry import normalize_keypoints
from shared_data import strecha_scene

CAMERA = """2759.48 0 1520.69
0 2764.16 1006.81
0 0 1
0 0 0
0.450927 -0.0945642 -0.887537
-0.892535 -0.0401974 -0.449183
0.00679989 0.994707 -0.102528
-7.28137 -7.57667 0.204446
3072 2048
"""


def _project(K, R, t, X):
    x = (X @ R.T + t) @ K.T
    return x[:, :2] / x[:, 2:]


def test_strecha_camera(tmp_path):
    path = tmp_path / "0000.jpg.camera"
    path.write_text(CAMERA)
    K, R, t, size = read_strecha_camera(path)
    R_c2w = np.array([float(v) for v in CAMERA.split()[12:21]]).reshape(3, 3)
    center = np.array([-7.28137, -7.57667, 0.204446])
    assert size == (3072, 2048)
    np.testing.assert_allclose(R, R_c2w.T)
    np.testing.assert_allclose(np.linalg.solve(R, -t), center, atol=1e-9)  # the file's t is the camera center
    X = (center[:, None] + R_c2w @ np.array([[0.5, -0.2, 6.0], [-1.0, 0.3, 9.0]]).T).T  # in front
    uv_full = _project(K, R, t, X)
    np.testing.assert_allclose(uv_full[0], [2759.48 * 0.5 / 6 + 1520.69, 2764.16 * -0.2 / 6 + 1006.81], rtol=1e-5)
    # Halved images: K scaled with the pixel-center convention (fx/2, cx/2 - 0.25).
    K2, R2, t2, size2 = read_strecha_camera(path, (1536, 1024))
    assert size2 == (1536, 1024)
    np.testing.assert_allclose(K2[0], [2759.48 / 2, 0, 1520.69 / 2 - 0.25])
    np.testing.assert_allclose(_project(K2, R2, t2, X), (uv_full + 0.5) / 2 - 0.5, rtol=1e-9)
    with pytest.raises(ValueError, match="uniform scaling"):
        read_strecha_camera(path, (1536, 1000))
    bad = tmp_path / "bad.camera"
    bad.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="bad.camera"):
        read_strecha_camera(bad)


def _rotation_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _views(angles):
    K = np.array([[800.0, 0, 319.5], [0, 800, 239.5], [0, 0, 1]])
    views = []
    for k, a in enumerate(angles):
        R = _rotation_y(a)
        center = np.array([np.sin(np.radians(a)) * -5, 0.3 * k, 5 - 5 * np.cos(np.radians(a))])
        views.append(View(f"{k}.jpg", None, K, R, -R @ center, (640, 480)))
    return views


def test_select_pairs_by_rotation():
    views = _views([0, 20, 50, 75])
    assert select_pairs(views, 60.0) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert select_pairs(views, 60.0, {(0, 1): 30, (1, 2): 5}, min_covisible=10) == [(0, 1)]


def test_pair_correspondences_labels():
    """Keypoints projected from 3D points with matching descriptors: the true matches
    are found, are mutual, and get (near) zero epipolar distance; decoys do not."""
    rng = np.random.default_rng(0)
    views = _views([0, 20])
    X = np.array([0, 0, 5.0]) + rng.uniform(-1.5, 1.5, (60, 3))
    kp0 = _project(views[0].K, views[0].R, views[0].t, X)
    kp1 = _project(views[1].K, views[1].R, views[1].t, X)
    desc = rng.normal(size=(128, 60))
    desc /= np.linalg.norm(desc, axis=0)
    decoy = rng.normal(size=(128, 10))
    decoy /= np.linalg.norm(decoy, axis=0)
    feats0 = {
        "keypoints": np.concatenate([kp0, rng.uniform(0, 400, (10, 2))]),
        "descriptors": np.concatenate([desc, decoy], 1),
        "image_size": np.array([640, 480]),
    }
    perm = rng.permutation(60)
    feats1 = {
        "keypoints": kp1[perm],
        "descriptors": desc[:, perm] + 0.01 * rng.normal(size=(128, 60)),
        "image_size": np.array([640, 480]),
    }
    item = pair_correspondences(views[0], views[1], feats0, feats1)
    assert item["correspondences"].shape == (70, 4)
    np.testing.assert_allclose(item["correspondences"][:60, :2], normalize_keypoints(kp0, views[0].K), atol=1e-6)
    np.testing.assert_allclose(item["correspondences"][:60, 2:], normalize_keypoints(kp1, views[1].K), atol=1e-6)
    assert (item["epipolar_distance"][:60] < 1e-10).all()
    assert item["mutuals"][:60].all() and (item["ratios"][:60] < 0.2).all()
    assert (item["ratios"][60:] > 0.8).all()
    with pytest.raises(ValueError, match="1.jpg"):
        pair_correspondences(views[0], views[1], feats0, {**feats1, "image_size": np.array([320, 240])})
    assert "scales" not in item and "oris" not in item  # features without them
    # with scales and orientations: those of both matched keypoints, image 0's first
    scales0, oris0 = rng.uniform(1, 9, 70), rng.uniform(-180, 180, 70)
    scales1, oris1 = rng.uniform(1, 9, 60), rng.uniform(-180, 180, 60)
    item = pair_correspondences(
        views[0],
        views[1],
        {**feats0, "scales": scales0, "oris": oris0},
        {**feats1, "scales": scales1, "oris": oris1},
    )
    inverse = np.argsort(perm)  # keypoint k of image 0 (k < 60) is keypoint inverse[k] of image 1
    np.testing.assert_allclose(item["scales"][:60], np.stack([scales0[:60], scales1[inverse]], 1), rtol=1e-6)
    np.testing.assert_allclose(item["oris"][:60], np.stack([oris0[:60], oris1[inverse]], 1), rtol=1e-6)

    # a camera model whose undistortion fails (NaN) far out: those correspondences are left out
    edge = np.median(item["pixels"][:, 2])

    def failing_far_out(kpts, K=views[1].K):
        x = normalize_keypoints(kpts, K)
        x[kpts[:, 0] > edge] = np.nan
        return x

    failing = dataclasses.replace(views[1], normalize=failing_far_out)
    kept = pair_correspondences(views[0], failing, {**feats0, "scales": scales0}, {**feats1, "scales": scales1})
    far = item["pixels"][:, 2] > edge
    assert 0 < far.sum() < 70 and len(kept["correspondences"]) == (~far).sum()
    assert all(np.isfinite(v).all() for v in kept.values() if isinstance(v, np.ndarray))
    for key in ("correspondences", "epipolar_distance", "ratios", "mutuals", "pixels", "scales"):
        np.testing.assert_array_equal(kept[key], item[key][~far])


def test_augmented_features_map_scales_and_orientations_back_by_the_similarity(tmp_path, monkeypatch):
    """Known SIFT in the augmented image, a known similarity (30 degrees, scale 0.5): the
    stored features are the augmented ones through its inverse."""
    import cv2

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((300, 400), np.uint8))
    view = View("a.png", tmp_path / "a.png", np.eye(3), np.eye(3), np.zeros(3), (400, 300))
    resize, rotate, _, _ = resize_and_rotation(400, 300, 30.0, 0.5)
    A = (rotate @ resize)[:2]
    monkeypatch.setattr(build, "augment_image", lambda image, rng, conf: (image, A))
    sift = {
        "keypoints": np.array([[10.0, 20.0], [100.0, 50.0]], np.float32),
        "descriptors": np.eye(128, 2, dtype=np.float32),
        "scores": np.zeros(2, np.float32),
        "scales": np.array([1.5, 3.0], np.float32),
        "oris": np.array([40.0, -170.0], np.float32),
        "image_size": np.array([400, 300]),
    }
    monkeypatch.setattr(build.extract_features, "extract_sift", lambda image, conf: dict(sift))
    feats = build.augmented_features(view, tmp_path, 1, build.confs["sift-nn-aug"])
    np.testing.assert_allclose(feats["scales"], [3.0, 6.0], rtol=1e-6)  # divided by 0.5
    np.testing.assert_allclose(feats["oris"], [10.0, 160.0], atol=1e-4)  # 30 degrees taken off, wrapped
    back = np.linalg.inv(np.vstack([A, [0, 0, 1]]))
    np.testing.assert_allclose(feats["keypoints"], sift["keypoints"] @ back[:2, :2].T + back[:2, 2], atol=1e-4)


def test_augmented_cache_is_named_by_the_augmentation():
    path = build.Path("cache/scene-sift-4096-abc.h5")
    conf = build.confs["sift-nn-aug"]
    name = build.augmented_cache_path(path, conf)
    assert name.parent == path.parent and name.name.startswith("scene-sift-4096-abc-augmented-")
    assert name != path.with_name("scene-sift-4096-abc-augmented.h5")  # never the old, unmapped caches
    assert build.augmented_cache_path(path, {**conf, "seed": 1}) != name
    assert build.augmented_cache_path(path, {**conf, "augmentation": {"scale": (0.3, 1.0)}}) != name


def test_colmap_scene(tmp_path):
    rec = pycolmap.Reconstruction()
    views = _views([0, 25, 80])
    (tmp_path / "images").mkdir()
    for k, view in enumerate(views, 1):
        camera = pycolmap.Camera.create_from_model_name(k, "PINHOLE", 800.0, 640, 480)
        camera.params = [800.0, 810.0, 320.0, 240.0]
        rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=view.name, keypoints=np.zeros((0, 2)), camera_id=k, image_id=k)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))
        (tmp_path / "images" / view.name).write_bytes(b"")
    rec.write(str(tmp_path))
    loaded, covisible = load_colmap_scene(tmp_path, tmp_path / "images")
    assert [v.name for v in loaded] == ["0.jpg", "1.jpg", "2.jpg"]
    assert covisible is None  # a model without 3D points: pairs are chosen by pose and inliers
    np.testing.assert_allclose(loaded[1].R, views[1].R, atol=1e-9)
    np.testing.assert_allclose(loaded[1].t, views[1].t, atol=1e-9)
    np.testing.assert_allclose(loaded[0].K, [[800, 0, 319.5], [0, 810, 239.5], [0, 0, 1]])
    kp = np.array([[0.0, 0.0], [319.5, 239.5], [639.0, 479.0]])
    np.testing.assert_allclose(loaded[0].normalized(kp), normalize_keypoints(kp, loaded[0].K), atol=1e-9)
    assert select_pairs(loaded, 60.0) == [(0, 1), (1, 2)]
    with pytest.raises(FileNotFoundError, match="0.jpg"):
        load_colmap_scene(tmp_path, tmp_path / "elsewhere")


def _two_image_scene(scene, tmp_path):
    """Images 0003 and 0004 of a Strecha scene, linked into tmp_path/<scene name>."""
    tiny = tmp_path / scene.name
    for sub, suffix in (("images", ""), ("gt_dense_cameras", ".camera")):
        (tiny / sub).mkdir(parents=True)
        for name in ("0003.jpg", "0004.jpg"):
            (tiny / sub / (name + suffix)).symlink_to(scene / sub / (name + suffix))
    return tiny


@pytest.mark.slow
@pytest.mark.shared_data
def test_build_strecha_two_images(tmp_path):
    scene = strecha_scene("entry-P10")
    tiny = _two_image_scene(scene, tmp_path)
    out = build_main(tmp_path / "tiny.h5", [tiny], cache_dir=tmp_path / "cache")
    ds = OANetDataset(out, oanet_confs["mutual"])
    assert len(ds) == 2 and {ds[0]["name"], ds[1]["name"]} == {
        "entry-P10:0003.jpg 0004.jpg",
        "entry-P10:0004.jpg 0003.jpg",
    }
    item = ds[0]
    assert len(item["correspondences"]) > 300
    inlier = item["epipolar_distance"] < INLIER_THRESHOLD
    assert inlier.mean() > 0.4
    # The GT is accurate: ratio-test matches lie close to their epipolar lines.
    confident = (item["ratio"] < 0.7) & inlier
    assert np.median(np.sqrt(item["epipolar_distance"][confident] / 2)) * item["K0"][0, 0] < 1.0
    mtime = out.stat().st_mtime_ns
    build_main(out, [tiny], cache_dir=tmp_path / "cache")  # resumes: nothing to add
    assert len(OANetDataset(out)) == 2 and out.stat().st_mtime_ns == mtime


@pytest.mark.slow
@pytest.mark.shared_data
def test_negative_sets_pair_two_sources_and_are_all_outliers(tmp_path):
    """--negatives: image 0 of one source, image 1 of the other, every correspondence an
    outlier (and the labels stay so with the guessed pinhole); the same draws on a rerun."""
    scenes = [_two_image_scene(strecha_scene(n), tmp_path) for n in ("entry-P10", "Herz-Jesus-P8")]
    conf = {**build.confs["sift-nn"], "negatives": 3}
    out = build_main(tmp_path / "negatives.h5", scenes, cache_dir=tmp_path / "cache", conf=conf)
    ds = OANetDataset(out, oanet_confs["mutual"])
    assert len(ds) == 3
    for k in range(3):
        item = ds[k]
        first, second = item["name"].split(":", 1)[1].split(" ")
        assert first.split("/")[0] != second.split("/")[0]  # two sources
        assert len(item["correspondences"]) > 50 and (item["epipolar_distance"] >= INLIER_THRESHOLD).all()
    guessed = OANetDataset(out, {**oanet_confs["mutual"], "guessed_intrinsics_probability": 1.0})[0]
    assert (guessed["epipolar_distance"] >= INLIER_THRESHOLD).all()
    mtime = out.stat().st_mtime_ns
    build_main(out, scenes, cache_dir=tmp_path / "cache", conf=conf)  # resumes: the same three sets
    assert len(OANetDataset(out)) == 3 and out.stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="two sources"):
        build_main(tmp_path / "one.h5", scenes[:1], cache_dir=tmp_path / "cache", conf=conf)


@pytest.mark.slow
def test_build_colmap_model_matches_strecha_build(tmp_path):
    """The same rendered scene as a COLMAP model and in Strecha format: both builds give
    the same correspondences and labels (poses, intrinsics and conventions agree)."""
    from test_eval_pose import K, H, W, _render_scene  # the rendered two-plane scene

    scene = _render_scene(tmp_path / "scene")
    strecha_views = load_strecha_scene(scene)
    rec = pycolmap.Reconstruction()
    for k, view in enumerate(strecha_views, 1):
        camera = pycolmap.Camera.create_from_model_name(k, "PINHOLE", K[0, 0], W, H)
        camera.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]  # COLMAP: corner origin
        rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=view.name, keypoints=np.zeros((0, 2)), camera_id=k, image_id=k)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))
    (tmp_path / "model").mkdir()
    rec.write(str(tmp_path / "model"))
    conf = {"min_covisible": 0, "both_directions": False}
    a = OANetDataset(build_main(tmp_path / "strecha.h5", [scene], cache_dir=tmp_path / "cache", conf=conf))
    b = OANetDataset(
        build_main(
            tmp_path / "colmap.h5",
            colmap=[(tmp_path / "model", scene / "images")],
            cache_dir=tmp_path / "cache",
            conf=conf,
        )
    )
    assert len(a) == len(b) == 3
    for i in range(3):
        assert a[i]["name"].split(":")[1] == b[i]["name"].split(":")[1]
        np.testing.assert_allclose(a[i]["correspondences"], b[i]["correspondences"], atol=1e-6)
        np.testing.assert_allclose(a[i]["epipolar_distance"], b[i]["epipolar_distance"], rtol=1e-3, atol=1e-9)
        np.testing.assert_allclose(a[i]["K0"], b[i]["K0"], atol=1e-4)
        assert (a[i]["epipolar_distance"] < INLIER_THRESHOLD).mean() > 0.3


def test_colmap_camera_with_distortion_normalizes_through_its_model(tmp_path):
    """OPENCV camera (as ../shared/data/fox): keypoints are undistorted by the camera's own
    model, not by K alone; pixels map back exactly for guessed-intrinsics items."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "OPENCV", 500.0, 540, 960)
    camera.params = [500.0, 505.0, 270.0, 480.0, 0.058, -0.081, 0.001, -0.002]
    rec.add_camera_with_trivial_rig(camera)
    image = pycolmap.Image(name="a.jpg", keypoints=np.zeros((0, 2)), camera_id=1, image_id=1)
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    rec.write(str(tmp_path))
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.jpg").write_bytes(b"")
    (view,), covisible = load_colmap_scene(tmp_path, tmp_path / "images")
    x = np.array([[0.3, -0.4], [-0.5, 0.6], [0.01, 0.02]])  # normalized, undistorted
    r2 = (x**2).sum(1, keepdims=True)
    k1, k2, p1, p2 = 0.058, -0.081, 0.001, -0.002
    radial = 1 + k1 * r2 + k2 * r2**2
    xd = (
        x * radial
        + np.c_[
            2 * p1 * x[:, 0] * x[:, 1] + p2 * (r2[:, 0] + 2 * x[:, 0] ** 2),
            p1 * (r2[:, 0] + 2 * x[:, 1] ** 2) + 2 * p2 * x[:, 0] * x[:, 1],
        ]
    )
    pixels = xd * [500.0, 505.0] + [270.0, 480.0] - 0.5  # HLoc's convention: centers at integers
    np.testing.assert_allclose(view.normalized(pixels), x, atol=1e-6)
    assert not np.allclose(normalize_keypoints(pixels, view.K), x, atol=1e-3)  # K alone is wrong here
    assert covisible is None


@pytest.mark.slow
@pytest.mark.shared_data
def test_build_with_augmentations_labels_every_set(tmp_path):
    scene = strecha_scene("entry-P10")
    tiny = _two_image_scene(scene, tmp_path)
    conf = {"augmentations": 2, "both_directions": False, "min_inliers": 15}
    out = build_main(tmp_path / "aug.h5", [tiny], cache_dir=tmp_path / "cache", conf=conf)
    ds = OANetDataset(out, oanet_confs["mutual"])
    names = sorted(ds[i]["name"] for i in range(len(ds)))
    assert names == [
        "entry-P10:0003.jpg 0004.jpg",
        "entry-P10:0003.jpg 0004.jpg aug1",
        "entry-P10:0003.jpg 0004.jpg aug2",
    ]
    items = [ds[i] for i in range(3)]
    assert len({len(item["correspondences"]) for item in items}) > 1  # different SIFT sets
    for item in items:  # each labelled from the same ground truth, and the labels hold
        inlier = item["epipolar_distance"] < INLIER_THRESHOLD
        confident = (item["ratio"] < 0.7) & inlier
        assert inlier.mean() > 0.3
        assert np.median(np.sqrt(item["epipolar_distance"][confident] / 2)) * item["K0"][0, 0] < 1.0
        np.testing.assert_allclose(
            normalize_keypoints(item["pixels"][:, :2], item["K0"]), item["correspondences"][:, :2], atol=1e-5
        )
    # every set stores the matched keypoints' scales and orientations in the original images'
    # frames: the inliers' scale ratios and orientation differences agree across the sets
    # (the two images of an augmented set are rotated and scaled differently)
    medians = []
    for item in items:
        assert item["scales"].shape == item["oris"].shape == (len(item["correspondences"]), 2)
        confident = (item["ratio"] < 0.7) & (item["epipolar_distance"] < INLIER_THRESHOLD)
        log_ratio = np.log(item["scales"][confident, 1] / item["scales"][confident, 0])
        angle = (item["oris"][confident, 1] - item["oris"][confident, 0] + 180) % 360 - 180
        medians.append((np.median(log_ratio), np.median(angle)))
    for log_ratio, angle in medians[1:]:
        assert abs(log_ratio - medians[0][0]) < 0.05 and abs(angle - medians[0][1]) < 2.0


@pytest.mark.slow
@pytest.mark.shared_data
def test_day_night_sets_render_image_0_only(tmp_path):
    """conf sift-nn-night: one set per pair and direction, image 0 a phone night (unmoved:
    its keypoints in place, same size), image 1 the day image's own features."""
    from mgnet_hloc.training.data.build import confs as build_confs, feature_cache_path
    from mgnet_hloc.io import open_h5, read_features

    scene = strecha_scene("entry-P10")
    tiny = _two_image_scene(scene, tmp_path)
    conf = {**build_confs["sift-nn-night"], "both_directions": False}
    out = build_main(tmp_path / "night.h5", [tiny], cache_dir=tmp_path / "cache", conf=conf)
    ds = OANetDataset(out, oanet_confs["all"])
    assert len(ds) == 1 and ds[0]["name"] == "entry-P10:0003.jpg 0004.jpg aug1"
    item = ds[0]
    with open_h5(feature_cache_path(tmp_path / "cache", "entry-P10", conf)) as f:
        day0, day1 = read_features(f, "0003.jpg"), read_features(f, "0004.jpg")
    # every keypoint of image 1 is a day keypoint; image 0's are new (night) ones
    assert {tuple(p) for p in item["pixels"][:, 2:].round(3)} <= {tuple(p) for p in day1["keypoints"].round(3)}
    assert not np.array_equal(item["pixels"][:, :2], day0["keypoints"][: len(item["pixels"])])
    inlier = item["epipolar_distance"] < INLIER_THRESHOLD
    assert 0.05 < inlier.mean()  # the night keeps correct matches under the same labels


def test_without_views_reindexes_covisibility():
    from mgnet_hloc.training.data.scenes import without_views

    views = _views([0, 10, 20])
    covisible = {(0, 1): 5, (0, 2): 7, (1, 2): 9}
    kept, counts = without_views(views, covisible, ["1.jpg"], "scene x")
    assert [v.name for v in kept] == ["0.jpg", "2.jpg"] and counts == {(0, 1): 7}
    assert without_views(views, None, [], "scene x") == (views, None)
    with pytest.raises(ValueError, match=r"scene x: excluded images \['9.jpg'\]"):
        without_views(views, covisible, ["9.jpg"], "scene x")


def test_building_into_a_file_of_an_older_build_warns(tmp_path, monkeypatch, caplog):
    from mgnet_hloc.training.data.oanet import OANetWriter

    old = tmp_path / "old.h5"
    with OANetWriter(old) as writer:  # written before the keypoints' scales and orientations were stored
        writer.write("p", np.zeros((3, 4)), np.zeros(3), np.eye(3), [1.0, 0, 0], np.eye(3), np.eye(3))
    monkeypatch.setattr(build, "resolve_strecha_scene", lambda scene, strecha_dir=None: tmp_path)
    monkeypatch.setattr(build, "load_strecha_scene", lambda scene_dir: [])
    summary = {"scene": "s", "images": 0, "pairs": 0, "sets": 0, "new": 0, "skipped": 0, "inlier_ratio": []}
    monkeypatch.setattr(build, "build_scene", lambda *args: {**summary, "mutual_inlier_ratio": []})
    with caplog.at_level("WARNING", logger="mgnet_hloc"):
        build_main(old, ["scene"], cache_dir=tmp_path / "cache")
    assert "old.h5 holds 1 pairs written without the keypoints' scales and orientations" in caplog.text


def test_a_weak_reconstruction_leaves_its_source_out(tmp_path, monkeypatch, caplog):
    """A folder of photos whose reconstruction is refused is named and left out; with only it,
    negative sets have too few sources."""
    from mgnet_hloc.training.data import reconstruct

    def weak(*args, **kwargs):
        raise reconstruct.WeakReconstructionError("2 of 10 images registered")

    monkeypatch.setattr(build.reconstruct, "main", weak)
    (tmp_path / "photos").mkdir()
    conf = {**build.confs["sift-nn"], "negatives": 2}
    with pytest.raises(ValueError, match="two sources"):
        build_main(tmp_path / "out.h5", photos=[tmp_path / "photos"], cache_dir=tmp_path / "cache", conf=conf)
    assert "left out: 2 of 10 images registered" in caplog.text
