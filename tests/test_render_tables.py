"""Tables in the docs are renderings of committed results files: the committed markdown equals
what the renderer makes of them, and each formatter makes exactly the table it should."""

import json

import pytest

from pipelines import render_tables as rt

PROVENANCE = {
    "cpu": "Some CPU",
    "cores": 2,
    "torch_threads": 2,
    "omp_num_threads": "1",
    "torch": "2.13.0+cpu",
    "cuda_device": None,
    "commit": "0123456789abcdef0123456789abcdef01234567-dirty",
    "weights_sha256": {"default": "ab" * 32},
    "command": ["python", "-m", "mgnet_hloc.evaluation.benchmark", "--sizes", "1000"],
    "date": "2026-12-20T15:00:00",
}


def test_committed_tables_equal_their_rendering():
    stale = rt.differences()
    assert not stale, "Run python -m pipelines.render_tables; these differ from their results files:\n" + "\n".join(
        stale
    )


def test_check_mode_names_a_stale_table_and_rendering_fixes_it(tmp_path, monkeypatch):
    (tmp_path / "docs" / "results").mkdir(parents=True)
    results = {"kind": "training_speed", "config": "configs/x.json", "steps": 3, "precisions": {}}
    results["precisions"] = {"fp32": {"steps_per_s": 0.5, "loss": 0.61234}, "bf16": {"steps_per_s": 1.0, "loss": 0.6}}
    (tmp_path / "docs" / "results" / "t.json").write_text(json.dumps(results))
    doc = tmp_path / "docs" / "x.md"
    doc.write_text("# X\n\n<!-- table: docs/results/t.json -->\n| typed | by hand |\n<!-- end table -->\nafter\n")
    monkeypatch.setattr(rt, "ROOT", tmp_path)
    assert rt.differences() == ["docs/x.md: <!-- table: docs/results/t.json -->"]
    assert rt.main(["--check"]) == 1
    assert rt.main([]) == 0
    assert rt.differences() == [] and rt.main(["--check"]) == 0
    assert doc.read_text() == (
        "# X\n\n<!-- table: docs/results/t.json -->\n"
        "| training, x.json | steps/s | loss |\n|---|---|---|\n| fp32 | 0.50 | 0.6123 |\n| bf16 | 1.00 | 0.6000 |\n\n"
        "*No provenance recorded in the results file.*\n<!-- end table -->\nafter\n"
    )


def test_missing_results_file_renders_a_line_not_an_error(tmp_path):
    assert rt.render("docs/results/validation-x.json", tmp_path) == (
        "*Not measured yet: `docs/results/validation-x.json` is not committed; the command named above writes it.*\n"
    )


def test_provenance_line():
    assert rt.provenance_line({"provenance": PROVENANCE}) == (
        "*Measured 2026-12-20 on Some CPU (2 cores, 1 threads), torch 2.13.0+cpu, commit 0123456789ab-dirty, "
        "weights default abababababab: `python -m mgnet_hloc.evaluation.benchmark --sizes 1000`*"
    )
    line = rt.provenance_line({"provenance": {**PROVENANCE, "load_average": 3.14}})
    assert "(2 cores, 1 threads, load 3.1)" in line


def test_eval_pose_table():
    table = {
        "NN-ratio": {"auc": [0.9081, 0.95, 0.975], "precision": 0.991, "recall": 0.72},
        "MGNet+RANSAC": {"auc": [0.918, 0.959, 0.98], "precision": 0.97, "recall": 0.9},
    }
    results = {
        "conf": {"estimator": "opencv", "ransac_runs": 10},
        "evaluations": [{"name": "fountain-P11", "num_pairs": 40, "table": table}],
    }
    assert rt.format_eval_pose(results, ["methods=MGNet+RANSAC,NN-ratio,AdaLAM", "pr=MGNet+RANSAC"]) == (
        "| scene (pairs), opencv, 10 runs | MGNet+RANSAC | NN-ratio | AdaLAM |\n|---|---|---|---|\n"
        "| fountain-P11 (40) | 0.918/0.959/0.980 (.97, .90) | 0.908/0.950/0.975 | - |"
    )
    assert rt.format_eval_pose(results, []).splitlines()[2] == (
        "| fountain-P11 (40) | 0.908/0.950/0.975 (.99, .72) | 0.918/0.959/0.980 (.97, .90) |"
    )
    results["evaluations"].append({"name": "kitchen", "num_pairs": 8, "table": {"NN-ratio": table["NN-ratio"]}})
    results["mean"] = {"NN-ratio": {"auc": [0.5, 0.6, 0.7], "precision": 0.9, "recall": 0.5}}
    assert rt.format_eval_pose(results, ["mean", "methods=NN-ratio,MGNet+RANSAC", "pr=none"]).splitlines()[3:] == [
        "| kitchen (8) | 0.908/0.950/0.975 | - |",
        "| mean over 2 scenes (48) | 0.500/0.600/0.700 | - |",
    ]


