"""eval_pose on a tiny rendered scene (Strecha format and SuperGlue pairs_with_gt)."""

import json

import cv2
import numpy as np
import pytest
import torch

from mgnet_hloc.model import MGNet

from mgnet_hloc import load_model, save_checkpoint
from mgnet_hloc.evaluation.eval_pose import (
    DEFAULT_METHODS,
    auc_differences,
    format_differences,
    format_table,
    main,
    pairs_from_gt_file,
    pairs_from_strecha,
    summarize,
)
from mgnet_hloc.geometry import epipolar_line_distances, pixel_epipolar_distance
from mgnet_hloc.poses import estimate_pose_ransac, paired_auc_difference, ransac_pose_errors, relative_pose_error

W, H = 480, 360
K = np.array([[420.0, 0, W / 2 - 0.5], [0, 420.0, H / 2 - 0.5], [0, 0, 1]])


def _rotation(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg))[0]


def _render(texture, R, t):
    """Ray-cast a camera (world-to-camera R, t) onto two textured planes: z = 4 and the
    tilted plane through (0.8, 0, 4) with normal (1, 0, -0.7) (nearest hit wins)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ R  # world directions
    center = -R.T @ t
    best = np.full(len(rays), np.inf)
    coords = np.zeros((len(rays), 2))
    for normal, point, offset in (((0, 0, 1.0), (0, 0, 4.0), 0), ((1.0, 0, -0.7), (0.8, 0, 4.0), 1000)):
        normal, point = np.array(normal), np.array(point)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((point - center) @ normal) / (rays @ normal)
        X = center + lam[:, None] * rays
        a = np.cross(normal, [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(normal / np.linalg.norm(normal), a)
        hit = (lam > 0) & (lam < best)
        best[hit] = lam[hit]
        coords[hit] = np.stack([(X - point) @ a, (X - point) @ b], 1)[hit] * 220 + 1200 + np.array([offset, 0])
    maps = coords.reshape(H, W, 2).astype(np.float32)
    return cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)


def _render_scene(root):
    """Three views of two textured planes in Strecha format plus pairs_with_gt.txt."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    texture = np.zeros((2400, 3400), np.float32)
    for scale in (3, 9, 27):
        noise = cv2.resize(rng.random((2400 // scale, 3400 // scale)).astype(np.float32), (3400, 2400))
        texture += noise / 3
    texture = cv2.GaussianBlur(texture, (0, 0), 1.0)
    texture = (255 * (texture - texture.min()) / np.ptp(texture)).astype(np.uint8)
    (root / "images").mkdir()
    (root / "gt_dense_cameras").mkdir()
    poses = [
        (np.eye(3), np.zeros(3)),
        (_rotation([0.2, 1, 0], 12), np.array([-0.6, 0.05, 0.1])),
        (_rotation([0, 1, 0.1], -10), np.array([0.5, -0.1, 0.0])),
    ]
    for k, (R, t) in enumerate(poses):
        cv2.imwrite(str(root / "images" / f"{k:04d}.jpg"), _render(texture, R, t), [cv2.IMWRITE_JPEG_QUALITY, 95])
        center = -R.T @ t  # Strecha: camera-to-world rotation and camera center
        lines = [" ".join(map(str, row)) for row in K] + ["0 0 0"] + [" ".join(map(str, row)) for row in R.T]
        lines += [" ".join(map(str, center)), f"{W} {H}"]
        (root / "gt_dense_cameras" / f"{k:04d}.jpg.camera").write_text("\n".join(lines) + "\n")
    # The same pairs in SuperGlue's pairs_with_gt format.
    rows = []
    for i, j in ((0, 1), (0, 2), (1, 2)):
        R = poses[j][0] @ poses[i][0].T
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, poses[j][1] - R @ poses[i][1]
        rows.append(
            " ".join(
                [f"{i:04d}.jpg", f"{j:04d}.jpg", "0", "0"]
                + [f"{v:.12g}" for v in np.r_[K.ravel(), K.ravel(), T.ravel()]]
            )
        )
    (root / "pairs_with_gt.txt").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return _render_scene(tmp_path_factory.mktemp("scene"))


def test_pairs_parsing_agree(scene):
    strecha = pairs_from_strecha(scene, 60.0)
    superglue = pairs_from_gt_file(scene / "pairs_with_gt.txt")
    assert [(p.name0, p.name1) for p in strecha] == [(p.name0, p.name1) for p in superglue]
    for a, b in zip(strecha, superglue):
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.t, b.t, atol=1e-9)
        np.testing.assert_allclose(a.K0, b.K0, atol=1e-9)
    bad = scene / "bad_pairs.txt"
    bad.write_text("a.jpg b.jpg 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="bad_pairs.txt:1"):
        pairs_from_gt_file(bad)


def test_pixel_epipolar_distance():
    K0 = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    # Pure x-translation: epipolar lines are image rows; a 3 px vertical offset is 3 px
    # from the line in each image: sqrt(3^2 + 3^2).
    d = pixel_epipolar_distance(
        np.array([[10.0, 20], [30, 40]]), np.array([[15.0, 20], [30, 43]]), K0, K0, np.eye(3), np.array([1.0, 0, 0])
    )
    np.testing.assert_allclose(d, [0, np.sqrt(18)], atol=1e-9)
    # The same pairs in normalized coordinates: 0.03 from the line in each image.
    d0, d1 = epipolar_line_distances(
        np.array([[-0.4, -0.3], [-0.2, -0.1]]),
        np.array([[-0.35, -0.3], [-0.2, -0.07]]),
        np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    )
    np.testing.assert_allclose(d0, [0, 0.03], atol=1e-12)
    np.testing.assert_allclose(d1, [0, 0.03], atol=1e-12)


def test_summarize_counts():
    rows = [
        {"gt_inliers": 10, "methods": {"NN-ratio": {"errors": [1.0], "kept": 8, "correct": 6, "time": 0.1}}},
        {"gt_inliers": 30, "methods": {"NN-ratio": {"errors": [float("inf")], "kept": 2, "correct": 1, "time": 0.3}}},
    ]
    table = summarize(rows, ["NN-ratio"])["NN-ratio"]
    assert table["precision"] == pytest.approx(7 / 10) and table["recall"] == pytest.approx(7 / 40)
    assert table["failures"] == 1 and table["time_per_pair_ms"] == pytest.approx(200)
    assert table["auc"][0] == pytest.approx(0.5 * (1 - 0.5 / 5))  # half the pairs at 1 deg
    # several RANSAC runs per pair: each run is one sample of the error
    rows[0]["methods"]["NN-ratio"]["errors"] = [1.0, 3.0]
    table = summarize(rows, ["NN-ratio"])["NN-ratio"]
    # errors 1, 3, inf: recall 1/3 from 1 deg, 2/3 from 3 deg; area (1/6 + 2 * 1/2 + 2 * 2/3) / 5
    assert table["auc"][0] == pytest.approx((1 / 6 + 1 + 4 / 3) / 5)
    assert "NN-ratio" in format_table("x", 2, {"NN-ratio": table})


def test_paired_auc_difference_small_exact_cases():
    inf = float("inf")
    same = [([1.0, 2.0], [1.0, 2.0]), ([inf], [inf])]
    assert paired_auc_difference([same]) == {"difference": 0.0, "ci95": [0.0, 0.0]}
    better_everywhere = [([0.0], [inf])] * 4
    assert paired_auc_difference([better_everywhere]) == {"difference": 1.0, "ci95": [1.0, 1.0]}
    # two pairs, a right on one of them: AUC@5 0.5 against 0; a draw of both pairs again
    # gives a difference of 1 (p0 twice, 1/4), 0.5 (1/2) or 0 (p1 twice, 1/4)
    half = [([0.0], [10.0]), ([10.0], [10.0])]
    result = paired_auc_difference([half])
    assert result == {"difference": 0.5, "ci95": [0.0, 1.0]}
    assert paired_auc_difference([half]) == result  # seeded
    # several scenes: the mean of their differences, each scene resampled on its own
    assert paired_auc_difference([half, better_everywhere]) == {"difference": 0.75, "ci95": [0.5, 1.0]}
    with pytest.raises(ValueError, match="at least one pair"):
        paired_auc_difference([half, []])


def test_auc_differences_pair_each_mgnet_method_with_each_baseline_run_beside_it():
    def evaluation(name, errors):
        pairs = [
            {"methods": {m: {"errors": e} for m, e in zip(("NN-ratio", "MGNet+RANSAC", "NN+GT"), row)}}
            for row in errors
        ]
        return {"name": name, "pairs": pairs}

    one = evaluation("a", [([10.0], [0.0], [0.0])] * 3)
    methods = ["NN-ratio", "MGNet+RANSAC", "NN+GT"]
    differences = auc_differences([one], methods)
    assert differences == [
        {
            "method": "MGNet+RANSAC",
            "baseline": "NN-ratio",
            "sets": {"a": {"difference": 1.0, "ci95": [1.0, 1.0]}},
            "mean": None,
        }
    ]
    two = auc_differences([one, evaluation("b", [([0.0], [0.0], [0.0])] * 2)], methods)
    assert two[0]["sets"]["b"]["difference"] == 0.0 and two[0]["mean"]["difference"] == 0.5
    assert format_differences(two).splitlines()[1] == (
        "MGNet+RANSAC - NN-ratio: a +1.000 [+1.000, +1.000], b +0.000 [+0.000, +0.000], mean +0.500 [+0.500, +0.500]"
    )
    assert auc_differences([one], ["NN-ratio", "NN+GT"]) == []  # no MGNet method: nothing to compare


@pytest.mark.slow
def test_eval_pose_end_to_end(scene, tmp_path, capsys):
    torch.manual_seed(0)
    weights = save_checkpoint(tmp_path / "random.pt", load_model(None, "cpu"), metadata={"note": "random init"})
    evaluations = main(
        tmp_path / "out",
        strecha=[scene],
        pairs_file=scene / "pairs_with_gt.txt",
        image_dir=scene / "images",
        weights=str(weights),
        conf={"num_plots": 1},
    )
    assert [e["num_pairs"] for e in evaluations] == [3, 3]
    for evaluation in evaluations:
        table = evaluation["table"]
        assert list(table) == list(DEFAULT_METHODS)
        # A well-textured, well-posed scene: the baselines get the pose to a few degrees
        # with nearly all kept matches correct.
        assert table["NN-ratio"]["auc"][2] > 0.7 and table["NN-ratio"]["precision"] > 0.9
        assert table["NN-mutual"]["recall"] >= table["NN-ratio"]["recall"]
        for row in table.values():
            assert 0 <= row["precision"] <= 1 and 0 <= row["recall"] <= 1
    out = capsys.readouterr().out
    assert "AUC@5/10/20" in out and "MGNet+RANSAC" in out
    report = json.loads((tmp_path / "out" / "results.json").read_text())
    assert report["weights"] == str(weights) and len(report["evaluations"]) == 2
    assert [(d["method"], d["baseline"]) for d in report["differences"]] == [
        ("MGNet", "NN-ratio"),
        ("MGNet", "AdaLAM"),
        ("MGNet+RANSAC", "NN-ratio"),
        ("MGNet+RANSAC", "AdaLAM"),
    ]
    assert "AUC@5 difference to the baselines" in out
    assert len(list((tmp_path / "out" / "plots").glob("*.png"))) == 2


class _OracleNet(torch.nn.Module):
    """Stands in for MGNet: keeps every match and returns the exact E of its input frame."""

    def __init__(self, E):
        super().__init__()
        self.E, self.dummy = torch.as_tensor(E), torch.nn.Parameter(torch.zeros(1))
        self.conf = {**MGNet.default_conf}

    def forward(self, corr, mask=None):
        ones = torch.ones(corr.shape[:2])
        return {
            "scores": ones,
            "verification": ones,
            "probabilities": ones,
            "epipolar_distance": 0 * ones,
            "essential": self.E[None].to(corr.dtype),
        }


def _posed_features(unrelated: int = 0):
    """R, t and the features of two views of 80 points, plus `unrelated` random keypoints
    in each image; both images have the same descriptors, so every keypoint's mutual
    nearest neighbour is its twin."""
    rng = np.random.default_rng(0)
    R, t = _rotation([0.1, 1, 0], 15), np.array([-1.0, 0.1, 0.2])
    X = np.array([0, 0, 6.0]) + rng.uniform(-2, 2, (80, 3))
    X1 = X @ R.T + t
    kp0, kp1 = (X @ K.T)[:, :2] / X[:, 2:], (X1 @ K.T)[:, :2] / X1[:, 2:]
    if unrelated:
        kp0 = np.concatenate([kp0, rng.uniform([0, 0], [W, H], (unrelated, 2))])
        kp1 = np.concatenate([kp1, rng.uniform([0, 0], [W, H], (unrelated, 2))])
    desc = rng.normal(size=(128, 80 + unrelated)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=0)
    return R, t, [{"keypoints": kp, "descriptors": desc, "image_size": np.array([W, H])} for kp in (kp0, kp1)]


@pytest.mark.parametrize("intrinsics", ["true", "guessed"])
def test_mgnet_pose_uses_the_network_frame(intrinsics):
    from mgnet_hloc.evaluation.eval_pose import PosedPair, confs, evaluate_pair
    from mgnet_hloc.geometry import essential_from_pose, guess_intrinsics

    R, t, feats = _posed_features()
    E = essential_from_pose(R, t)
    if intrinsics == "guessed":
        G = guess_intrinsics(W, H)
        E = G.T @ np.linalg.inv(K).T @ E @ np.linalg.inv(K) @ G  # E of the guessed frame
    pair = PosedPair("a", "b", K, K, R, t)
    conf = {**confs["default"], "mgnet_intrinsics": intrinsics}
    result = evaluate_pair(pair, feats[0], feats[1], ["MGNet", "MGNet+RANSAC"], _OracleNet(E), conf)
    for method in ("MGNet", "MGNet+RANSAC"):
        assert max(result["methods"][method]["errors"]) < 0.1
        assert result["methods"][method]["kept"] == result["methods"][method]["correct"] == 80


def test_ground_truth_filter_keeps_exactly_the_correct_mutual_matches():
    from mgnet_hloc.evaluation.eval_pose import PosedPair, confs, evaluate_pair

    # 80 true mutual matches and 20 of unrelated keypoints
    R, t, feats = _posed_features(unrelated=20)
    kp0, kp1 = (f["keypoints"] for f in feats)
    pair = PosedPair("a", "b", K, K, R, t)
    correct = pixel_epipolar_distance(kp0, kp1, K, K, R, t) < confs["default"]["inlier_threshold_px"]
    assert correct[:80].all() and correct.sum() < 100  # a random keypoint can fall on its epipolar line
    result = evaluate_pair(pair, feats[0], feats[1], ["NN-mutual", "NN-mutual+GT"], None, confs["default"])
    mutual, oracle = result["methods"]["NN-mutual"], result["methods"]["NN-mutual+GT"]
    assert mutual["kept"] == 100 and mutual["correct"] == int(correct.sum())
    assert oracle["kept"] == oracle["correct"] == int(correct.sum())
    assert max(oracle["errors"]) < 0.1


def test_ransac_runs_are_different_samples_of_the_pose_error():
    # OpenCV's RANSAC draws the same samples on every call: the runs must differ by the
    # order of the matches (a noisy problem with 40 % outliers, so samples give other poses)
    rng = np.random.default_rng(0)
    R, t = _rotation([0.1, 1, 0], 10), np.array([1.0, 0.1, 0.05])
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (200, 3))
    x0 = X[:, :2] / X[:, 2:]
    X1 = X @ R.T + t
    x1 = X1[:, :2] / X1[:, 2:] + rng.normal(0, 1.5 / 420, (200, 2))
    x1[:80] = rng.uniform(-0.5, 0.5, (80, 2))
    runs = ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=0)
    assert len(runs) == 6 and len(set(runs)) > 1
    assert runs[0] == relative_pose_error(*estimate_pose_ransac(x0, x1, 1.0 / 420)[:2], R, t)
    assert estimate_pose_ransac(x0, x1, 1.0 / 420)[0].tolist() == estimate_pose_ransac(x0, x1, 1.0 / 420)[0].tolist()
    assert ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=0) == runs
    assert ransac_pose_errors(x0, x1, R, t, 1.0 / 420, runs=6, seed=1) != runs
    assert max(max(e) for e in runs) < 5  # every run still finds the pose


