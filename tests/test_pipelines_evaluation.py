"""Results-file format and localization-accuracy maths on hand-made poses."""

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from mgnet_hloc.io import write_features, write_matches
from pipelines.evaluation import (
    correspondence_accuracy,
    format_table,
    main,
    pose_errors,
    runs_from_arguments,
    summarize,
)
from pipelines.models import add_posed_image
from pipelines.results import log_path, read_poses, write_poses


def pose(center, axis_angle_deg=(0.0, 0.0, 0.0)):
    """cam_from_world with the given camera center and rotation (axis-angle in degrees)."""
    R = pycolmap.Rotation3d(np.radians(np.asarray(axis_angle_deg, np.float64)))
    return pycolmap.Rigid3d(R, -R.matrix() @ np.asarray(center, np.float64))


def test_results_file_format(tmp_path):
    # 180 degrees about x: quaternion (w, x, y, z) = (0, 1, 0, 0); t = -R c.
    p = pose([1.0, 2.0, 3.0], [180.0, 0.0, 0.0])
    write_poses({"query/night/nexus5x/IMG_1.jpg": p, "query/day/x/b.jpg": pose([0, 0, 0])}, tmp_path / "r.txt")
    lines = (tmp_path / "r.txt").read_text().splitlines()
    assert lines[1] == "b.jpg 1 0 0 0 0 0 0"
    fields = lines[0].split()
    assert fields[0] == "IMG_1.jpg"
    np.testing.assert_allclose(np.abs([float(v) for v in fields[1:5]]), [0, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose([float(v) for v in fields[5:]], [-1, 2, 3], atol=1e-12)
    back = read_poses(tmp_path / "r.txt")
    np.testing.assert_allclose(back["IMG_1.jpg"].matrix(), p.matrix(), atol=1e-12)


def test_results_file_errors(tmp_path):
    with pytest.raises(ValueError, match="share the file name"):
        write_poses({"query/a/x.jpg": pose([0, 0, 0]), "query/b/x.jpg": pose([0, 0, 0])}, tmp_path / "r.txt")
    (tmp_path / "bad.txt").write_text("a.jpg 1 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="bad.txt:1"):
        read_poses(tmp_path / "bad.txt")


def test_pose_errors_and_recall():
    gt = {f"q{i}.jpg": pose([0, 0, 0]) for i in range(5)}
    results = {
        "q0.jpg": pose([0.1, 0, 0], [0, 1.0, 0]),  # 0.1 m, 1 deg: within all
        "q1.jpg": pose([0, 0.3, 0.4], [0, 0, 3.0]),  # 0.5 m, 3 deg: from (0.5, 5)
        "q2.jpg": pose([0, 0, 0.9], [0, 0, 12.0]),  # 0.9 m, 12 deg: none
        "q3.jpg": pose([0, 2.7, 3.6], [0, 0, 9.0]),  # 4.5 m, 9 deg: only (5, 10)
        # q4 missing: failure
    }
    errors = pose_errors(results, gt)
    np.testing.assert_allclose(errors["q1.jpg"], [0.5, 3.0], atol=1e-9)
    np.testing.assert_allclose(errors["q3.jpg"], [4.5, 9.0], atol=1e-9)
    assert errors["q4.jpg"] == (np.inf, np.inf)
    s = summarize(list(errors.values()))
    assert s["recall"] == {"0.25m,2deg": 20.0, "0.5m,5deg": 40.0, "1m,10deg": 40.0, "5m,10deg": 60.0}
    assert s["failures"] == 1 and s["num_queries"] == 5
    assert s["median_position_m"] == pytest.approx(0.7)
    assert s["median_rotation_deg"] == pytest.approx(6.0)
    # A query marked failed counts as a failure even with a pose.
    assert pose_errors(results, gt, failed={"q0.jpg"})["q0.jpg"] == (np.inf, np.inf)


def test_main_two_runs_side_by_side(tmp_path):
    (tmp_path / "day.txt").write_text(
        "query/day/cam/d0.jpg PINHOLE 10 10 5 5 5 5\nquery/day/cam/d1.jpg PINHOLE 10 10 5 5 5 5\n"
    )
    (tmp_path / "night.txt").write_text("query/night/cam/n0.jpg PINHOLE 10 10 5 5 5 5\n")
    gt = {n: pose([1, 1, 1]) for n in ("d0.jpg", "d1.jpg", "n0.jpg")}
    write_poses(gt, tmp_path / "gt.txt")
    write_poses(gt, tmp_path / "a.txt")
    write_poses({"d0.jpg": pose([1, 1, 1.2]), "d1.jpg": pose([1, 1, 1]), "n0.jpg": pose([9, 9, 9])}, tmp_path / "b.txt")
    log_path(tmp_path / "b.txt").write_text(json.dumps({"query/day/cam/d1.jpg": {"success": False}}))
    summaries = main(
        {"A": tmp_path / "a.txt", "B": tmp_path / "b.txt"},
        tmp_path / "gt.txt",
        tmp_path / "out",
        query_lists=[tmp_path / "day.txt", tmp_path / "night.txt"],
    )
    assert summaries["A"]["day"]["recall"]["0.25m,2deg"] == 100.0
    assert summaries["B"]["day"]["recall"] == {
        "0.25m,2deg": 50.0,
        "0.5m,5deg": 50.0,
        "1m,10deg": 50.0,
        "5m,10deg": 50.0,
    }
    assert summaries["B"]["day"]["failures"] == 1
    assert summaries["B"]["night"]["recall"]["5m,10deg"] == 0.0
    assert summaries["B"]["night"]["failures"] == 0
    table = (tmp_path / "out" / "report.md").read_text().splitlines()
    assert table[2].startswith("| A | 100.0/100.0/100.0/100.0 | 100.0/100.0/100.0/100.0 | 0.000, 0.00")
    assert table[3].startswith("| B | 50.0/50.0/50.0/50.0 | 0.0/0.0/0.0/0.0 | 0.200, 0.00 | 13.856, 0.00 | 1/2 | 0/1")
    assert json.loads((tmp_path / "out" / "report.json").read_text()) == summaries
    assert (tmp_path / "out" / "report.png").stat().st_size > 1000
    assert "day (2 queries)" in table[0] and "night (1 query)" in table[0]
    assert format_table(summaries, query_counts={"day": 2, "night": 1}) == "\n".join(table) + "\n"


def test_correspondence_accuracy_counts_what_the_gt_pose_reprojects(tmp_path):
    """Five 3D points seen by one database image and matched by a night query whose GT
    camera sits at the origin: exact, 5 px off and 11.9 px off count; 12.5 px off and a point
    behind the camera do not. A day query without retrieved images has none."""
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=100, params=[100, 100, 50, 50])
    xyz = np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [0.0, 1.0, 10.0], [1.0, 1.0, 10.0], [0.0, 0.0, -10.0]])
    rec = pycolmap.Reconstruction()
    db_id = add_posed_image(rec, "db/a.jpg", cam, pose([0.0, 0.0, -1.0]), np.zeros((5, 2)))
    for k, point in enumerate(xyz):
        track = pycolmap.Track()
        track.add_element(db_id, k)
        rec.add_point3D(point, track)
    projected = np.array([[50.0, 50.0], [60.0, 50.0], [50.0, 60.0], [60.0, 60.0], [50.0, 50.0]])  # pixel edges
    offsets = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 11.9], [12.5, 0.0], [0.0, 0.0]])
    query, day = "query/night/cam/n0.jpg", "query/day/cam/d0.jpg"
    features = tmp_path / "feats.h5"
    write_features(
        features,
        {  # keypoints as HLoc stores them: pixel centres at integers, 0.5 less than COLMAP's
            name: {"keypoints": kpts, "descriptors": np.zeros((128, 5)), "image_size": np.array([100, 100])}
            for name, kpts in ((query, projected + offsets - 0.5), (day, projected), ("db/a.jpg", projected))
        },
        as_half=False,
    )
    matches = tmp_path / "matches.h5"
    write_matches(matches, {(query, "db/a.jpg"): (np.arange(5), np.ones(5))})
    (tmp_path / "pairs.txt").write_text(f"{query} db/a.jpg\n")
    gt = {"n0.jpg": pose([0.0, 0.0, 0.0]), "d0.jpg": pose([0.0, 0.0, 0.0])}
    queries = {query: cam, day: cam, "query/night/cam/no-gt.jpg": cam}
    counts = correspondence_accuracy(rec, queries, tmp_path / "pairs.txt", features, matches, gt, 12.0)
    assert counts == {query: (5, 3), day: (0, 0)}
    assert correspondence_accuracy(rec, queries, tmp_path / "pairs.txt", features, matches, gt, 4.0)[query] == (5, 1)


