"""Covisibility, pose and retrieval pairs (pipelines.pairs)."""

import numpy as np
import pycolmap
import pytest

from mgnet_hloc.io import write_features
from pipelines.models import add_posed_image
from pipelines.pairs import (
    covisibility_pairs,
    main,
    pairs_from_file,
    pose_pairs,
    reference_pairs,
    retrieval_pairs,
    retrieval_recall,
)


def model_with_points():
    """4 images; points seen by (a, b, c) x3, (a, b) x2, (c, d) x1, (a, d) x1."""
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=100, params=[100, 100, 50, 50])
    ids = {}
    for i, name in enumerate("abcd"):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.zeros(3)), np.array([-i, 0.0, 0.0]))
        ids[name] = add_posed_image(rec, f"db/{name}.jpg", cam, pose, np.zeros((10, 2)))
    next_kp = {n: 0 for n in "abcd"}
    for names, count in (("abc", 3), ("ab", 2), ("cd", 1), ("ad", 1)):
        for _ in range(count):
            track = pycolmap.Track()
            for n in names:
                track.add_element(ids[n], next_kp[n])
                next_kp[n] += 1
            rec.add_point3D(np.array([0.0, 0.0, 5.0]), track)
    return rec


def test_covisibility_pairs_top_k():
    rec = model_with_points()
    pairs = covisibility_pairs(rec, 2)
    assert pairs == [
        ("db/a.jpg", "db/b.jpg"),
        ("db/a.jpg", "db/c.jpg"),  # 5 and 3 shared (d: 1)
        ("db/b.jpg", "db/a.jpg"),
        ("db/b.jpg", "db/c.jpg"),
        ("db/c.jpg", "db/a.jpg"),
        ("db/c.jpg", "db/b.jpg"),  # a and b tie at 3: by name
        ("db/d.jpg", "db/a.jpg"),
        ("db/d.jpg", "db/c.jpg"),
    ]
    assert reference_pairs(rec, 2) == pairs
    assert covisibility_pairs(rec, 10)[:3] == [
        ("db/a.jpg", "db/b.jpg"),
        ("db/a.jpg", "db/c.jpg"),
        ("db/a.jpg", "db/d.jpg"),
    ]


def test_pose_pairs_distance_and_direction():
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=100, params=[100, 100, 50, 50])

    def add(name, center, yaw_deg):
        R = pycolmap.Rotation3d(np.array([0.0, np.radians(yaw_deg), 0.0]))
        add_posed_image(rec, name, cam, pycolmap.Rigid3d(R, -R.matrix() @ np.asarray(center, float)))

    add("a", [0, 0, 0], 0)
    add("b", [1, 0, 0], 10)
    add("c", [0.5, 0, 0], 90)  # nearest to a but looks sideways: excluded at 60 degrees
    add("d", [3, 0, 0], -20)
    assert pose_pairs(rec, 2, names=["a"]) == [("a", "b"), ("a", "d")]
    assert pose_pairs(rec, 2, max_angle=95, names=["a"]) == [("a", "c"), ("a", "b")]
    # Without points, reference pairs are pose pairs.
    assert reference_pairs(rec, 1) == pose_pairs(rec, 1)


def test_pairs_from_file_and_recall(tmp_path):
    (tmp_path / "netvlad.txt").write_text("q/1.jpg db/a.jpg\nq/1.jpg db/x.jpg\nq/1.jpg db/b.jpg\nother db/a.jpg\n")
    pairs = pairs_from_file(tmp_path / "netvlad.txt", ["q/1.jpg", "q/2.jpg"], ["db/a.jpg", "db/b.jpg"])
    assert pairs == [("q/1.jpg", "db/a.jpg"), ("q/1.jpg", "db/b.jpg")]
    assert pairs_from_file(tmp_path / "netvlad.txt", ["q/1.jpg"], ["db/a.jpg", "db/b.jpg"], 1) == pairs[:1]
    overlap = {"q/1.jpg": {"db/a.jpg", "db/c.jpg"}, "q/2.jpg": {"db/b.jpg"}}
    assert retrieval_recall(pairs, overlap) == pytest.approx(0.25)


