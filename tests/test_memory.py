"""Peak memory from features to kept matches is linear in the correspondences: every side
input, the nearest neighbours and the network included (mgnet_hloc.benchmark.peak_memory, in
a fresh process each)."""

import pytest

from mgnet_hloc.benchmark import MEMORY_ENTRIES, peak_memory_in_subprocess

# MB per 1,000 correspondences beyond the process with the model loaded: 4 GB at 100,000 with
# torch's own footprint. An (N, N) fp32 matrix alone is 576 MB at N = 12,000.
MB_PER_1000 = 16


@pytest.mark.slow
@pytest.mark.parametrize("entry", MEMORY_ENTRIES)
def test_peak_memory_is_linear_in_the_correspondences(entry):
    row = peak_memory_in_subprocess(12_000, entry)
    assert row["kept"] > 6_000  # the pair was matched and filtered, not refused
    assert row["peak_mb"] - row["base_mb"] <= MB_PER_1000 * 12, row
