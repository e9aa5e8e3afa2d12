"""Importing the library changes no process-wide setting; a command run from the command line
picks torch's CPU threads from the cores that other processes leave free (issue 42, 43)."""

import importlib.util
import os
import subprocess
import sys

import pytest

from mgnet_hloc import cli

# What HLoc's "mgnet" (where HLoc is installed), filter_matches and colmap_db import.
HLOC_MATCHER = "import mgnet_hloc.hloc_matcher; " if importlib.util.find_spec("hloc") else ""
CORE = HLOC_MATCHER + "import mgnet_hloc.colmap_db; from mgnet_hloc import filter_matches"


def _run(code: str, env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout


def test_importing_the_core_sets_no_threads_and_no_allocator():
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    before = _run("import torch; print(torch.get_num_threads())", env)
    after = _run(f"import torch; {CORE}; print(torch.get_num_threads())", env)
    assert after == before
    files = _run(
        f"import sys; {CORE}; print(*sorted(getattr(m, '__file__', '') or '' for n, m in sys.modules.items() "
        "if n.startswith('mgnet_hloc')))",
        env,
    ).split()
    assert len(files) > 10
    for path in files:  # torch.set_num_threads only in cli's command-line runs; no mallopt
        text = open(path).read()
        assert "mallopt" not in text, path
        assert "set_num_threads" not in text or path.endswith("cli.py"), path


@pytest.mark.parametrize("busy, cpus, threads", [(0.2, 2, 2), (0.9, 2, 1), (1.6, 2, 1), (7.0, 2, 1), (3.4, 16, 13)])
def test_command_line_threads_leave_the_busy_cores_to_their_jobs(monkeypatch, busy, cpus, threads):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(cli, "busy_cpus", lambda: busy)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)))
    assert cli.command_line_threads() == threads


def test_busy_cpus_is_the_share_of_cpu_time_not_idle(monkeypatch):
    # user nice system idle iowait irq softirq steal: 60 of 100 ticks busy (iowait is idle)
    snapshots = iter([[100, 0, 0, 100, 0, 0, 0, 0], [150, 0, 10, 130, 10, 0, 0, 0]])
    monkeypatch.setattr(cli, "_cpu_times", lambda: next(snapshots))
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert cli.busy_cpus(0) == pytest.approx(4 * 60 / 100)


def test_busy_cpus_without_proc_stat_is_the_load_average(monkeypatch):
    def missing():
        raise FileNotFoundError("/proc/stat")

    monkeypatch.setattr(cli, "_cpu_times", missing)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.5, 1.0, 0.5))
    assert cli.busy_cpus(0) == 1.5


def test_the_users_omp_num_threads_wins(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert cli.command_line_threads() is None


def test_only_a_command_line_run_sets_the_threads(monkeypatch):
    """cli(argv) (a test, a script) leaves the process as it is; cli() from `python -m`
    sets OMP_NUM_THREADS before torch is imported (torch.set_num_threads after)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    code = (
        "import os, sys; from mgnet_hloc.cli import entry_point\n"
        "run = entry_point(lambda argv: None)\n"
        "run([]); print(os.environ.get('OMP_NUM_THREADS'))\n"
        "sys.argv = ['x']; run(); print(os.environ.get('OMP_NUM_THREADS'))"
    )
    lines = _run(code, env).split()
    assert lines[0] == "None" and int(lines[1]) >= 1
