"""match_features: HLoc's semantics (keys, skip done, (a, b) once), resume after a kill,
errors naming the bad file / image / pair."""

import logging
import re
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest
import torch

from mgnet_hloc import io, load_model
from mgnet_hloc import pairs as pairs_file
from mgnet_hloc import match_features as mf
from mgnet_hloc import matchers
from mgnet_hloc.nearest_neighbor import NearestNeighborMatcher
from mgnet_hloc.validation import all_finite

NAMES = ["db/a.jpg", "db/b.jpg", "db/c.jpg", "query/day/q1.jpg", "query/night/q2.jpg"]


@pytest.fixture(autouse=True)
def no_worker_processes(monkeypatch):
    monkeypatch.setattr(mf, "NUM_WORKERS", 0)  # starting workers costs more than these tiny runs


def _write_features(path, n=60, d=32, seed=0, empty=()):
    """Every image sees a random permutation of the same n base descriptors (+ noise)."""
    rs = np.random.RandomState(seed)
    base = rs.randn(d, n)
    feats = {}
    for name in NAMES:
        k = 0 if name in empty else n
        desc = base[:, rs.permutation(n)[:k]] + 0.05 * rs.randn(d, k)
        feats[name] = {
            "keypoints": (rs.rand(k, 2) * [640, 480]).astype(np.float32),
            "descriptors": (desc / np.linalg.norm(desc, axis=0)).astype(np.float32),
            "scores": np.zeros(k, np.float32),
            "image_size": np.array([640, 480]),
        }
    io.write_features(path, feats)
    return path


def _pairs(path, pairs):
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _all_pairs():
    return [(a, b) for a in NAMES for b in NAMES if a != b]  # every pair in both orders


def _keys(path):
    keys = set()
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda k, o: keys.add(o.parent.name.strip("/")) if isinstance(o, h5py.Dataset) else None)
    return keys


def test_hloc_naming_each_pair_once_and_skip_done(tmp_path, caplog):
    _write_features(tmp_path / "feats-sift.h5")
    pairs = _pairs(
        tmp_path / "pairs-test.txt",
        [("query/day/q1.jpg", "db/a.jpg"), ("db/a.jpg", "query/day/q1.jpg"), ("db/a.jpg", "db/b.jpg")],
    )
    with caplog.at_level(logging.INFO, logger="mgnet_hloc"):
        path = mf.main(mf.confs["NN-mutual"], pairs, "feats-sift", tmp_path)
    assert path == tmp_path / "feats-sift_matches-NN-mutual_pairs-test.h5"
    assert _keys(path) == {"query-day-q1.jpg/db-a.jpg", "db-a.jpg/db-b.jpg"}
    assert "Matched 2 pairs" in caplog.text and "pairs/s" in caplog.text
    with h5py.File(path, "r") as fd:
        assert fd["db-a.jpg"]["db-b.jpg"]["matches0"].dtype == np.int16
        assert fd["db-a.jpg"]["db-b.jpg"]["matching_scores0"].dtype == np.float16
    m, _ = io.read_matches(path, "db/a.jpg", "query/day/q1.jpg")  # reversed lookup
    assert len(m) > 40  # most of the 60 shared descriptors are mutual nearest neighbours
    first = io.read_matches(path, "db/a.jpg", "db/b.jpg")
    caplog.clear()
    _pairs(pairs, [("db/b.jpg", "db/a.jpg"), ("db/b.jpg", "db/c.jpg")])
    with caplog.at_level(logging.INFO, logger="mgnet_hloc"):
        mf.main(mf.confs["NN-mutual"], pairs, "feats-sift", tmp_path)
    assert "Matched 1 pairs" in caplog.text
    assert _keys(path) == {"query-day-q1.jpg/db-a.jpg", "db-a.jpg/db-b.jpg", "db-b.jpg/db-c.jpg"}
    np.testing.assert_array_equal(io.read_matches(path, "db/a.jpg", "db/b.jpg")[0], first[0])


