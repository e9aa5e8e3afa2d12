"""OANet-layout HDF5: write / read round trip, the community dumps' exact layout, resume."""

import h5py
import numpy as np
import pytest
import torch

from mgnet_hloc.training.data import collate_pairs
from mgnet_hloc.training.data.oanet import OANetDataset, OANetWriter
from mgnet_hloc.training.data.synthetic import pair_rng, sample_pair
from mgnet_hloc.geometry import skew


def _write_pairs(path, items):
    with OANetWriter(path) as writer:
        for i, item in enumerate(items):
            n = len(item["correspondences"])
            writer.write(
                f"pair{i}",
                item["correspondences"],
                item["epipolar_distance"],
                item["R"],
                3.0 * item["t"],
                item["K0"],
                item["K1"],
                ratios=np.linspace(0.1, 1, n),
                mutuals=np.arange(n) % 2,
                size0=item["image_size0"],
                size1=item["image_size1"],
                scales=np.stack([np.arange(n), 2 * np.arange(n)], 1) + 1.0,
                oris=np.stack([np.arange(n), -np.arange(n)], 1),
            )


def test_round_trip(tmp_path):
    items = [sample_pair(pair_rng(0, i), 40 + i) for i in range(3)]
    _write_pairs(tmp_path / "d.h5", items)
    ds = OANetDataset(tmp_path / "d.h5")
    assert len(ds) == 3
    for i, item in enumerate(items):
        got = ds[i]
        assert got["name"] == f"pair{i}"
        np.testing.assert_array_equal(got["correspondences"], item["correspondences"])
        np.testing.assert_array_equal(got["epipolar_distance"], item["epipolar_distance"])
        np.testing.assert_allclose(got["R"], item["R"], atol=1e-7)
        np.testing.assert_allclose(got["t"], item["t"], atol=1e-6)  # stored unit-norm
        np.testing.assert_allclose(got["E"], item["E"], atol=1e-5)
        np.testing.assert_allclose(got["K0"], item["K0"], rtol=1e-6)
        np.testing.assert_allclose(got["K1"], item["K1"], rtol=1e-6)
    np.testing.assert_array_equal(ds[0]["scales"], np.stack([np.arange(40), 2 * np.arange(40)], 1) + 1.0)
    mutual = OANetDataset(tmp_path / "d.h5", {"mutual_only": True})[0]
    np.testing.assert_array_equal(mutual["correspondences"], items[0]["correspondences"][1::2])
    # scales and orientations follow the kept correspondences
    np.testing.assert_array_equal(mutual["oris"], np.stack([np.arange(40), -np.arange(40)], 1)[1::2])
    ratio = OANetDataset(tmp_path / "d.h5", {"ratio_threshold": 0.5})[1]
    assert len(ratio["correspondences"]) == int((np.linspace(0.1, 1, 41) < 0.5).sum())
    # Re-normalized with the guessed pinhole (image sizes stored by the writer).
    from mgnet_hloc.training.data import with_guessed_intrinsics

    guessed = OANetDataset(tmp_path / "d.h5", {"guessed_intrinsics_probability": 1.0})[1]
    expected = with_guessed_intrinsics(items[1], items[1]["image_size0"], items[1]["image_size1"])
    assert guessed["intrinsics"] == "guessed"
    torch.manual_seed(0)
    mixed = OANetDataset(tmp_path / "d.h5", {"guessed_intrinsics_probability": 0.5})
    kinds = [mixed[i % 3]["intrinsics"] for i in range(40)]
    assert 5 < kinds.count("guessed") < 35
    np.testing.assert_allclose(guessed["correspondences"], expected["correspondences"], atol=1e-6)
    np.testing.assert_allclose(guessed["K1"], expected["K1"], rtol=1e-6)
    np.testing.assert_array_equal(guessed["epipolar_distance"], items[1]["epipolar_distance"])
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)  # ds's handle is open
    assert [item["name"] for item in loader] == ["pair0", "pair1", "pair2"]
    batch = collate_pairs([ds[0], ds[1]], 32)
    assert batch["correspondences"].shape == (2, 32, 4) and batch["K0"].shape == (2, 3, 3)
    assert batch["scales"].shape == batch["oris"].shape == (2, 32, 2) and batch["ratio"].shape == (2, 32)
    with pytest.raises(ValueError, match="1 correspondences but 2 scales rows"):
        OANetWriter(tmp_path / "e.h5").write(
            "p", np.zeros((1, 4)), [0.0], np.eye(3), [1, 0, 0], np.eye(3), np.eye(3), scales=np.ones((2, 2))
        )


