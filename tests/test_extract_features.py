"""SIFT extraction into features.h5: conventions, resizing, skipping, unreadable images."""

import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest

from shared_data import strecha_scene
from mgnet_hloc import extract_features as ef
from mgnet_hloc import io
from mgnet_hloc.geometry import relative_pose, skew


def _textured(h, w, seed=0):
    rs = np.random.RandomState(seed)
    image = cv2.GaussianBlur((rs.rand(h, w) * 255).astype(np.uint8), (0, 0), 2)
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)


def _blobs(h, w, centers, sigma=4.0):
    yy, xx = np.mgrid[:h, :w]
    image = sum(np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2)) for cx, cy in centers)
    return (255 * image / image.max()).astype(np.uint8)


def _nearest(kpts, points):
    return np.array([kpts[np.argmin(np.linalg.norm(kpts - p, axis=1))] for p in points])


def test_keypoints_have_pixel_centers_at_integers():
    centers = np.array([(60, 50), (150, 120), (100, 160)], float)
    feats = ef.extract_sift(_blobs(200, 240, centers), ef.confs["sift"])
    np.testing.assert_allclose(_nearest(feats["keypoints"], centers), centers, atol=0.05)


def test_resized_keypoints_are_mapped_back():
    # 3200 px wide -> resized to 1600: keypoints come back in original pixels
    centers = np.array([(800, 300), (2400, 500), (1601, 201)], float)
    image = _blobs(700, 3200, centers, sigma=8.0)
    feats = ef.extract_sift(image, ef.confs["sift"])
    np.testing.assert_array_equal(feats["image_size"], [3200, 700])
    np.testing.assert_allclose(_nearest(feats["keypoints"], centers), centers, atol=0.3)


def test_extract_sift_outputs_rootsift_and_keypoint_limit():
    feats = ef.extract_sift(_textured(900, 1200), ef.confs["sift-4096"])
    n = len(feats["keypoints"])
    assert 1000 < n <= 4096
    assert feats["descriptors"].shape == (128, n) and feats["descriptors"].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats["descriptors"], axis=0), 1, atol=1e-3)
    assert feats["descriptors"].min() >= 0  # square roots
    assert feats["scores"].shape == feats["scales"].shape == feats["oris"].shape == (n,)
    rgb = np.repeat(_textured(300, 400)[..., None], 3, axis=2)
    assert len(ef.extract_sift(rgb, ef.confs["sift"])["keypoints"]) > 100
    with pytest.raises(ValueError, match="uint8"):
        ef.extract_sift(rgb.astype(np.float32), ef.confs["sift"])


def test_main_writes_hloc_layout_skips_done_and_reports_unreadable(tmp_path, caplog):
    images = tmp_path / "images"
    (images / "db").mkdir(parents=True)
    cv2.imwrite(str(images / "db" / "a.png"), _textured(300, 400, 1))
    cv2.imwrite(str(images / "b.jpg"), _textured(240, 320, 2))
    (images / "db" / "broken.jpg").write_bytes(b"not an image")
    with caplog.at_level("INFO", logger="mgnet_hloc"):
        path = ef.main(ef.confs["sift-4096"], images, tmp_path / "out")
    assert path == tmp_path / "out" / "feats-sift-n4096.h5"
    assert "db/broken.jpg" in caplog.text and "1 failed" in caplog.text
    assert io.list_h5_names(path) == ["b.jpg", "db/a.png"]
    with h5py.File(path, "r") as fd:
        grp = fd["db"]["a.png"]
        assert set(grp) == {"keypoints", "descriptors", "scores", "scales", "oris", "image_size"}
        assert grp["descriptors"].dtype == np.float16
        np.testing.assert_array_equal(grp["image_size"][()], [400, 300])
        first = grp["keypoints"][()]
    caplog.clear()
    with caplog.at_level("INFO", logger="mgnet_hloc"):  # only the broken image is retried
        ef.main(ef.confs["sift-4096"], images, tmp_path / "out", image_list=["db/a.png", "b.jpg"])
    assert "Skipping the extraction" in caplog.text
    np.testing.assert_array_equal(io.read_features(path, "db/a.png")["keypoints"], first)


def test_cli(tmp_path):
    (tmp_path / "images").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), _textured(200, 300))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mgnet_hloc.extract_features",
            "--conf",
            "sift",
            "--image_dir",
            str(tmp_path / "images"),
            "--export_dir",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert io.list_h5_names(tmp_path / "out" / "feats-sift.h5") == ["a.png"]


@pytest.mark.shared_data
def test_strecha_matches_agree_with_ground_truth():
    scene = strecha_scene("fountain-P11")
    from mgnet_hloc.nearest_neighbor import match_nearest_neighbor

    def camera(name):
        rows = np.loadtxt(scene / "gt_dense_cameras" / f"{name}.camera", max_rows=8)
        K = rows[:3].copy()
        K[:2] /= 2  # ground truth is for 3072x2048, images are 1536x1024
        return K, rows[4:7].T, -rows[4:7].T @ rows[7]

    feats = [
        ef.extract_sift(ef.read_image(scene / "images" / n), ef.confs["sift-4096"]) for n in ("0003.jpg", "0005.jpg")
    ]
    assert all(len(f["keypoints"]) == 4096 for f in feats)
    m = match_nearest_neighbor(feats[0]["descriptors"], feats[1]["descriptors"], ratio_threshold=0.8)
    (K0, R0, t0), (K1, R1, t1) = camera("0003.jpg"), camera("0005.jpg")
    R, t = relative_pose(R0, t0, R1, t1)
    F = np.linalg.inv(K1).T @ skew(t) @ R @ np.linalg.inv(K0)
    x0 = np.c_[feats[0]["keypoints"][m[:, 0]], np.ones(len(m))]
    x1 = np.c_[feats[1]["keypoints"][m[:, 1]], np.ones(len(m))]
    lines = x0 @ F.T
    dist = np.abs(np.sum(lines * x1, 1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert len(m) > 500 and np.median(dist) < 0.5


def test_image_dir_is_a_folder_not_a_pattern(tmp_path):
    """Issue 10 case 7: a folder named like a glob pattern works; missing, not a folder and
    empty are three different errors naming it."""
    images = tmp_path / "br[1]"
    (images / "sub").mkdir(parents=True)
    cv2.imwrite(str(images / "sub" / "a.png"), _textured(50, 60))
    (images / "notes.txt").write_text("not an image")
    assert ef.list_images(images) == ["sub/a.png"]
    with pytest.raises(FileNotFoundError, match=r"Image folder .*absent does not exist"):
        ef.list_images(tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match=r"Image folder .*absent does not exist"):
        ef.main(ef.confs["sift"], tmp_path / "absent", tmp_path / "out", image_list=["a.png"])
    with pytest.raises(NotADirectoryError, match=r"notes.txt is not a folder"):
        ef.list_images(images / "notes.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"Image folder .*empty holds no image"):
        ef.list_images(tmp_path / "empty")