def test_main_reports_correspondences(tmp_path):
    (tmp_path / "day.txt").write_text("query/day/cam/d0.jpg PINHOLE 10 10 5 5 5 5\n")
    (tmp_path / "night.txt").write_text(
        "query/night/cam/n0.jpg PINHOLE 10 10 5 5 5 5\nquery/night/cam/n1.jpg PINHOLE 10 10 5 5 5 5\n"
    )
    gt = {n: pose([1, 1, 1]) for n in ("d0.jpg", "n0.jpg", "n1.jpg")}
    write_poses(gt, tmp_path / "gt.txt")
    write_poses(gt, tmp_path / "a.txt")
    counts = {"query/day/cam/d0.jpg": (40, 30), "query/night/cam/n0.jpg": (10, 2), "query/night/cam/n1.jpg": (0, 0)}
    summaries = main(
        {"A": tmp_path / "a.txt"},
        tmp_path / "gt.txt",
        tmp_path / "out",
        [tmp_path / "day.txt", tmp_path / "night.txt"],
        correspondences={"A": counts},
        max_error_px=12.0,
    )
    assert summaries["A"]["night"]["correspondences"] == {
        "num_queries": 2,
        "correspondences": 10,
        "correct": 2,
        "precision": 0.2,
        "median_correct": 1.0,
    }
    assert summaries["A"]["day"]["correspondences"]["precision"] == 0.75
    table = (tmp_path / "out" / "report.md").read_text().splitlines()
    assert table[4].endswith("reproject within 12 px:")
    assert table[-1] == "| A | 30 / 40 (0.75), 30 | 2 / 10 (0.20), 1 |"


