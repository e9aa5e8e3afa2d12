"""NVM_V3 / intrinsics reading and writing (mgnet_hloc.nvm) and the conversion between NVM and
COLMAP (pipelines.models)."""

import numpy as np
import pycolmap
import pytest

from mgnet_hloc.nvm import add_posed_image, read_intrinsics, read_nvm, write_intrinsics, write_nvm
from pipelines.models import main, read_model

# A 90-degree rotation about z: quaternion (w, x, y, z) = (cos 45, 0, 0, sin 45).
S = np.sqrt(0.5)
NVM = f"""NVM_V3

2
db/a.jpg 500 1 0 0 0 1 2 3 0 0
db/b.jpg 600 {S} 0 0 {S} 0 0 -4 0 0

2
0 0 10 255 0 0 2 0 0 0 0 1 1 -10 20
1 1 10 0 255 0 2 0 0 0 0 1 7 1 1
"""
INTRINSICS = """db/a.jpg SIMPLE_RADIAL 640 480 500 320 240 0.0
db/b.jpg PINHOLE 800 600 600 610 400 300
"""


@pytest.fixture
def nvm_files(tmp_path):
    (tmp_path / "m.nvm").write_text(NVM)
    (tmp_path / "intrinsics.txt").write_text(INTRINSICS)
    return tmp_path / "m.nvm", tmp_path / "intrinsics.txt"


def test_read_nvm_camera_center_and_keypoints(nvm_files):
    rec = read_nvm(*nvm_files)
    a = rec.find_image_with_name("db/a.jpg")
    b = rec.find_image_with_name("db/b.jpg")
    # The NVM stores the camera CENTER: identity rotation, center (1, 2, 3) -> t = -C.
    np.testing.assert_allclose(a.cam_from_world().translation, [-1, -2, -3])
    np.testing.assert_allclose(a.projection_center(), [1, 2, 3])
    # Rotated camera: t = -R C with R the 90-degree z rotation.
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(b.cam_from_world().rotation.matrix(), R, atol=1e-12)
    np.testing.assert_allclose(b.projection_center(), [0, 0, -4], atol=1e-12)
    np.testing.assert_allclose(b.cam_from_world().translation, [0, 0, 4], atol=1e-12)
    # Cameras come from the intrinsics list, one per image.
    assert rec.cameras[a.camera_id].model.name == "SIMPLE_RADIAL"
    np.testing.assert_allclose(rec.cameras[b.camera_id].params, [600, 610, 400, 300])
    # U V are measured from the image center (w/2, h/2).
    np.testing.assert_allclose(a.points2D[0].xy, [320, 240])
    np.testing.assert_allclose(b.points2D[1].xy, [400 - 10, 300 + 20])
    np.testing.assert_allclose(b.points2D[7].xy, [401, 301])
    assert a.points2D[0].point3D_id == b.points2D[1].point3D_id != b.points2D[7].point3D_id


def test_read_nvm_feature_in_at_most_one_point(nvm_files):
    # Both points claim feature 0 of image 0: the second keeps only its other observation.
    rec = read_nvm(*nvm_files)
    assert rec.num_points3D() == 2
    lengths = sorted(p.track.length() for p in rec.points3D.values())
    assert lengths == [1, 2]
    assert rec.find_image_with_name("db/a.jpg").num_points3D == 1


def test_read_nvm_skip_points(nvm_files):
    rec = read_nvm(*nvm_files, skip_points=True)
    assert rec.num_images() == 2 and rec.num_points3D() == 0


def test_nvm_round_trip(nvm_files, tmp_path):
    rec = read_nvm(*nvm_files)
    write_nvm(rec, tmp_path / "out.nvm")
    write_intrinsics(rec, tmp_path / "out_intrinsics.txt")
    assert (tmp_path / "out_intrinsics.txt").read_text() == (
        "db/a.jpg SIMPLE_RADIAL 640 480 500 320 240 0\ndb/b.jpg PINHOLE 800 600 600 610 400 300\n"
    )
    back = read_nvm(tmp_path / "out.nvm", tmp_path / "out_intrinsics.txt")
    assert back.num_images() == rec.num_images()
    assert back.num_points3D() == rec.num_points3D()
    for image in rec.images.values():
        other = back.find_image_with_name(image.name)
        np.testing.assert_allclose(other.cam_from_world().matrix(), image.cam_from_world().matrix(), atol=1e-12)
        for idx, p2d in enumerate(image.points2D):
            if p2d.has_point3D():
                q = other.points2D[idx]
                assert q.has_point3D()
                np.testing.assert_allclose(q.xy, p2d.xy, atol=1e-6)
                np.testing.assert_allclose(back.points3D[q.point3D_id].xyz, rec.points3D[p2d.point3D_id].xyz)