def test_benchmark_tables():
    results = {
        "kind": "benchmark",
        "yardstick_ms": {"float32": 46.94, "bfloat16": 7.8},
        "mgnet": [
            {"N": 1000, "precision": "fp32", "B": 1, "ms_per_pair": 50.0},
            {"N": 1000, "precision": "bfloat16", "B": 8, "ms_per_pair": 25.0},
            {"N": 2048, "precision": "fp32", "B": 1, "ms_per_pair": 100.0},
        ],
        "end_to_end": {
            "scene": "fountain-P11",
            "pairs": 27,
            "matches": 1000,
            "same_as_fp32": {"reduced precision": 0.99934},
            "ms_per_pair": {"NN-mutual": 80.0, "mgnet": 200.0},
        },
    }
    assert rt.format_benchmark(results, []) == (
        "| N | fp32, B = 1 | bfloat16, B = 8 |\n|---|---|---|\n"
        "| 1000 | 50.0 ms (20.0/s) | 25.0 ms (40.0/s) |\n| 2048 | 100.0 ms (10.0/s) | - |"
    )
    assert rt.format_benchmark(results, ["end_to_end"]) == (
        "| match_features, fountain-P11 (27 pairs) | ms/pair | pairs/s |\n|---|---|---|\n"
        "| NN-mutual | 80.0 | 12.5 |\n| mgnet | 200.0 | 5.0 |"
    )
    assert rt.format_benchmark(results, ["yardstick"]) == (
        "| 10-GFLOP matrix product | ms |\n|---|---|\n| float32 | 46.9 |\n| bfloat16 | 7.8 |"
    )
    assert rt.format_benchmark(results, ["agreement"]) == (
        "| fountain-P11, 1000 mutual matches | kept / rejected as fp32 alone |\n|---|---|\n"
        "| reduced precision | 99.93 % |"
    )


def test_benchmark_table_with_nn_mutual_beside_mgnet():
    rows = [
        {"N": 1000, "matcher": "NN-mutual", "precision": "fp32", "B": 1, "ms_per_pair": 5.0},
        {"N": 1000, "matcher": "MGNet", "precision": "fp32", "B": 1, "ms_per_pair": 50.0},
    ]
    assert rt.format_benchmark({"kind": "benchmark", "mgnet": rows}, []).splitlines() == [
        "| N | NN-mutual, N keypoints per image | fp32, B = 1 |",
        "|---|---|---|",
        "| 1000 | 5.0 ms (200.0/s) | 50.0 ms (20.0/s) |",
    ]


def test_profile_tables():
    run = {
        "dtype": "float32",
        "total_ms": 100.0,
        "regions_ms": {"kNN graph": 60.0, "other": 40.0},
        "operators": [{"operator": "aten::topk", "ms": 30.0, "share": 0.3, "calls": 8}],
    }
    stages = {"NN-mutual": {"total_ms": 50.0, "stages_ms": {"nearest neighbours": 50.0}}}
    stages["mgnet"] = {"total_ms": 150.0, "stages_ms": {"kNN graph": 100.0, "nearest neighbours": 50.0}}
    results = {
        "kind": "profile",
        "N": 2048,
        "yardstick_ms": {"float32": 50.0},
        "gflop": 9.63,
        "network": {"fp32": run, "reduced": {**run, "dtype": "bfloat16", "total_ms": 80.0}},
        "match_features": {"scene": "fountain-P11", "pairs": 27, "stages": stages},
    }
    assert rt.format_profile(results, []).splitlines() == [
        "| MGNet, N = 2048, ms (share) | fp32 (float32) | reduced (bfloat16) |",
        "|---|---|---|",
        "| kNN graph | 60.0 (60 %) | 60.0 (75 %) |",
        "| other | 40.0 (40 %) | 40.0 (50 %) |",
        "| **forward** | **100.0** (2.00x) | **80.0** (1.60x) |",
        "",
        "(x: the forward against a 10-GFLOP fp32 matrix product, 50.0 ms; the forward is 9.6 GFLOP)",
    ]
    assert rt.format_profile(results, ["operators", "reduced"]).splitlines()[2] == "| aten::topk | 30.0 | 30 % | 8 |"
    assert rt.format_profile(results, ["stages"]).splitlines()[2:] == [
        "| kNN graph | - | 100.0 |",
        "| nearest neighbours | 50.0 | 50.0 |",
        "| **per pair** | **50.0** | **150.0** |",
    ]