def test_mgnet_gets_the_scale_and_orientation_inputs_its_weights_declare():
    from mgnet_hloc.evaluation.eval_pose import PosedPair, confs, evaluate_pair
    from mgnet_hloc.geometry import essential_from_pose
    from mgnet_hloc.validation import BadInputError

    R, t, feats = _posed_features()
    feats = [
        {**f, "scales": np.full(80, 2.0 + i, np.float16), "oris": np.full(80, 10.0 + 30 * i, np.float16)}
        for i, f in enumerate(feats)
    ]
    inputs = []

    class Recording(_OracleNet):
        def forward(self, corr, mask=None):
            inputs.append(corr)
            return super().forward(corr, mask)

    net = Recording(essential_from_pose(R, t))
    net.conf = {**net.conf, "side_information": ("log_scale_ratio", "orientation_difference")}
    pair = PosedPair("a", "b", K, K, R, t)
    evaluate_pair(pair, feats[0], feats[1], ["MGNet"], net, confs["default"])
    x = inputs[0][0]
    assert x.shape == (80, 7)
    torch.testing.assert_close(x[:, 4], torch.full((80,), float(np.log(3 / 2))))
    a = np.radians(30)
    torch.testing.assert_close(x[:, 5:], torch.tensor([[np.cos(a), np.sin(a)]] * 80, dtype=torch.float32))
    without = {k: v for k, v in feats[1].items() if k != "oris"}
    with pytest.raises(BadInputError, match="'orientation_difference'.*oris0 and oris1"):
        evaluate_pair(pair, feats[0], without, ["MGNet"], net, confs["default"])