def test_reads_oanet_dump_layout(tmp_path):
    """A file exactly as OANet's dump_match/yfcc.py collect() writes it (no names group)."""
    rng = np.random.default_rng(0)
    R = np.eye(3)
    t = np.array([[1.0], [0.0], [0.0]])
    x0 = rng.uniform(-0.5, 0.5, (5, 2))
    x1 = x0 + np.array([0.1, 0.0])  # pure x-translation: epipolar lines are horizontal
    x1[4, 1] += 0.05  # off its line by 0.05 in both images: squared symmetric distance 2 * 0.05^2
    xs = np.concatenate([x0, x1], 1).reshape(1, 5, 4)
    ys = ((x1[:, 1] - x0[:, 1]) ** 2 * 2).reshape(5, 1)
    with h5py.File(tmp_path / "yfcc-sift-2000-train.hdf5", "w") as f:
        values = {
            "xs": xs,
            "ys": ys,
            "Rs": R,
            "ts": t,
            "ratios": np.full(5, 0.7),
            "mutuals": np.ones(5),
            "cx1s": np.array([319.5]),
            "cy1s": np.array([239.5]),
            "cx2s": np.array([319.5]),
            "cy2s": np.array([239.5]),
            "f1s": np.array([[500.0, 510.0]]),
            "f2s": np.array([[600.0, 600.0]]),
        }
        for group, value in values.items():
            f.create_group(group).create_dataset("0", value.shape, dtype=np.float32)[:] = value.astype(np.float32)
    item = OANetDataset(tmp_path / "yfcc-sift-2000-train.hdf5")[0]
    assert item["correspondences"].shape == (5, 4) and item["epipolar_distance"].shape == (5,)
    np.testing.assert_allclose(item["epipolar_distance"], [0, 0, 0, 0, 0.005], atol=1e-7)
    np.testing.assert_allclose(item["E"], skew(np.array([1.0, 0, 0])), atol=1e-7)
    np.testing.assert_allclose(item["K0"], [[500, 0, 319.5], [0, 510, 239.5], [0, 0, 1]])
    assert item["name"] == "yfcc-sift-2000-train/0"
    # No stored sizes: guessed intrinsics from the image size 2 c + 1 = 640 x 480.
    guessed = OANetDataset(tmp_path / "yfcc-sift-2000-train.hdf5", {"guessed_intrinsics_probability": 1.0})[0]
    np.testing.assert_allclose(guessed["K0"], [[768, 0, 319.5], [0, 768, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(guessed["correspondences"][:, 0], xs[0, :, 0] * 500 / 768, atol=1e-6)
    # Our distance convention is the dump's: recomputing from geometry gives ys back.
    from mgnet_hloc.geometry import symmetric_epipolar_distance_np

    d = symmetric_epipolar_distance_np(item["correspondences"][:, :2], item["correspondences"][:, 2:], item["E"])
    np.testing.assert_allclose(d, item["epipolar_distance"], atol=1e-7)


def test_killed_build_keeps_file_and_resumes(tmp_path):
    items = [sample_pair(pair_rng(1, i), 20) for i in range(3)]
    path = tmp_path / "d.h5"
    _write_pairs(path, items[:2])
    writer = OANetWriter(path, flush_items=10)
    assert writer.length == 2 and writer.names == {"pair0", "pair1"}
    with pytest.raises(ValueError, match="pair0"):
        writer.write(
            "pair0",
            items[0]["correspondences"],
            items[0]["epipolar_distance"],
            np.eye(3),
            np.ones(3),
            np.eye(3),
            np.eye(3),
        )
    writer.write(
        "pair2", items[2]["correspondences"], items[2]["epipolar_distance"], np.eye(3), np.ones(3), np.eye(3), np.eye(3)
    )
    del writer  # killed before committing: the file still holds the two first pairs, intact
    assert len(OANetDataset(path)) == 2
    with OANetWriter(path, flush_items=1) as writer:
        assert "pair2" not in writer.names
        writer.write(
            "pair2",
            items[2]["correspondences"],
            items[2]["epipolar_distance"],
            np.eye(3),
            np.ones(3),
            np.eye(3),
            np.eye(3),
        )
        assert len(OANetDataset(path)) == 3  # committed at once with flush_items=1
    ds = OANetDataset(path)
    assert ds[2]["name"] == "pair2"
    np.testing.assert_array_equal(ds[2]["correspondences"], items[2]["correspondences"])
    assert not list(tmp_path.glob("*.tmp"))


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.h5"):
        OANetDataset(tmp_path / "nothing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.create_group("xs")
    with pytest.raises(ValueError, match="other.h5.*ys"):
        OANetDataset(tmp_path / "other.h5")
    with OANetWriter(tmp_path / "w.h5") as writer:
        with pytest.raises(ValueError, match="'p'.*3 epipolar"):
            writer.write("p", np.zeros((4, 4)), np.zeros(3), np.eye(3), np.ones(3), np.eye(3), np.eye(3))


def test_side_keys_are_those_every_pair_holds(tmp_path):
    items = [sample_pair(pair_rng(2, i), 10) for i in range(2)]
    path = tmp_path / "d.h5"
    with OANetWriter(path) as writer:  # a pair of an older build: no scales, orientations
        item = items[0]
        writer.write(
            "old", item["correspondences"], item["epipolar_distance"], item["R"], item["t"], item["K0"], item["K1"]
        )
    assert OANetDataset(path).side_keys == {"ratio", "mutual"}
    with OANetWriter(path) as writer:
        item = items[1]
        args = (item["correspondences"], item["epipolar_distance"], item["R"], item["t"], item["K0"], item["K1"])
        writer.write("new", *args, scales=np.ones((10, 2)), oris=np.zeros((10, 2)))
    dataset = OANetDataset(path)
    assert dataset.side_keys == {"ratio", "mutual"}  # not every pair has them
    assert "scales" not in dataset[0] and dataset[1]["scales"].shape == (10, 2)