def test_compare_plain_table():
    row = {"device": "cpu", "N": 1000, "fast_ms": 50.0, "plain_ms": 100.0, "fast_peak_mb": 45.2, "plain_peak_mb": 114.0}
    row.update(max_logit_diff=3e-5, max_score_diff=1.1e-3)
    assert rt.format_compare_plain({"kind": "compare_plain", "rows": [row]}, []).splitlines()[2] == (
        "| cpu | 1000 | 50.0 | 100.0 | 2.00x | 45 | 114 | 3.0e-05 / 1.1e-03 |"
    )


def test_compare_scheduler_table():
    results = {
        "label": "local:2",
        "images": 486,
        "pairs": 2086,
        "stages": {"extraction": {"one_process_s": 12.9, "scheduler_s": 6.45, "equal": 486, "items": 486}},
    }
    assert rt.format_compare_scheduler(results, []) == (
        "| stage (486 images, 2086 pairs) | one process s | `local:2` s | speed-up | equal items |\n"
        "|---|---|---|---|---|\n| extraction | 12.9 | 6.5 | 2.00x | 486 of 486 |"
    )


def test_scale_and_aachen_tables_are_their_commands_own_reports():
    from pipelines import evaluation, scale

    stage = {
        "seconds": 2.0,
        "cpu_seconds": 2.0,
        "peak_mib": 100.0,
        "output_bytes": 2**20,
        "items": 10,
        "unit": "images",
    }
    measured = [{"num_db": 10, "keypoints_per_image": 100, "stages": {"extraction": stage}}]
    extrapolated = scale.extrapolate(measured, None, None)
    results = {"measured": measured, "extrapolated": extrapolated, "calibration": None}
    assert rt.format_scale(results, []) == scale.format_report(measured, extrapolated, None).rstrip("\n")
    summary = {"day": evaluation.summarize([(0.1, 1.0), (10.0, 20.0)])}
    assert rt.format_aachen({"accuracy": {"mgnet": summary}}, []) == evaluation.format_table({"mgnet": summary}).rstrip(
        "\n"
    )
    # with the 2D-3D correspondences (pipelines.evaluation.main puts them in each summary)
    counts = evaluation.summarize_correspondences({"q1.jpg": (10, 8), "q2.jpg": (4, 1)}, {})
    with_counts = {"mgnet": {"all": {**evaluation.summarize([(0.1, 1.0)]), "correspondences": counts["all"]}}}
    table = rt.format_aachen({"accuracy": with_counts, "max_error_px": 12.0}, [])
    assert "within 12 px" in table and "| mgnet | 9 / 14 (0.64), 4.5 |" in table