def test_several_localizations_of_the_same_queries_pool(tmp_path):
    (tmp_path / "night.txt").write_text(
        "query/night/cam/n0.jpg PINHOLE 10 10 5 5 5 5\nquery/night/cam/n1.jpg PINHOLE 10 10 5 5 5 5\n"
    )
    gt = {n: pose([1, 1, 1]) for n in ("n0.jpg", "n1.jpg")}
    write_poses(gt, tmp_path / "gt.txt")
    write_poses(gt, tmp_path / "seed0.txt")  # both within every threshold
    write_poses({"n0.jpg": pose([1, 1, 1]), "n1.jpg": pose([9, 9, 9])}, tmp_path / "seed1.txt")  # one
    write_poses({"n0.jpg": pose([1, 1, 1])}, tmp_path / "seed2.txt")  # one, n1 missing: failed
    summaries = main(
        {"A": [tmp_path / f"seed{k}.txt" for k in range(3)]},
        tmp_path / "gt.txt",
        tmp_path / "out",
        [tmp_path / "night.txt"],
    )
    night = summaries["A"]["night"]
    assert night["num_queries"] == 6 and night["failures"] == 1
    assert night["recall"]["0.25m,2deg"] == pytest.approx(100 * 4 / 6)
    assert (tmp_path / "out" / "report.md").read_text().splitlines()[2].endswith("| 1/6 |")


def test_results_arguments_label_runs_and_pool_a_repeated_label():
    runs = runs_from_arguments(["A=out/a.txt", "out/b.txt", "A=out/a_seed1.txt", "x=y=z.txt"])
    assert runs == {"A": [Path("out/a.txt"), Path("out/a_seed1.txt")], "b": Path("out/b.txt"), "x=y": Path("z.txt")}
