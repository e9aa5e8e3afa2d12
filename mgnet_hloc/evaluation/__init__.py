"""Measuring the filter: relative poses (eval_pose), homographies (eval_homography), time and
memory (benchmark, profiling).

    python -m mgnet_hloc.evaluation.eval_pose
    python -m mgnet_hloc.evaluation.eval_homography
    python -m mgnet_hloc.evaluation.benchmark

It imports the core and mgnet_hloc.training (the scenes and day-night renderings of the
evaluation sets, the training step that --training times); neither imports it
(tests/test_code_structure.py).
"""
