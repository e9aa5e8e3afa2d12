"""eval_homography (issue 33) on a synthetic planar sequence: an image warped with known
homographies, in Oxford's and HPatches' layouts."""

import json

import cv2
import numpy as np
import pytest

from mgnet_hloc.evaluation import eval_homography as eh
from pipelines import render_tables

W, H = 320, 240
HOMOGRAPHIES = [
    np.array([[1.05, 0.08, -6.0], [-0.06, 1.02, 4.0], [1e-4, 5e-5, 1.0]]),
    np.array([[0.9, -0.15, 30.0], [0.12, 0.92, -5.0], [-2e-4, 1e-4, 1.0]]),
]


def _texture(seed=0):
    rs = np.random.RandomState(seed)
    image = cv2.GaussianBlur(rs.rand(H, W).astype(np.float32), (0, 0), 1.5)
    image = (image - image.min()) / (image.max() - image.min())
    return (image * 255).astype(np.uint8)


def _sequence(folder, layout="oxford"):
    """Image 1 and its warps by HOMOGRAPHIES (x_k = H x_1, pixel centers at integers)."""
    folder.mkdir(parents=True)
    image = _texture()
    for k, Hk in enumerate([np.eye(3), *HOMOGRAPHIES], 1):
        warped = cv2.warpPerspective(image, Hk, (W, H), flags=cv2.INTER_LINEAR)
        if layout != "oxford":  # HPatches' colour .ppm
            warped = cv2.cvtColor(warped, cv2.COLOR_GRAY2BGR)
        cv2.imwrite(str(folder / (f"img{k}.png" if layout == "oxford" else f"{k}.ppm")), warped)
        if k > 1:
            np.savetxt(folder / (f"H1to{k}p" if layout == "oxford" else f"H_1_{k}"), Hk)
    return folder


def test_dlt_recovers_an_exact_homography():
    rs = np.random.RandomState(0)
    x0 = rs.rand(30, 2) * [W, H]
    x1 = eh.apply_homography(HOMOGRAPHIES[1], x0)
    Hest = eh.dlt_homography(x0, x1)
    assert np.allclose(Hest / Hest[2, 2], HOMOGRAPHIES[1], atol=1e-9)
    assert eh.corner_error(Hest, HOMOGRAPHIES[1], (W, H)) < 1e-6
    assert eh.dlt_homography(x0[:3], x1[:3]) is None and eh.corner_error(None, HOMOGRAPHIES[1], (W, H)) == np.inf


def test_both_layouts_are_read(tmp_path):
    oxford = eh.read_sequence(_sequence(tmp_path / "ox"))
    hpatches = eh.read_sequence(_sequence(tmp_path / "hp", "hpatches"))
    for pairs in (oxford, hpatches):
        assert [p[1].stem[-1] for p in pairs] == ["2", "3"]
        assert np.allclose(pairs[1][2], HOMOGRAPHIES[1])
    assert set(eh.find_sequences([tmp_path])) == {"ox", "hp"}
    with pytest.raises(ValueError, match="no sequence"):
        eh.find_sequences([_empty(tmp_path)])


def _empty(tmp_path):
    (tmp_path / "empty").mkdir()
    return tmp_path / "empty"


def test_cli_recovers_the_homographies_and_writes_the_results(tmp_path):
    folder = _sequence(tmp_path / "synthetic")
    results_path = tmp_path / "docs" / "homography-test.json"
    status = eh.cli(
        [
            "--sequences",
            str(folder),
            "--export_dir",
            str(tmp_path / "out"),
            "--output",
            str(results_path),
            "--matchers",
            "NN-ratio",
            "AdaLAM",
            "mgnet",
            "NN-mutual+GT",
            "--estimators",
            "dlt",
            "ransac",
        ]
    )
    assert status == 0
    report = json.loads(results_path.read_text())
    assert report["kind"] == "eval_homography" and "provenance" in report
    pairs = report["evaluations"][0]["pairs"]
    assert len(pairs) == 2
    for pair in pairs:
        assert pair["methods"]["NN-mutual+GT"]["corner_error"]["dlt"] < 0.5
        assert pair["methods"]["NN-ratio"]["corner_error"]["ransac"] < 0.5
    table = report["all"]["table"]
    assert table["NN-mutual+GT"]["dlt"]["below"][0] == 1.0 and table["NN-mutual+GT"]["precision"] == 1.0
    assert table["MGNet"]["matches_per_pair"] > 0
    assert (tmp_path / "out" / "cumulative_error.png").is_file() and results_path.with_suffix(".png").is_file()
    assert "NN-mutual+GT" in (tmp_path / "out" / "results.md").read_text()
    rendered = render_tables.FORMATTERS["eval_homography"](report, ["set=all", "estimators=dlt"])
    assert rendered.splitlines()[0].startswith("| all (2 pairs)") and "NN-mutual+GT" in rendered


def test_unknown_method_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="Unknown methods"):
        eh.main([_sequence(tmp_path / "s")], tmp_path / "out", methods=["SuperGlue"])
