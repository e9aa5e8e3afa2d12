"""make_aachen_like on a hand-made Strecha-format scene; localization's failure log."""

import json

import cv2
import numpy as np
import pycolmap
import pytest

from mgnet_hloc.io import write_features, write_matches
from pipelines import localization, make_aachen_like
from pipelines.aachen import find_reference, load_reference
from pipelines.models import add_posed_image, read_intrinsics, read_nvm, write_intrinsics, write_nvm
from pipelines.results import read_poses


def write_strecha_scene(root, num=5):
    """Tiny Strecha-format scene: 96x64 images, K for 3072x2048 (32x scale), camera
    centers on the x axis, R camera-to-world = identity."""
    (root / "images").mkdir(parents=True)
    (root / "gt_dense_cameras").mkdir()
    rng = np.random.default_rng(0)
    for i in range(num):
        cv2.imwrite(str(root / "images" / f"{i:04d}.jpg"), rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
        lines = ["2800 0 1536", "0 2790 1024", "0 0 1", "0 0 0", "1 0 0", "0 1 0", "0 0 1", f"{i} 0.5 -2", "3072 2048"]
        (root / "gt_dense_cameras" / f"{i:04d}.jpg.camera").write_text("\n".join(lines) + "\n")


def test_make_aachen_like_from_strecha(tmp_path):
    write_strecha_scene(tmp_path / "scene")
    out = make_aachen_like.main(tmp_path / "scene", tmp_path / "out", num_queries=2)
    db = read_nvm(out / "3D-models" / make_aachen_like.NVM_NAME, out / "3D-models" / "database_intrinsics.txt")
    assert sorted(im.name for im in db.images.values()) == ["db/0000.jpg", "db/0002.jpg", "db/0004.jpg"]
    im = db.find_image_with_name("db/0002.jpg")
    np.testing.assert_allclose(im.projection_center(), [2, 0.5, -2], atol=1e-9)
    np.testing.assert_allclose(db.cameras[im.camera_id].params, [87.5, 87.1875, 48, 32])
    day = read_intrinsics(out / make_aachen_like.QUERY_LISTS["day"])
    night = read_intrinsics(out / make_aachen_like.QUERY_LISTS["night"])
    assert list(day) == ["query/day/scene/0001.jpg", "query/day/scene/0003.jpg"]
    assert list(night) == ["query/night/scene/0001_night.jpg", "query/night/scene/0003_night.jpg"]
    gt = read_poses(out / make_aachen_like.GT_NAME)
    np.testing.assert_allclose(gt["0003_night.jpg"].translation, [-3, -0.5, 2], atol=1e-9)
    day_img = cv2.imread(str(out / "images_upright" / "query/day/scene/0001.jpg"))
    night_img = cv2.imread(str(out / "images_upright" / "query/night/scene/0001_night.jpg"))
    assert night_img.mean() < 0.7 * day_img.mean()
    assert night_img.std() < day_img.std()


def write_colmap_scene(root, num=5):
    """Tiny COLMAP model of 96x64 PNG images: SIMPLE_RADIAL cameras (f 80, k 0.01), camera
    centers (i, 0, -2), identity rotations; image 2 is left unregistered."""
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    model = pycolmap.Reconstruction()
    for i in range(num):
        cv2.imwrite(str(root / "images" / f"im{i}.png"), rng.integers(0, 255, (64, 96, 3), dtype=np.uint8))
        cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=96, height=64, params=[80, 48, 32, 0.01], camera_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [-i, 0, 2])
        add_posed_image(model, f"im{i}.png", cam, pose)
    model.deregister_frame(model.find_image_with_name("im2.png").frame_id)
    (root / "sparse").mkdir()
    model.write(root / "sparse")


def test_make_aachen_like_from_colmap(tmp_path):
    write_colmap_scene(tmp_path / "scene")
    out = make_aachen_like.main(
        None,
        tmp_path / "out",
        num_queries=1,
        max_size=48,
        model=tmp_path / "scene/sparse",
        image_dir=tmp_path / "scene/images",
        metres_per_unit=0.5,
    )
    db = read_nvm(out / "3D-models" / make_aachen_like.NVM_NAME, out / "3D-models" / "database_intrinsics.txt")
    # registered: im0, im1, im3, im4 (sorted by name); the query is the second of them
    assert sorted(im.name for im in db.images.values()) == ["db/im0.jpg", "db/im3.jpg", "db/im4.jpg"]
    im = db.find_image_with_name("db/im3.jpg")
    np.testing.assert_allclose(im.projection_center(), [1.5, 0, -1], atol=1e-9)
    camera = db.cameras[im.camera_id]
    assert (camera.width, camera.height) == (48, 32)
    np.testing.assert_allclose(camera.params, [40, 24, 16, 0.01])
    assert cv2.imread(str(out / "images_upright/db/im3.jpg")).shape == (32, 48, 3)
    assert list(read_intrinsics(out / make_aachen_like.QUERY_LISTS["night"])) == ["query/night/scene/im1_night.jpg"]
    np.testing.assert_allclose(read_poses(out / make_aachen_like.GT_NAME)["im1.jpg"].translation, [-0.5, 0, 1])


