"""features.h5 / matches.h5 / pairs files in HLoc's layout (read back the way HLoc reads)."""

import os
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from mgnet_hloc import io
from mgnet_hloc import pairs as pairs_file


def _features(n, d=4, seed=0):
    rs = np.random.RandomState(seed)
    return {
        "keypoints": (rs.rand(n, 2) * 1500).astype(np.float32),
        "descriptors": rs.rand(d, n).astype(np.float32),
        "scores": np.zeros(n, np.float32),
        "image_size": np.array([1600, 1200]),
    }


def test_names_to_pair_exact():
    assert io.names_to_pair("db/1045.jpg", "query/night/a.jpg") == "db-1045.jpg/query-night-a.jpg"
    assert io.names_to_pair_old("db/1.jpg", "db/2.jpg") == "db-1.jpg_db-2.jpg"
    assert io.names_to_pair("a.jpg", "b.jpg") == "a.jpg/b.jpg"


def test_features_round_trip_nested_names(tmp_path):
    path = tmp_path / "feats.h5"
    feats = {"db/1045.jpg": _features(5), "query/night/x.jpg": _features(3, seed=1)}
    io.write_features(path, feats)
    with h5py.File(path, "r") as fd:  # HLoc's reader: fd[name][key]
        grp = fd["db"]["1045.jpg"]
        assert grp["descriptors"].dtype == np.float16 and grp["scores"].dtype == np.float16
        assert grp["keypoints"].dtype == np.float32  # full precision: float16 is 1 px coarse here
        assert grp["keypoints"].attrs["uncertainty"] == 1.0
        np.testing.assert_array_equal(fd["query/night/x.jpg"]["image_size"][()], [1600, 1200])
    assert io.list_h5_names(path) == ["db/1045.jpg", "query/night/x.jpg"]
    back = io.read_features(path, "db/1045.jpg")
    np.testing.assert_array_equal(back["keypoints"], feats["db/1045.jpg"]["keypoints"])
    np.testing.assert_allclose(back["descriptors"], feats["db/1045.jpg"]["descriptors"], atol=1e-3)
    assert not (tmp_path / "feats.h5.parts").exists()


def test_matches_round_trip_int16_float16_and_reversed(tmp_path):
    path = tmp_path / "matches.h5"
    matches0 = np.array([2, -1, 0, 30000])
    scores0 = np.array([0.9, 0.0, 0.25, 0.5])
    io.write_matches(path, {("db/1.jpg", "query/day/2.jpg"): (matches0, scores0)})
    with h5py.File(path, "r") as fd:
        grp = fd["db-1.jpg"]["query-day-2.jpg"]  # nested groups from "/"
        assert grp["matches0"].dtype == np.int16
        assert grp["matching_scores0"].dtype == np.float16
        np.testing.assert_array_equal(grp["matches0"][()], matches0)
    m, s = io.read_matches(path, "db/1.jpg", "query/day/2.jpg")
    np.testing.assert_array_equal(m, [[0, 2], [2, 0], [3, 30000]])
    np.testing.assert_allclose(s, [0.9, 0.25, 0.5], atol=1e-3)
    m_rev, s_rev = io.read_matches(path, "query/day/2.jpg", "db/1.jpg")
    np.testing.assert_array_equal(m_rev, [[2, 0], [0, 2], [30000, 3]])
    np.testing.assert_array_equal(s_rev, s)


def test_old_style_pair_keys_are_read(tmp_path):
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as fd:
        grp = fd.create_group(io.names_to_pair_old("a/x.jpg", "b.jpg"))
        grp.create_dataset("matches0", data=np.array([-1, 1], np.int16))
        grp.create_dataset("matching_scores0", data=np.array([0, 0.5], np.float16))
    np.testing.assert_array_equal(io.read_matches(path, "a/x.jpg", "b.jpg")[0], [[1, 1]])
    np.testing.assert_array_equal(io.read_matches(path, "b.jpg", "a/x.jpg")[0], [[1, 1]])
    with h5py.File(path, "r") as fd:
        assert io.find_pair(fd, "b.jpg", "a/x.jpg") == ("a-x.jpg_b.jpg", True)


def test_index_beyond_int16_is_an_error_naming_the_pair(tmp_path):
    with pytest.raises(ValueError, match="a.jpg/b.jpg.*int16"):
        io.write_matches(tmp_path / "m.h5", {("a.jpg", "b.jpg"): (np.array([40000]), np.array([1.0]))})


def test_missing_items_and_truncated_file_are_named(tmp_path):
    path = tmp_path / "feats.h5"
    io.write_features(path, {"db/1.jpg": _features(4)})
    with pytest.raises(KeyError, match=r"'db/2.jpg'.*feats.h5"):
        io.read_features(path, "db/2.jpg")
    with pytest.raises(FileNotFoundError, match="nothere.h5"):
        io.read_features(tmp_path / "nothere.h5", "db/1.jpg")
    io.write_matches(tmp_path / "m.h5", {("a", "b"): (np.array([0]), np.array([1.0]))})
    with pytest.raises(KeyError, match=r"\('a', 'c'\).*m.h5"):
        io.read_matches(tmp_path / "m.h5", "a", "c")
    data = path.read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(OSError, match="truncated.h5.*truncated or corrupted"):
        io.read_features(truncated, "db/1.jpg")


