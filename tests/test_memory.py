"""Peak memory from features to kept matches is linear in the correspondences: every side
input, the nearest neighbours and the network included (mgnet_hloc.evaluation.benchmark.peak_memory, in
a fresh process each)."""

import subprocess
import sys

import pytest

from mgnet_hloc.evaluation.benchmark import MEMORY_ENTRIES, peak_memory_in_subprocess

# MB per 1,000 correspondences beyond the process with the model loaded: 4 GB at 100,000 with
# torch's own footprint. An (N, N) fp32 matrix alone is 576 MB at N = 12,000.
MB_PER_1000 = 16


@pytest.mark.slow
@pytest.mark.parametrize("entry", MEMORY_ENTRIES)
def test_peak_memory_is_linear_in_the_correspondences(entry):
    row = peak_memory_in_subprocess(12_000, entry)
    assert row["kept"] > 6_000  # the pair was matched and filtered, not refused
    assert row["peak_mb"] - row["base_mb"] <= MB_PER_1000 * 12, row


@pytest.mark.slow
def test_nearest_neighbors_hold_no_memory_per_block():
    """The blockwise mutual nearest neighbours of 24,000 x 24,000 descriptors (about 700 blocks
    of rows) add a few MB to the peak, not a small result per block held while the blocks'
    temporaries come and go (that fragmented the heap: about 150 MB here, GBs at 100,000)."""
    code = (
        "import resource, torch; from mgnet_hloc import model; from mgnet_hloc.nearest_neighbor import "
        "nearest_neighbor_matches0 as nn; g = torch.Generator().manual_seed(0); "
        "a, b = (torch.nn.functional.normalize(torch.randn(16, 24_000, generator=g), dim=0) for _ in (0, 1)); "
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; nn(a, b, None, True); "
        "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024)"
    )
    grown_mb = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert grown_mb < 40, grown_mb