def test_make_aachen_like_refuses_images_that_do_not_fit_the_model(tmp_path):
    write_colmap_scene(tmp_path / "scene")
    cv2.imwrite(str(tmp_path / "scene/images/im3.png"), np.zeros((32, 48, 3), np.uint8))
    with pytest.raises(ValueError, match=r"im3.png is 48x32 pixels, its camera .* 96x64"):
        make_aachen_like.main(
            None, tmp_path / "out", model=tmp_path / "scene/sparse", image_dir=tmp_path / "scene/images"
        )
    with pytest.raises(ValueError, match="image_dir"):
        make_aachen_like.main(None, tmp_path / "out", model=tmp_path / "scene/sparse")
    with pytest.raises(ValueError, match="either scene_dir"):
        make_aachen_like.main(tmp_path / "scene", tmp_path / "out", model=tmp_path / "scene/sparse")
    assert not (tmp_path / "out").exists()


def test_make_aachen_like_night_versions(tmp_path):
    write_strecha_scene(tmp_path / "scene")
    out = make_aachen_like.main(tmp_path / "scene", tmp_path / "out", num_queries=1, night_level=0.3, night_versions=3)
    night = read_intrinsics(out / make_aachen_like.QUERY_LISTS["night"])
    assert list(night) == [f"query/night/scene/0001_night{k}.jpg" for k in range(3)]
    assert set(read_poses(out / make_aachen_like.GT_NAME)) == {"0001.jpg", *(f"0001_night{k}.jpg" for k in range(3))}
    means = [cv2.imread(str(out / "images_upright" / name)).mean() for name in night]
    assert means[0] < means[1] < means[2]  # gains 0.3 x (0.977, 1, 1.023)
    with pytest.raises(ValueError, match="night_versions must be at least 1"):
        make_aachen_like.main(tmp_path / "scene", tmp_path / "out2", night_versions=0)


def test_spread_queries():
    assert make_aachen_like.spread_queries(11, 3) == [1, 5, 9]
    with pytest.raises(ValueError, match="cannot hold out"):
        make_aachen_like.spread_queries(3, 2)


def test_localization_exact_and_failure_reasons(tmp_path):
    """A query seeing 30 triangulated points is localized exactly; one whose database
    image has no points, and one without retrieved images, fail with a reason."""
    rng = np.random.default_rng(0)
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[500, 320, 240, 0])
    X = rng.uniform(-2, 2, (30, 3)) + [0, 0, 8]
    rec = pycolmap.Reconstruction()
    db_pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.zeros(3)), np.zeros(3))
    db_kp = cam.img_from_cam(X)
    add_posed_image(rec, "db/a.jpg", cam, db_pose, db_kp)
    add_posed_image(rec, "db/empty.jpg", cam, db_pose, db_kp[:5])
    for j, x in enumerate(X):
        track = pycolmap.Track()
        track.add_element(1, j)
        rec.add_point3D(x, track)
    q_pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0, 0.1, 0])), np.array([0.3, 0, 0.2]))
    q_kp = cam.img_from_cam((X @ q_pose.rotation.matrix().T) + q_pose.translation)
    names = ["query/day/c/q.jpg", "query/day/c/nopoints.jpg", "query/night/c/alone.jpg"]
    feats = {
        n: {"keypoints": q_kp - 0.5, "descriptors": np.zeros((4, 30)), "image_size": np.array([640, 480])}
        for n in names
    }
    feats["db/a.jpg"] = {"keypoints": db_kp - 0.5, "descriptors": np.zeros((4, 30)), "image_size": np.array([640, 480])}
    feats["db/empty.jpg"] = {
        "keypoints": db_kp[:5] - 0.5,
        "descriptors": np.zeros((4, 5)),
        "image_size": np.array([640, 480]),
    }
    write_features(tmp_path / "f.h5", feats, as_half=False)
    write_matches(
        tmp_path / "m.h5",
        {
            (names[0], "db/a.jpg"): (np.arange(30), np.ones(30)),
            (names[1], "db/empty.jpg"): (np.r_[np.arange(5), -np.ones(25, int)], np.ones(30)),
        },
    )
    (tmp_path / "pairs.txt").write_text(f"{names[0]} db/a.jpg\n{names[1]} db/empty.jpg\n")
    (tmp_path / "q.txt").write_text("".join(f"{n} SIMPLE_RADIAL 640 480 500 320 240 0\n" for n in names))
    results = localization.main(
        rec,
        [tmp_path / "q.txt"],
        tmp_path / "pairs.txt",
        tmp_path / "f.h5",
        tmp_path / "m.h5",
        tmp_path / "results.txt",
    )
    log = json.loads((tmp_path / "results_log.json").read_text())
    assert log[names[0]]["success"] and log[names[0]]["num_inliers"] == 30
    assert log[names[1]] == {**log[names[1]], "success": False, "reason": "no retrieved database image has 3D points"}
    assert log[names[2]]["reason"] == "no retrieved images in the pairs file"
    poses = read_poses(results)
    np.testing.assert_allclose(poses["q.jpg"].matrix(), q_pose.matrix(), atol=1e-6)
    assert "alone.jpg" not in poses  # nothing to fall back on
    np.testing.assert_allclose(poses["nopoints.jpg"].matrix(), db_pose.matrix())  # HLoc's stand-in