def test_matches_that_do_not_move_give_no_pose_and_no_error():
    # OpenCV's five-point solver asserts on such samples (solvePoly); the pair fails, the run goes on
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (10, 2))
    assert estimate_pose_ransac(x, x, 1.0 / 420) is None
    for estimator in ("opencv", "lo-ransac"):
        errors = ransac_pose_errors(x, x, np.eye(3), np.array([1.0, 0, 0]), 1.0 / 420, runs=2, estimator=estimator)
        assert len(errors) == 2


def test_all_neighbours_ceiling_keeps_the_correct_matches_that_are_not_mutual():
    from mgnet_hloc.evaluation.eval_pose import PosedPair, confs, evaluate_pair

    # keypoint 0 of image 0 twice (the copy half a pixel away, the same descriptor): both
    # have image 1's keypoint 0 as nearest neighbour, which is mutual with the first only
    R, t, feats = _posed_features()
    f0 = dict(feats[0])
    f0["keypoints"] = np.concatenate([f0["keypoints"], f0["keypoints"][:1] + 0.5])
    f0["descriptors"] = np.concatenate([f0["descriptors"], f0["descriptors"][:, :1]], 1)
    pair = PosedPair("a", "b", K, K, R, t)
    result = evaluate_pair(pair, f0, feats[1], ["NN-mutual+GT", "NN+GT"], None, confs["default"])
    assert result["methods"]["NN-mutual+GT"]["kept"] == 80
    assert result["methods"]["NN+GT"]["kept"] == result["methods"]["NN+GT"]["correct"] == 81
    assert result["gt_inliers"] == 81


