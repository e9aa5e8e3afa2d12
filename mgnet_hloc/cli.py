"""What every command-line entry point shares.

Each entry module has `parser() -> argparse.ArgumentParser` (made with `make_parser`: usage as
`python -m <module>`, every option's default in its help) and `cli(argv=None) -> int`,
decorated with `entry_point`, that parses argv and calls the module's Python `main`; its
`__main__` block is `sys.exit(cli())`. A user error (bad input, a missing or unreadable file,
an unknown conf) ends the command with one line `error: ...` on stderr and exit status 1;
set MGNET_HLOC_TRACEBACK=1 to see the traceback instead. Run from the command line (argv None),
it also sets torch's CPU threads (`command_line_threads`); importing the library or calling
`cli(argv)` sets nothing process-wide.

One vocabulary (tests/test_cli_vocabulary.py): an option name means the same thing in every
command; matchers are named as HLoc's confs (`--matchers mgnet NN-ratio ...`), MGNet's
precision is `--precision`, and `--device` is DEVICE_HELP's, CUDA when available.
"""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
import threading
import time
from typing import Callable

TRACEBACK_VARIABLE = "MGNET_HLOC_TRACEBACK"
DEVICE_HELP = "MGNet's device (default: CUDA when available)"  # every command's --device
# What a user's input or files can cause; anything else is a bug and keeps its traceback.
USER_ERRORS = (ValueError, OSError, KeyError, LookupError)


USAGE_ERROR_STATUS = 1  # argparse's own errors too: every user error exits 1 (README)
# options renamed for one vocabulary (CHANGELOG): an old name's error says the new one
RENAMED = {
    "--methods": "--matchers",
    "--mgnet_precision": "--precision",
    "--results_path": "--output",
    "--demo": "--demo_conf",
}


class _Parser(argparse.ArgumentParser):
    """An unknown option or a bad value is one line `error: ...` on stderr (no usage before
    it), exit status 1 as every other user error."""

    def error(self, message: str):
        if message.startswith("unrecognized arguments"):
            given = message.split(":", 1)[1].split()
            renamed = [f"{old} is {new} now" for old, new in RENAMED.items() if old in given]
            message += "".join(f"; {r}" for r in renamed)
        self.exit(USAGE_ERROR_STATUS, f"error: {message} (see {self.prog} --help)\n")


class _DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's help followed by its default, unless the help already says it or the
    option is required (it has none)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help = action.help or ""
        if "default" in help.lower() or action.default is argparse.SUPPRESS or action.required:
            return help
        return super()._get_help_string(action)


def make_parser(module: str, doc: str | None) -> argparse.ArgumentParser:
    """The parser of `python -m module`: its description the docstring's first line, each
    option's help followed by its default."""
    return _Parser(
        prog=f"python -m {module}",
        description=(doc or "").strip().split("\n")[0],
        formatter_class=_DefaultsHelpFormatter,
    )


def error_line(error: BaseException) -> str:
    """One line that says what went wrong: the error's message (a KeyError's key unquoted)."""
    message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    message = " ".join(str(message).split()) or type(error).__name__
    return f"error: {message}"


def command_line_threads() -> int | None:
    """The torch CPU threads of a command: the CPUs this process may run on less those that other
    processes keep busy (busy_cpus, rounded), at least 1; None where the user chose
    (OMP_NUM_THREADS). With more threads than free cores, each parallel operator waits for a
    thread that shares its core with another process: two threads on two cores beside one busy
    job ran MGNet slower than one thread (docs/benchmarks.md)."""
    if os.environ.get("OMP_NUM_THREADS"):
        return None
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, usable - round(busy_cpus()))


def busy_cpus(interval: float = 0.1) -> float:
    """How many CPUs other processes keep busy now: the machine's CPUs times the share of their
    time that was not idle over `interval` seconds (Linux: /proc/stat); elsewhere the 1-minute
    load average."""
    try:
        before = _cpu_times()
        time.sleep(interval)
        after = _cpu_times()
    except OSError:
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    total = sum(after) - sum(before)
    idle = sum(after[3:5]) - sum(before[3:5])  # idle, iowait
    return (1 - idle / total) * (os.cpu_count() or 1) if total > 0 else 0.0


def _cpu_times() -> list[int]:
    """The machine's CPU time so far in /proc/stat's first eight fields (user, nice, system,
    idle, iowait, irq, softirq, steal)."""
    with open("/proc/stat") as f:
        return [int(v) for v in f.readline().split()[1:9]]


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def entry_point(cli: Callable[[list[str] | None], object]) -> Callable[[list[str] | None], int]:
    """Wrap a module's cli(argv): exit status 0 when it returns (or the int it returns), 1 with `error_line` on stderr
    for a user error (USER_ERRORS), 130 on Ctrl-C (and on SIGTERM, which is turned into a
    KeyboardInterrupt so that every `finally` runs); the traceback where TRACEBACK_VARIABLE is set."""

    @functools.wraps(cli)
    def wrapper(argv: list[str] | None = None) -> int:
        threads = command_line_threads() if argv is None else None
        if threads is not None and "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(threads)
        elif threads is not None:  # read by torch when it is first imported
            os.environ["OMP_NUM_THREADS"] = str(threads)
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            status = cli(argv)
        except KeyboardInterrupt:
            if os.environ.get(TRACEBACK_VARIABLE):
                raise
            print("error: interrupted", file=sys.stderr)
            return 130
        except USER_ERRORS as error:
            if os.environ.get(TRACEBACK_VARIABLE):
                raise
            print(error_line(error), file=sys.stderr)
            return 1
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        return status if isinstance(status, int) else 0

    return wrapper