def test_overwrite_keeps_the_stored_orientation(tmp_path):
    feats = _write_features(tmp_path / "f.h5")
    path = tmp_path / "m.h5"
    strict = {"output": "strict", "model": {"name": "nearest_neighbor", "distance_threshold": 0.01}}
    mf.main(strict, _pairs(tmp_path / "p.txt", [("db/b.jpg", "db/a.jpg")]), feats, matches=path)
    first = io.read_matches(path, "db/a.jpg", "db/b.jpg")[0]
    mf.main(
        mf.confs["NN-mutual"],
        _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")]),
        feats,
        matches=path,
        overwrite=True,
    )
    assert _keys(path) == {"db-b.jpg/db-a.jpg"}
    mutual = io.read_matches(path, "db/a.jpg", "db/b.jpg")[0]
    assert len(first) == 0 and len(mutual) > 40


def test_ratio_baseline_keeps_fewer_and_features_ref(tmp_path):
    feats = _write_features(tmp_path / "f.h5")
    ref = _write_features(tmp_path / "ref.h5", seed=1)
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")])
    mutual = mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "mutual.h5", features_ref=ref)
    ratio = mf.main(mf.confs["NN-ratio"], pairs, feats, matches=tmp_path / "ratio.h5", features_ref=ref)
    m_mutual, _ = io.read_matches(mutual, "db/a.jpg", "db/b.jpg")
    m_ratio, _ = io.read_matches(ratio, "db/a.jpg", "db/b.jpg")
    assert set(map(tuple, m_ratio)) < set(map(tuple, m_mutual))
    # image 1 of the pair comes from features_ref
    ref_desc = io.read_features(ref, "db/b.jpg")["descriptors"].astype(np.float32)
    q_desc = io.read_features(feats, "db/a.jpg")["descriptors"].astype(np.float32)
    from mgnet_hloc.nearest_neighbor import match_nearest_neighbor

    np.testing.assert_array_equal(m_mutual, match_nearest_neighbor(q_desc, ref_desc))
    with pytest.raises(ValueError, match="matches as Path"):
        mf.main(mf.confs["NN-mutual"], pairs, feats)