def test_colmap_to_nvm_cli_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48, params=[50, 32, 24, 0.01])
    for i in range(3):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rng.normal(size=3) * 0.2), rng.normal(size=3))
        add_posed_image(rec, f"db/{i}.jpg", cam, pose, rng.uniform(0, 40, (5, 2)))
    track = pycolmap.Track()
    track.add_element(1, 4)
    track.add_element(3, 0)
    rec.add_point3D(np.array([0.5, 0.2, 3.0]), track, np.array([9, 8, 7], np.uint8))
    (tmp_path / "text").mkdir()
    rec.write_text(tmp_path / "text")
    main(tmp_path / "text", tmp_path / "m.nvm", intrinsics=tmp_path / "intr.txt")
    main(tmp_path / "m.nvm", tmp_path / "bin", intrinsics=tmp_path / "intr.txt")
    back = read_model(tmp_path / "bin")
    assert back.num_points3D() == 1
    p = next(iter(back.points3D.values()))
    assert sorted(back.images[e.image_id].name for e in p.track.elements) == ["db/0.jpg", "db/2.jpg"]
    np.testing.assert_array_equal(p.color, [9, 8, 7])
    for image in rec.images.values():
        np.testing.assert_allclose(
            back.find_image_with_name(image.name).projection_center(),
            image.projection_center(),
            atol=1e-12,
        )


def test_bad_inputs_name_the_file(tmp_path, nvm_files):
    bad = tmp_path / "bad.txt"
    bad.write_text("db/a.jpg SIMPLE_RADIAL 640 480 500 320\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        read_intrinsics(bad)
    nvm = tmp_path / "missing.nvm"
    nvm.write_text(NVM.replace("db/b.jpg 600", "db/c.jpg 600"))
    with pytest.raises(ValueError, match="db/c.jpg not in"):
        read_nvm(nvm, nvm_files[1])
    with pytest.raises(FileNotFoundError, match="no COLMAP model"):
        read_model(tmp_path / "nothing")


def test_cut_nvm_is_named_with_its_line(tmp_path, nvm_files):
    """Issue 10 case 6: an NVM cut short fails naming file and line, never loads partly."""
    nvm = tmp_path / "cut.nvm"
    lines = NVM.splitlines()
    nvm.write_text("\n".join(lines[:8]) + "\n1 1 10 0\n")  # the second point line cut short
    with pytest.raises(ValueError, match=r"cut.nvm:9: expected X Y Z R G B N"):
        read_nvm(nvm, nvm_files[1])
    nvm.write_text("\n".join(lines[:5]) + "\n")  # cut before the point count
    with pytest.raises(ValueError, match="cut.nvm: file ends after the 2 cameras, before the point count"):
        read_nvm(nvm, nvm_files[1])
    nvm.write_text("\n".join(lines[:4]) + "\n")  # cut in the cameras
    with pytest.raises(ValueError, match=r"cut.nvm: file ends early \(after line 4\)"):
        read_nvm(nvm, nvm_files[1])


def _binary_model(path):
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=64, height=48, params=[50, 32, 24, 0.01])
    for i in range(3):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rng.normal(size=3) * 0.2), rng.normal(size=3))
        add_posed_image(rec, f"db/{i}.jpg", cam, pose, rng.uniform(0, 40, (5, 2)))
    for k in range(4):
        track = pycolmap.Track()
        track.add_element(1, k)
        track.add_element(3, k)
        rec.add_point3D(np.array([0.5, 0.2, 3.0 + k]), track, np.array([9, 8, 7], np.uint8))
    path.mkdir()
    rec.write(path)
    return path


@pytest.mark.parametrize(
    "name, keep, message",
    [
        ("images.bin", -3, r"record 3 of 3 \(images id 3\) ends beyond"),  # pycolmap loads it silently
        ("images.bin", 305, r"record 2 of 3 \(.*\) ends beyond"),  # pycolmap: unordered_map::at
        ("images.bin", 4, "4 bytes, not even the record count"),  # pycolmap hangs
        ("points3D.bin", -10, r"record 4 of 4 \(points3D id 4\) ends beyond"),
        ("cameras.bin", -1, r"record 3 of 3 \(cameras id 3\)"),
        ("frames.bin", -20, r"record 3 of 3 \(frames"),
    ],
)
def test_truncated_binary_model_is_named_with_its_record(tmp_path, name, keep, message):
    """Issue 10 case 6: a truncated COLMAP .bin is refused naming the file and record."""
    model = _binary_model(tmp_path / "model")
    (model / name).write_bytes((model / name).read_bytes()[:keep])
    with pytest.raises(ValueError, match=f"{name}: {message}.*truncated"):
        read_model(model)


def test_binary_model_with_extra_bytes_is_refused(tmp_path):
    model = _binary_model(tmp_path / "model")
    assert read_model(model).num_points3D() == 4  # the intact model reads
    with open(model / "points3D.bin", "ab") as f:
        f.write(b"\0" * 5)
    with pytest.raises(ValueError, match="points3D.bin: 5 bytes after its 4 records"):
        read_model(model)
