"""Measuring the filter: relative poses (eval_pose), homographies (eval_homography), time and
memory (benchmark, with profiling).

    python -m mgnet_hloc.evaluation.eval_pose
    python -m mgnet_hloc.evaluation.eval_homography
    python -m mgnet_hloc.evaluation.benchmark

It imports mgnet_hloc's own modules and, where tests/test_code_structure.py's
EVALUATION_USES_TRAINING says why, mgnet_hloc.training (the scenes and night renderings of
the evaluation sets, the training steps that --training times); neither the plugin's core nor
mgnet_hloc.training imports it.
"""