def test_resume_after_kill_loses_and_duplicates_nothing(tmp_path):
    feats = _write_features(tmp_path / "f.h5")
    pairs = _pairs(tmp_path / "p.txt", _all_pairs())  # 20 lines, 10 unordered pairs
    reference = mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "ref.h5")
    killed = tmp_path / "killed.h5"
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from mgnet_hloc import io, match_features as mf
        mf.NUM_WORKERS, mf.FLUSH_ITEMS = 0, 2
        add, count = io.H5Appender.add, [0]
        def add_then_die(self, *args, **kwargs):
            add(self, *args, **kwargs)
            count[0] += 1
            if count[0] == 5:
                os.kill(os.getpid(), signal.SIGKILL)
        io.H5Appender.add = add_then_die
        mf.main(mf.confs["NN-mutual"], Path({str(pairs)!r}), Path({str(feats)!r}), matches=Path({str(killed)!r}))
    """)
    assert subprocess.run([sys.executable, "-c", script]).returncode == -9
    assert not killed.exists()  # nothing merged yet, 2 parts of 2 pairs each flushed
    assert len(list(tmp_path.glob("killed.h5.parts/part-*.h5"))) == 2
    resumed = mf.main(mf.confs["NN-mutual"], pairs, feats, matches=killed)
    assert _keys(resumed) == _keys(reference) and len(_keys(reference)) == 10
    for a, b in pairs_file.unique_pairs(pairs_file.parse_pairs(pairs)):
        for got, want in zip(io.read_matches(resumed, a, b), io.read_matches(reference, a, b)):
            np.testing.assert_array_equal(got, want)
    assert not (tmp_path / "killed.h5.parts").exists()


def test_pair_with_unknown_image_is_named_before_matching(tmp_path):
    feats = _write_features(tmp_path / "f.h5")
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg"), ("db/a.jpg", "db/zzz.jpg")])
    with pytest.raises(ValueError, match=r"'db/zzz.jpg' of pair \('db/a.jpg', 'db/zzz.jpg'\) is not in .*f.h5"):
        mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        mf.main(mf.confs["NN-mutual"], pairs, tmp_path / "missing.h5", matches=tmp_path / "m.h5")


def test_truncated_features_file_is_named(tmp_path):
    feats = _write_features(tmp_path / "f.h5")
    data = feats.read_bytes()
    feats.write_bytes(data[: len(data) // 3])
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")])
    with pytest.raises(OSError, match="f.h5.*truncated or corrupted"):
        mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")


def test_zero_keypoints_give_empty_matches_and_a_warning(tmp_path, caplog):
    feats = _write_features(tmp_path / "f.h5", empty=("db/c.jpg",))
    pairs = _pairs(tmp_path / "p.txt", [("db/c.jpg", "db/a.jpg"), ("db/a.jpg", "db/c.jpg"), ("db/a.jpg", "db/b.jpg")])
    with caplog.at_level(logging.WARNING, logger="mgnet_hloc"):
        path = mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    assert "Image db/c.jpg has no keypoints" in caplog.text
    with h5py.File(path, "r") as fd:
        assert fd["db-c.jpg/db-a.jpg/matches0"].shape == (0,)
    assert io.read_matches(path, "db/a.jpg", "db/c.jpg")[0].shape == (0, 2)
    assert len(io.read_matches(path, "db/a.jpg", "db/b.jpg")[0]) > 40


def test_mgnet_conf_with_intrinsics_scores_the_nn_matches(tmp_path, caplog):
    feats = _write_features(tmp_path / "f.h5", n=30)
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")])
    nn = mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "nn.h5")
    torch.manual_seed(0)
    weights = tmp_path / "random.pt"
    from mgnet_hloc import load_model, save_checkpoint

    save_checkpoint(weights, load_model(None, device="cpu"))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    conf = {
        "output": "matches-mgnet",
        "model": {**mf.confs["mgnet"]["model"], "weights": str(weights), "threshold": -1.0, "device": "cpu"},
    }
    with caplog.at_level(logging.WARNING, logger="mgnet_hloc"):
        out = mf.main(conf, pairs, feats, matches=tmp_path / "mgnet.h5", intrinsics={"db/a.jpg": K})
    assert "No intrinsics for 1 image(s) (e.g. db/b.jpg)" in caplog.text
    m_nn, _ = io.read_matches(nn, "db/a.jpg", "db/b.jpg")
    m_mg, s_mg = io.read_matches(out, "db/a.jpg", "db/b.jpg")
    np.testing.assert_array_equal(m_mg, m_nn)  # threshold -1 keeps every putative match
    assert ((s_mg >= 0) & (s_mg <= 1)).all()
    with pytest.raises(ValueError, match="Unknown matcher 'superglue'"):
        mf.main({"output": "x", "model": {"name": "superglue"}}, pairs, feats, matches=tmp_path / "x.h5")


def test_cli(tmp_path):
    _write_features(tmp_path / "feats-sift-n4096.h5")
    pairs = _pairs(tmp_path / "pairs.txt", [("db/a.jpg", "db/b.jpg")])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "mgnet_hloc.match_features",
            "--conf",
            "NN-ratio",
            "--pairs",
            str(pairs),
            "--export_dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "feats-sift-n4096_matches-NN-mutual-ratio.8_pairs.h5"
    assert _keys(out) == {"db-a.jpg/db-b.jpg"}


def _write_scene(path, sizes, seed=0):
    """Images of one set of 3D points from cameras translated sideways (30% of the
    keypoints moved at random: outliers), with different numbers of keypoints each; SIFT
    scales and orientations per point, the same in every image up to noise."""
    rs = np.random.RandomState(seed)
    cues = np.random.RandomState(seed + 1)
    n = max(sizes.values())
    base_desc = rs.randn(32, n)
    points = np.c_[rs.uniform(-2, 2, (n, 2)), rs.uniform(4, 8, n)]
    scales, oris = cues.uniform(1.5, 6.0, n), cues.uniform(-180.0, 180.0, n)
    feats = {}
    for i, name in enumerate(NAMES):
        keep = rs.permutation(n)[: sizes[name]]
        desc = base_desc[:, keep] + 0.05 * rs.randn(32, len(keep))
        p = points[keep] + [0.3 * i, 0.1 * i, 0]
        kpts = 768 * p[:, :2] / p[:, 2:] + [320, 240] + 0.3 * rs.randn(len(keep), 2)
        outliers = rs.rand(len(keep)) < 0.3
        kpts[outliers] = rs.rand(outliers.sum(), 2) * [640, 480]
        feats[name] = {
            "keypoints": kpts.astype(np.float32),
            "descriptors": (desc / np.linalg.norm(desc, axis=0)).astype(np.float32),
            "scores": np.zeros(len(keep), np.float32),
            "image_size": np.array([640, 480]),
            "scales": (scales[keep] * (1 + 0.05 * cues.randn(len(keep)))).astype(np.float32),
            "oris": (oris[keep] + 2.0 * cues.randn(len(keep))).astype(np.float32),
        }
    io.write_features(path, feats)
    return path


def test_mgnet_batches_give_the_unbatched_matches(tmp_path, monkeypatch, caplog):
    # pairs of 0 (no keypoints), 5 (< 8) and 200 to 400 keypoints.
    sizes = dict(zip(NAMES, [0, 5, 200, 300, 400]))
    feats = _write_scene(tmp_path / "f.h5", sizes)
    pairs = _pairs(tmp_path / "p.txt", [(a, b) for i, a in enumerate(NAMES) for b in NAMES[i + 1 :]])
    monkeypatch.setattr(mf, "SORT_WINDOW", 1)  # several windows, the last one short
    # float32 sums of other shapes (a batch of 3, other thread counts) round differently: the
    # scores move by float rounding (the eight-point solve is fp64; in fp32 its E amplified that
    # to a few hundredths), so a score next to the keep threshold may land on either side of it.
    # What is meant: the same putative matches, close scores, and the same decision for every
    # match whose scores are farther than that tolerance from the threshold. With threshold -1
    # every putative match is written with its score, so both runs' full scores are compared and
    # the weights' threshold is applied here.
    keep_threshold = load_model("default", device="cpu").conf["keep_threshold"]
    tolerance = 1e-4  # the largest score change tolerated, and the margin around the threshold
    out = {}
    for batch_size in (1, 3):
        conf = {
            **mf.confs["mgnet"],
            "batch_size": batch_size,
            "model": {**mf.confs["mgnet"]["model"], "device": "cpu", "precision": "fp32", "threshold": -1.0},
        }
        with caplog.at_level(logging.INFO, logger="mgnet_hloc"):
            out[batch_size] = mf.main(conf, pairs, feats, matches=tmp_path / f"b{batch_size}.h5")
    assert "Matched 10 pairs" in caplog.text and "3 pairs per batch" in caplog.text
    differences, kept, undecided = [], 0, 0
    for i, a in enumerate(NAMES):
        for b in NAMES[i + 1 :]:
            (m1, s1), (m3, s3) = (io.read_matches(out[bs], a, b) for bs in (1, 3))
            np.testing.assert_array_equal(m3, m1)  # the same putative (mutual nearest neighbour) matches
            differences.append(np.abs(s3.astype(np.float64) - s1))
            clear = (np.abs(s1 - keep_threshold) > tolerance) & (np.abs(s3 - keep_threshold) > tolerance)
            np.testing.assert_array_equal((s3 > keep_threshold)[clear], (s1 > keep_threshold)[clear])
            kept += int((s1 > keep_threshold).sum())
            undecided += int((~clear).sum())
    differences = np.concatenate(differences)
    assert differences.max() < tolerance and differences.mean() < 1e-5, (differences.max(), differences.mean())
    assert kept > 100  # the default weights keep many of the true matches
    assert undecided < 0.05 * len(differences), (undecided, len(differences))  # few next to the threshold
    with pytest.raises(ValueError, match="batch_size"):
        mf.main({**mf.confs["mgnet"], "batch_size": -2}, pairs, feats, matches=tmp_path / "bad.h5")


def test_all_finite_small_exact_cases():
    x = torch.ones(3, 4)
    assert all_finite(x) and all_finite(torch.zeros(0))
    for bad in (float("nan"), float("inf"), -float("inf")):
        y = x.clone()
        y[1, 2] = bad
        assert not all_finite(y) and not all_finite(y.T)
    y = x.clone()
    y[0, 0], y[2, 3] = float("inf"), -float("inf")  # the sum is NaN
    assert not all_finite(y)
    # finite entries whose sum overflows: decided entry by entry
    assert all_finite(torch.full((4,), 3e38)) and all_finite(torch.full((4,), 6e4, dtype=torch.float16))


def _set_keypoint(path, name, index, value):
    with h5py.File(path, "a") as fd:
        kpts = fd[name]["keypoints"][()]
        kpts[index] = value
        fd[name]["keypoints"][...] = kpts


MGNET_RANDOM = {"output": "m", "model": {**mf.confs["mgnet"]["model"], "weights": None, "device": "cpu"}}


@pytest.mark.parametrize("conf", [mf.confs["NN-mutual"], MGNET_RANDOM], ids=["NN-mutual", "mgnet"])
@pytest.mark.parametrize(
    "value, reason",
    [
        (np.nan, "keypoints0 holds 1 NaN or inf keypoint"),
        (1e30, "keypoints0: 1 keypoint.*far outside the 640x480 image"),
    ],
)
def test_bad_keypoint_skips_its_pairs_only_named_and_counted(tmp_path, caplog, value, reason, conf):
    """Issue 10 case 2: the run goes on (MGNet used to stop at linalg.eigh), the bad pairs
    are named, counted, and not written."""
    feats = _write_features(tmp_path / "f.h5")
    _set_keypoint(feats, "db/c.jpg", 7, value)
    pairs = _pairs(tmp_path / "p.txt", [("db/c.jpg", "db/a.jpg"), ("db/a.jpg", "db/b.jpg"), ("db/c.jpg", "db/b.jpg")])
    with caplog.at_level(logging.INFO, logger="mgnet_hloc"):
        path = mf.main(conf, pairs, feats, matches=tmp_path / "m.h5")
    assert _keys(path) == {"db-a.jpg/db-b.jpg"}
    for pair in ("(db/c.jpg, db/a.jpg)", "(db/c.jpg, db/b.jpg)"):
        assert re.search(re.escape(f"Pair {pair} skipped, nothing written for it: ") + reason, caplog.text)
    assert "Matched 1 pairs" in caplog.text and "2 pair(s) skipped for bad input" in caplog.text
    _set_keypoint(feats, "db/c.jpg", 7, 5.0)  # fixed features: a re-run matches the skipped pairs
    mf.main(conf, pairs, feats, matches=path)
    assert len(_keys(path)) == 3


def test_colliding_pair_keys_are_refused_naming_both(tmp_path):
    """Issue 10 case 8: 'db/a.jpg' and 'db-a.jpg' map to one HLoc key; refused before writing."""
    feats = _write_features(tmp_path / "f.h5")
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg"), ("db-b.jpg", "db/a.jpg")])
    with pytest.raises(
        ValueError,
        match=r"\('db/a.jpg', 'db/b.jpg'\) and \('db-b.jpg', 'db/a.jpg'\) of .*p.txt"
        r" would be stored under the same matches.h5 key 'db-a.jpg/db-b.jpg'",
    ):
        mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists()


def test_singular_intrinsics_are_named_before_matching(tmp_path):
    """Issue 10 case 9: a singular K in the intrinsics mapping is named by image."""
    feats = _write_features(tmp_path / "f.h5")
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")])
    with pytest.raises(ValueError, match="Intrinsics of image 'db/b.jpg' are singular"):
        mf.main(
            mf.confs["NN-mutual"],
            pairs,
            feats,
            matches=tmp_path / "m.h5",
            intrinsics={"db/a.jpg": np.eye(3), "db/b.jpg": np.zeros((3, 3))},
        )
    assert not (tmp_path / "m.h5").exists()


def test_results_before_a_slow_pair_are_on_disk_in_time(tmp_path, monkeypatch):
    """Issue 10 case 9: while a slow pair runs, what came before it is already flushed
    (a kill then loses at most FLUSH_SECONDS of work, not FLUSH_ITEMS pairs)."""
    feats = _write_features(tmp_path / "f.h5")
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg"), ("db/a.jpg", "db/c.jpg"), ("db/b.jpg", "db/c.jpg")])
    seen = []

    class SlowThird(NearestNeighborMatcher):
        def forward(self, data):
            if len(seen) == 2:  # wait (generously) for the flush that FLUSH_SECONDS makes while this pair runs
                deadline, flushed = time.monotonic() + 60, set()
                while flushed != {"db-a.jpg/db-b.jpg", "db-a.jpg/db-c.jpg"} and time.monotonic() < deadline:
                    time.sleep(0.05)
                    parts = sorted((tmp_path / "m.h5.parts").glob("part-*.h5"))
                    flushed = set().union(*(_keys(p) for p in parts))
                seen.append(flushed)
            else:
                seen.append(None)
            return super().forward(data)

    monkeypatch.setattr(matchers, "MATCHERS", {"nearest_neighbor": SlowThird})
    monkeypatch.setattr(mf, "FLUSH_SECONDS", 0.2)
    assert mf.FLUSH_ITEMS > 3
    mf.main(mf.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
    assert seen[2] == {"db-a.jpg/db-b.jpg", "db-a.jpg/db-c.jpg"}
    assert len(_keys(tmp_path / "m.h5")) == 3


def test_mgnet_reads_scales_and_orientations_only_when_its_weights_take_them(tmp_path):
    from mgnet_hloc import load_model, save_checkpoint
    from mgnet_hloc.model import MGNet

    feats = _write_features(tmp_path / "f.h5", n=30)
    pairs = _pairs(tmp_path / "p.txt", [("db/a.jpg", "db/b.jpg")])
    torch.manual_seed(0)
    plain = save_checkpoint(tmp_path / "ratio.pt", load_model(None, device="cpu"))
    cues = save_checkpoint(tmp_path / "cues.pt", MGNet({"side_information": ["ratio", "orientation_difference"]}))
    conf = {"output": "m", "model": {**mf.confs["mgnet"]["model"], "threshold": -1.0, "device": "cpu"}}
    matchers = {w: mf.build_matcher({**conf["model"], "weights": str(w)}) for w in (plain, cues)}
    assert mf.matcher_feature_keys(matchers[plain]) == mf.FeaturePairsDataset.KEYS
    assert mf.matcher_feature_keys(matchers[cues]) == (*mf.FeaturePairsDataset.KEYS, "oris")
    assert mf.matcher_feature_keys(mf.build_matcher(mf.confs["NN-mutual"]["model"])) == mf.FeaturePairsDataset.KEYS
    # a features file without orientations: the weights that take them are refused before any
    # matching, naming the file, the dataset and the images
    with pytest.raises(ValueError, match=r"Feature file .*f.h5 has no 'oris' for 2 image\(s\) \(e.g. 'db/a.jpg'"):
        mf.main({**conf, "model": {**conf["model"], "weights": str(cues)}}, pairs, feats, matches=tmp_path / "c.h5")
    mf.main({**conf, "model": {**conf["model"], "weights": str(plain)}}, pairs, feats, matches=tmp_path / "p.h5")
    # with them (as HLoc's SIFT writes), matched
    with h5py.File(feats, "a") as fd:
        for name in NAMES:
            fd[name].create_dataset("oris", data=np.linspace(-180, 180, 30).astype(np.float16))
    out = mf.main({**conf, "model": {**conf["model"], "weights": str(cues)}}, pairs, feats, matches=tmp_path / "c.h5")
    m, s = io.read_matches(out, "db/a.jpg", "db/b.jpg")
    assert len(m) > 0 and ((s >= 0) & (s <= 1)).all()


def test_size_batches_sorts_pairs_by_size_within_both_limits():
    from mgnet_hloc.matcher import size_batches

    sizes = [5, 1, 300, 3000, 2, 900]
    assert size_batches(sizes, 3) == [[1, 4, 0], [2, 5, 3]]
    assert size_batches(sizes, 3, 2048) == [[1, 4, 0], [2, 5], [3]]  # 3 x 3000 > 2048: alone
    assert size_batches(sizes, 1) == [[1], [4], [0], [2], [5], [3]]
    assert size_batches([], 8, 2048) == []