def test_inconsistent_features_are_named(tmp_path):
    path = tmp_path / "feats.h5"
    bad = _features(4)
    bad["descriptors"] = bad["descriptors"][:, :3]
    io.write_features(path, {"q/bad.jpg": bad})
    with pytest.raises(ValueError, match="descriptors of image .q/bad.jpg. in .*feats.h5"):
        io.read_features(path, "q/bad.jpg")


def test_parse_pairs_and_unique_pairs(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("a b\n\n# comment\nb a\na c\na b\n")
    pairs = pairs_file.parse_pairs(path)
    assert pairs == [("a", "b"), ("b", "a"), ("a", "c"), ("a", "b")]
    assert pairs_file.unique_pairs(pairs) == [("a", "b"), ("a", "c")]
    path.write_text("a b\nonly_one\n")
    with pytest.raises(ValueError, match="pairs.txt:2"):
        pairs_file.parse_pairs(path)


def test_killed_writer_loses_nothing_flushed(tmp_path):
    """A process killed (SIGKILL) mid-run leaves the main file readable; the parts it
    flushed are merged by the next writer and the item being written is absent."""
    path = tmp_path / "m.h5"
    io.write_matches(path, {("x", "y"): (np.array([0]), np.array([1.0]))})
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        from mgnet_hloc import io
        out = io.H5Appender({str(path)!r}, flush_items=2)
        for i in range(5):
            out.add(io.names_to_pair("q", f"r{{i}}"), io.matches_for_writing([i], [0.5]))
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script])
    assert proc.returncode == -9
    assert len(list((tmp_path / "m.h5.parts").glob("part-*.h5"))) == 2
    with h5py.File(path, "r") as fd:  # untouched and readable
        assert list(fd.keys()) == ["x"]
    with io.H5Appender(path) as out:  # merges the parts
        assert out.keys() == {"x/y", "q/r0", "q/r1", "q/r2", "q/r3"}
    assert not (tmp_path / "m.h5.parts").exists()
    np.testing.assert_array_equal(io.read_matches(path, "r3", "q")[0], [[3, 0]])
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    assert os.path.getsize(path) > 0


def test_two_processes_writing_one_file_lose_nothing(tmp_path):
    """Issue 10 case 4: two writers of one file, merging often, keep every item of both."""
    target, start = tmp_path / "feats.h5", tmp_path / "start"
    script = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        import numpy as np
        from mgnet_hloc import io
        who = sys.argv[1]
        Path({str(tmp_path)!r}, "ready-" + who).touch()
        while not Path({str(start)!r}).exists():
            time.sleep(0.01)
        with io.H5Appender(Path({str(target)!r}), flush_items=2) as out:
            for i in range(40):
                out.add(f"{{who}}/{{i}}", {{"keypoints": np.full((3, 2), i, np.float32)}})
                if i % 4 == 3:
                    out.commit()
    """)
    procs = [
        subprocess.Popen([sys.executable, "-c", script, who], stderr=subprocess.PIPE, text=True) for who in ("a", "b")
    ]
    deadline = time.monotonic() + 120  # both imported and waiting, however long imports take
    while not all((tmp_path / f"ready-{who}").exists() for who in "ab") and time.monotonic() < deadline:
        time.sleep(0.01)
    start.touch()
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errors
    with h5py.File(target, "r") as fd:
        keys = set(io._item_keys(fd))
        assert keys == {f"{who}/{i}" for who in "ab" for i in range(40)}
        assert (fd["b/39/keypoints"][()] == 39).all()
    assert not (tmp_path / "feats.h5.parts").exists()


def test_h5_corrupted_in_the_middle_is_named(tmp_path):
    """Issue 10 case 6: h5py's 'Object visitation failed' becomes an error naming the file."""
    path = tmp_path / "feats.h5"
    io.write_features(path, {f"db/{i}.jpg": _features(50, seed=i) for i in range(20)})
    data = bytearray(path.read_bytes())
    for frac in (0.5, 0.9):
        middle = int(len(data) * frac)
        corrupted = tmp_path / f"corrupted{frac}.h5"
        corrupted.write_bytes(data[:middle] + b"\xff" * 512 + data[middle + 512 :])
        with pytest.raises(ValueError, match=f"from HDF5 file {corrupted}.*truncated or corrupted"):
            io.list_h5_names(corrupted)
        with pytest.raises(ValueError, match=f"{corrupted}"):
            for i in range(20):
                io.read_features(corrupted, f"db/{i}.jpg")
