"""pipelines.scale: the street scene, the stage meter, the fit and the extrapolation."""

import mmap
import time

import numpy as np
import pytest

from pipelines import scale


def test_street_scene_is_deterministic_with_queries_in_aachen_proportion():
    conf = {**scale.confs["default"], "width": 64, "height": 48, "focal": 52.5}
    views, query_idx, night = scale.make_street(40, conf)
    assert len(views) == 40 + 4 and len(query_idx) == 4 and len(night) == 4  # 922 / 4328 / 2 of 40
    again, _, _ = scale.make_street(40, conf)
    assert all(np.array_equal(a.image, b.image) for a, b in zip(views, again))
    centers = [-(v.cam_from_world.rotation.matrix().T @ v.cam_from_world.translation)[0] for v in views]
    assert np.allclose(np.diff(centers), 1 / scale.VIEWS_PER_METRE)  # constant density along the street


def test_fit_exponent_and_extrapolation():
    assert scale.fit_exponent([10, 20, 40], [1.0, 4.0, 16.0]) == pytest.approx(2.0)
    assert scale.fit_exponent([10], [1.0]) is None

    def run(n, seconds):
        stage = {
            "seconds": seconds,
            "cpu_seconds": seconds,
            "peak_mib": 1.0,
            "unit": "images",
            "items": n,
            "output_bytes": 0,
        }
        return {"num_db": n, "keypoints_per_image": 500.0, "stages": {"extraction": stage}}

    out = scale.extrapolate([run(100, 1.0), run(200, 2.0)], None, None)["extraction"]
    assert out["exponent"] == pytest.approx(1.0)
    assert out["v1.0"]["bench"] == pytest.approx(2.0 * (4328 + 922) / 200)
    calibration = {"extraction_s_per_image": 0.1, "keypoints_per_image": 4000.0}
    out = scale.extrapolate([run(100, 0.5), run(200, 2.0)], calibration, 100.0)["extraction"]  # exponent 2
    assert out["v1.0"]["bench"] == pytest.approx(2.0 * ((4328 + 922) / 200) ** 2)
    assert out["v1.0"]["cpu"] == pytest.approx(out["v1.0"]["bench"] * 0.1 / (2.0 / 200))


def test_stage_meter_times_and_peak_memory():
    meter = scale.StageMeter()
    with meter("big"):
        # 64 MiB of pages new to the process: an anonymous mapping, not malloc, which late in a
        # full run may hand out memory already resident (the peak rose by 7 MiB there)
        block = mmap.mmap(-1, 64 * 2**20)
        np.frombuffer(block, np.uint8)[:] = 1
        time.sleep(0.1)
        block.close()
    with meter("small"):
        pass
    assert meter.stages["big"]["seconds"] >= 0.1
    assert meter.stages["big"]["peak_mib"] >= meter.stages["small"]["peak_mib"] + 60


@pytest.mark.slow
def test_benchmark_end_to_end_on_two_tiny_sizes(tmp_path, capsys):
    summary = scale.main(tmp_path, [6, 8], ["NN-mutual"], scale.conf_for(128, 128, 3, 3), calibration=False)
    stages = summary["measured"][-1]["stages"]
    assert set(stages) == {
        "extraction",
        "covisibility",
        "retrieval",
        "matching-db/NN-mutual",
        "triangulation/NN-mutual",
        "matching-query/NN-mutual",
        "localization/NN-mutual",
        "evaluation",
    }
    assert stages["extraction"]["items"] == 8 + 2 * 1
    assert all(s["seconds"] > 0 and s["peak_mib"] > 0 for s in stages.values())
    assert (tmp_path / "scale.png").stat().st_size > 0 and (tmp_path / "scale.md").exists()
    assert summary["extrapolated"]["matching-db/NN-mutual"]["unit"] == "pairs"


def test_report_totals_each_matcher_with_the_shared_stages():
    def stage(seconds, unit):
        return {
            "seconds": seconds,
            "cpu_seconds": seconds,
            "peak_mib": 1.0,
            "unit": unit,
            "items": 100,
            "output_bytes": 0,
        }

    stages = {
        "extraction": stage(60.0, "images"),
        "matching-db/a": stage(120.0, "pairs"),
        "matching-db/b": stage(600.0, "pairs"),
    }
    measured = [{"num_db": 100, "keypoints_per_image": 500.0, "stages": stages}]
    extrapolated = scale.extrapolate(measured, None, None)
    report = scale.format_report(measured, extrapolated, None)
    totals = {
        line.split("|")[1].strip(): line.split("|")[-3].strip() for line in report.splitlines() if "total" in line
    }
    ext, a, b = (extrapolated[k]["v1.0"]["bench"] for k in ("extraction", "matching-db/a", "matching-db/b"))
    assert totals == {"total with a": scale.hours(ext + a), "total with b": scale.hours(ext + b)}