def test_training_table_from_logs(tmp_path):
    run = tmp_path / "training" / "r1"
    run.mkdir(parents=True)
    records = [
        {"kind": "train", "step": 10, "elapsed_s": 36.0},
        {"kind": "validation", "set": "val", "step": 250, "pairs": 155},
        {"kind": "selection", "step": 250, "score": 0.5},
        {"kind": "selection", "step": 500, "score": 0.6},
        {"kind": "train", "step": 3500, "elapsed_s": 1620.0},
    ]
    (run / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (tmp_path / "training" / "runs.json").write_text(json.dumps({"r1": {"init": "x", "what": "y", "status": "z"}}))
    assert rt.format_training(tmp_path / "training", []).splitlines()[2] == (
        "| `r1/` | x | y | - | 3,500 | 0.45 | 0.600 (step 500) | 0.500-0.600 (2) | 155 | z |"
    )


def test_shipped_run_is_read_from_the_default_weights():
    assert rt.shipped_run() == "negatives"


def test_memory_table():
    results = {
        "kind": "memory",
        "memory": [
            {"N": 1000, "entry": "MGNetMatcher", "kept": 900, "base_mb": 250.4, "peak_mb": 260.6, "seconds": 1.25}
        ],
    }
    assert rt.FORMATTERS[rt.kind_of(results)](results, []).splitlines() == [
        "| N | features to kept matches | kept | MB, model loaded | peak MB | s |",
        "|---|---|---|---|---|---|",
        "| 1000 | MGNetMatcher | 900 | 250 | 261 | 1.2 |",
    ]


def _differences(a: float, mean: float | None):
    value = {"difference": a, "ci95": [a - 0.05, a + 0.04]}
    sets = {"fountain-P11": value, "kitchen": {"difference": -0.01, "ci95": [-0.1, 0.08]}}
    mean_value = None if mean is None else {"difference": mean, "ci95": [mean - 0.03, mean + 0.02]}
    return [
        {"method": "MGNet+RANSAC", "baseline": "NN-ratio", "sets": sets, "mean": mean_value},
        {"method": "MGNet+RANSAC", "baseline": "AdaLAM", "sets": sets, "mean": mean_value},
    ]


def test_eval_pose_differences_table():
    evaluations = [{"name": "fountain-P11", "num_pairs": 40}, {"name": "kitchen", "num_pairs": 88}]
    results = {"evaluations": evaluations, "differences": _differences(0.012, 0.001)}
    assert rt.format_eval_pose(results, ["differences"]).splitlines() == [
        "| AUC@5 difference [95 % interval] | MGNet+RANSAC - NN-ratio | MGNet+RANSAC - AdaLAM |",
        "|---|---|---|",
        "| fountain-P11 (40) | +0.012 [-0.038, +0.052] | +0.012 [-0.038, +0.052] |",
        "| kitchen (88) | -0.010 [-0.100, +0.080] | -0.010 [-0.100, +0.080] |",
        "| mean over 2 scenes | +0.001 [-0.029, +0.021] | +0.001 [-0.029, +0.021] |",
    ]
    with pytest.raises(ValueError, match="no AUC differences"):
        rt.format_eval_pose({"evaluations": evaluations}, ["differences"])


def test_eval_pose_means_table_has_a_row_per_results_file(tmp_path):
    def results(conf, auc):
        mean = {"NN-ratio": {"auc": [auc, 0.6, 0.7]}, "AdaLAM": {"auc": [auc + 0.01, 0.6, 0.7]}}
        evaluations = [{"name": "a", "num_pairs": 3}, {"name": "b", "num_pairs": 4}]
        provenance = {"weights_sha256": {"default": "2a255780069d" + "0" * 52}}
        return {"conf": conf, "evaluations": evaluations, "mean": mean, "provenance": provenance}

    (tmp_path / "day.json").write_text(json.dumps(results({"estimator": "opencv"}, 0.5)))
    night = {"estimator": "lo-ransac", "mgnet_intrinsics": "guessed", "night": "phone"}
    (tmp_path / "night.json").write_text(json.dumps(results(night, 0.25)))
    assert rt.render("day.json+night.json methods=AdaLAM,NN-ratio,MGNet", tmp_path).splitlines() == [
        "| setting (pairs): mean AUC@5 over the scenes | AdaLAM | NN-ratio | MGNet |",
        "|---|---|---|---|",
        "| opencv, true K, day (7) | 0.510 | 0.500 | - |",
        "| lo-ransac, inside HLoc, day-night (phone) (7) | 0.260 | 0.250 | - |",
        "",
        "*The means of 2 results files, weights 2a255780069d: each file's table below.*",
    ]
    assert "`missing.json` is not committed" in rt.render("day.json+missing.json", tmp_path)
    for name, mean in (("day.json", 0.02), ("night.json", -0.004)):
        with_differences = {**json.loads((tmp_path / name).read_text()), "differences": _differences(0.0, mean)}
        (tmp_path / name).write_text(json.dumps(with_differences))
    assert rt.render("day.json+night.json differences", tmp_path).splitlines()[:4] == [
        "| setting (pairs): mean AUC@5 difference [95 % interval] | MGNet+RANSAC - NN-ratio | MGNet+RANSAC - AdaLAM |",
        "|---|---|---|",
        "| opencv, true K, day (7) | +0.020 [-0.010, +0.040] | +0.020 [-0.010, +0.040] |",
        "| lo-ransac, inside HLoc, day-night (phone) (7) | -0.004 [-0.034, +0.016] | -0.004 [-0.034, +0.016] |",
    ]
    one_scene = {**json.loads((tmp_path / "night.json").read_text()), "differences": _differences(0.0, None)}
    (tmp_path / "night.json").write_text(json.dumps(one_scene))  # no mean: a file of one scene
    assert rt.render("day.json+night.json differences", tmp_path).splitlines()[3].endswith("(7) | - | - |")