def test_reference_layout_detection(tmp_path):
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48, params=[50, 32, 24, 0])
    add_posed_image(rec, "db/1.jpg", cam, pycolmap.Rigid3d(pycolmap.Rotation3d(np.zeros(3)), np.ones(3)))
    v11 = tmp_path / "v11"
    (v11 / "3D-models" / "aachen_v_1_1").mkdir(parents=True)
    rec.write(v11 / "3D-models" / "aachen_v_1_1")
    assert find_reference(v11) == ("colmap", v11 / "3D-models" / "aachen_v_1_1")
    v10 = tmp_path / "v10"
    (v10 / "3D-models").mkdir(parents=True)
    write_nvm(rec, v10 / "3D-models" / "aachen_cvpr2018_db.nvm")
    with pytest.raises(FileNotFoundError, match="database_intrinsics.txt"):
        find_reference(v10)
    write_intrinsics(rec, v10 / "3D-models" / "database_intrinsics.txt")
    assert find_reference(v10) == ("nvm", v10 / "3D-models" / "aachen_cvpr2018_db.nvm")
    for layout in (v10, v11):
        ref = load_reference(layout, tmp_path / f"out-{layout.name}")
        np.testing.assert_allclose(ref.find_image_with_name("db/1.jpg").cam_from_world().translation, [1, 1, 1])
        assert (tmp_path / f"out-{layout.name}" / "sfm_reference" / "images.bin").exists()
    with pytest.raises(FileNotFoundError, match="no 3D-models"):
        find_reference(tmp_path)


def test_localization_covisibility_clustering(tmp_path):
    """Retrieved images in two clusters (no shared point): the correct one (30 true points)
    wins over one whose 20 points are wrong."""
    rng = np.random.default_rng(1)
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    rec = pycolmap.Reconstruction()
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.zeros(3)), np.zeros(3))
    X = rng.uniform(-2, 2, (50, 3)) + [0, 0, 8]
    kp = cam.img_from_cam(X)
    add_posed_image(rec, "db/a.jpg", cam, pose, kp[:30])
    add_posed_image(rec, "db/b.jpg", cam, pose, kp[30:])
    for image_id, pts in ((1, X[:30]), (2, X[30:] + rng.uniform(-3, 3, (20, 3)))):
        for j, x in enumerate(pts):
            track = pycolmap.Track()
            track.add_element(image_id, j)
            rec.add_point3D(x, track)
    assert [sorted(c) for c in localization.covisibility_clusters(rec, [1, 2], {})] == [[1], [2]]
    q = "query/day/c/q.jpg"
    write_features(
        tmp_path / "f.h5",
        {
            q: {"keypoints": kp - 0.5, "descriptors": np.zeros((4, 50)), "image_size": np.array([640, 480])},
            "db/a.jpg": {
                "keypoints": kp[:30] - 0.5,
                "descriptors": np.zeros((4, 30)),
                "image_size": np.array([640, 480]),
            },
            "db/b.jpg": {
                "keypoints": kp[30:] - 0.5,
                "descriptors": np.zeros((4, 20)),
                "image_size": np.array([640, 480]),
            },
        },
        as_half=False,
    )
    write_matches(
        tmp_path / "m.h5",
        {
            (q, "db/a.jpg"): (np.r_[np.arange(30), -np.ones(20, int)], np.ones(50)),
            (q, "db/b.jpg"): (np.r_[-np.ones(30, int), np.arange(20)], np.ones(50)),
        },
    )
    (tmp_path / "pairs.txt").write_text(f"{q} db/b.jpg\n{q} db/a.jpg\n")
    (tmp_path / "q.txt").write_text(f"{q} PINHOLE 640 480 500 500 320 240\n")
    conf = {**localization.confs["default"], "covisibility_clustering": True}
    localization.main(
        rec,
        [tmp_path / "q.txt"],
        tmp_path / "pairs.txt",
        tmp_path / "f.h5",
        tmp_path / "m.h5",
        tmp_path / "results.txt",
        conf,
    )
    entry = json.loads((tmp_path / "results_log.json").read_text())[q]
    assert entry["success"] and entry["num_clusters"] == 2 and entry["cluster"] == ["db/a.jpg"]
    assert entry["num_2d3d"] == 30 and entry["num_inliers"] == 30 and entry["db_with_points"] == 2
    np.testing.assert_allclose(read_poses(tmp_path / "results.txt")["q.jpg"].matrix(), pose.matrix(), atol=1e-6)