def test_bow_retrieval_finds_the_image_with_the_same_words(tmp_path):
    rng = np.random.default_rng(0)
    words = rng.normal(size=(40, 128))
    db, feats = [], {}
    for i in range(6):  # each db image draws its descriptors from its own 10 of 40 "words"
        own = words[rng.choice(40, 10, replace=False)]
        desc = own[rng.integers(0, 10, 200)] + 0.05 * rng.normal(size=(200, 128))
        name = f"db/{i}.jpg"
        db.append(name)
        feats[name] = {
            "keypoints": rng.uniform(0, 99, (200, 2)),
            "descriptors": desc.T,
            "image_size": np.array([100, 100]),
        }
        if i in (2, 4):  # the query re-draws from the same words as db image i
            q = own[rng.integers(0, 10, 150)] + 0.05 * rng.normal(size=(150, 128))
            feats[f"query/{i}.jpg"] = {
                "keypoints": rng.uniform(0, 99, (150, 2)),
                "descriptors": q.T,
                "image_size": np.array([100, 100]),
            }
    write_features(tmp_path / "f.h5", feats, as_half=False)
    conf = {"num_words": 40, "samples_per_image": 100, "max_samples": 10_000, "iterations": 10, "seed": 0}
    pairs = retrieval_pairs(tmp_path / "f.h5", ["query/2.jpg", "query/4.jpg"], db, 1, conf)
    assert pairs == [("query/2.jpg", "db/2.jpg"), ("query/4.jpg", "db/4.jpg")]
    out = main(
        tmp_path / "pairs.txt", 2, features=tmp_path / "f.h5", query_names=["query/2.jpg"], db_names=db, conf=conf
    )
    lines = out.read_text().splitlines()
    assert len(lines) == 2 and lines[0] == "query/2.jpg db/2.jpg"


def brute_force_pose_pairs(rec, num, max_angle=60.0, names=None, candidates=None):
    """All distances from each image (row norms, as pose_pairs computes them, so that exact
    ties stay ties), sorted by (distance, name): the definition."""
    images = sorted(rec.images.values(), key=lambda im: im.name)
    centers = np.array([im.projection_center() for im in images])
    pairs = []
    for i, a in enumerate(images):
        if names is not None and a.name not in names:
            continue
        dist = np.linalg.norm(centers - centers[i], axis=1)
        near = [
            (dist[j], b.name)
            for j, b in enumerate(images)
            if b.name != a.name
            and (candidates is None or b.name in candidates)
            and a.viewing_direction() @ b.viewing_direction() >= np.cos(np.radians(max_angle))
        ]
        pairs += [(a.name, b) for _, b in sorted(near)[:num]]
    return pairs


@pytest.mark.parametrize("layout", ["street", "cube", "one place"])
def test_pose_pairs_equal_all_distances_on_a_grid(layout):
    """The grid search gives exactly the all-pairs result (ties, far cells, subsets)."""
    from pipelines.demo import look_at

    rng = np.random.default_rng(1)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=100, height=100, params=[100, 100, 50, 50])
    for i in range(120):
        c = {
            "street": [rng.uniform(0, 80), rng.uniform(-0.5, 0.5), 0.0],
            "cube": np.round(rng.uniform(-3, 3, 3)),
            "one place": [1.0, 2.0, 3.0],
        }[layout]
        c = np.asarray(c, float)
        add_posed_image(rec, f"{i:03d}", cam, look_at(c, c + [rng.uniform(-8, 8), 0, 10]))
    for num in (1, 7, 200):
        assert pose_pairs(rec, num) == brute_force_pose_pairs(rec, num)
    names, candidates = {f"{i:03d}" for i in range(0, 120, 3)}, {f"{i:03d}" for i in range(1, 120, 2)}
    assert pose_pairs(rec, 5, names=sorted(names), candidates=sorted(candidates)) == brute_force_pose_pairs(
        rec, 5, names=names, candidates=candidates
    )