def test_day_night_pairs_render_the_second_image(scene, tmp_path):
    methods = ["NN-mutual", "NN-mutual+GT", "NN+GT"]
    day = main(tmp_path / "out", strecha=[scene], methods=methods, conf={"num_plots": 0})[0]
    evaluation = main(tmp_path / "out", strecha=[scene], methods=methods, conf={"num_plots": 0, "night": "phone"})[0]
    assert evaluation["name"] == f"{scene.name}-night-phone" and evaluation["num_pairs"] == 3
    rendered = list((tmp_path / "out").glob("night-phone-seed0-*"))
    assert len(rendered) == 1
    # the second images only (0001, 0002), at the size of the day images
    assert sorted(p.name for p in rendered[0].iterdir()) == ["0001.jpg", "0002.jpg"]
    assert cv2.imread(str(rendered[0] / "0001.jpg")).shape[:2] == (H, W)
    table = evaluation["table"]
    assert table["NN+GT"]["precision"] == 1.0 and table["NN+GT"]["recall"] == 1.0
    assert table["NN+GT"]["matches_per_pair"] >= table["NN-mutual+GT"]["matches_per_pair"]
    # the noise costs correct matches: fewer ground-truth inliers among the nearest neighbours
    assert sum(p["gt_inliers"] for p in evaluation["pairs"]) < sum(p["gt_inliers"] for p in day["pairs"])


def test_results_name_the_commit_as_the_run_starts(scene, tmp_path, monkeypatch):
    """The provenance is recorded before the first pair: a commit made while a run goes on
    is not the one that it ran."""
    from mgnet_hloc.evaluation import eval_pose
    from mgnet_hloc import provenance

    calls = []
    original = eval_pose.evaluate_set
    monkeypatch.setattr(provenance, "run_record", lambda weights=None: calls.append("record") or {"commit": "start"})
    monkeypatch.setattr(eval_pose, "evaluate_set", lambda *args: calls.append("evaluate") or original(*args))
    main(tmp_path / "out", strecha=[scene], methods=["NN-mutual"], conf={"num_plots": 0})
    assert calls == ["record", "evaluate"]
    assert json.loads((tmp_path / "out" / "results.json").read_text())["provenance"] == {"commit": "start"}
