"""Extraction and matching spread over the workers of a Dask cluster (optional extra:
`pip install "mgnet-hloc[distributed]"`).

The process that owns a run splits the images or pairs to do into chunks and submits one
task per chunk; a worker computes its chunk and writes it as one part file of the output
(mgnet_hloc.io.H5Appender with merge=False), the owner merges the parts into the HLoc-format
file at the end, as a single-process run merges its own. A worker that dies loses only its
unfinished chunk, which the scheduler gives to another worker; a chunk done twice writes the
same items twice. Workers and owner need the same files at the same paths (a shared file
system) and the same package installed.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterable, Sequence

from tqdm import tqdm

from . import logger

# Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which turns off glibc's
# adaptive mmap threshold: every large tensor is then a fresh mmap, and MGNet on a CPU
# worker runs much slower than in one process (docs/distributed.md). Unset here (on a
# cluster: the environment variable
# DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON__MALLOC_TRIM_THRESHOLD_=None).
WORKER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
INSTALL = 'pip install "mgnet-hloc[distributed]"  (or: pip install "dask[distributed]")'


def import_distributed():
    """dask.distributed, or ImportError saying how to install it."""
    try:
        import distributed
    except ImportError as error:
        raise ImportError(f"A Dask scheduler was given but dask.distributed is not installed: {INSTALL}") from error
    return distributed


@contextmanager
def client(scheduler):
    """A dask Client for `scheduler`: an existing Client (kept open), "local:N" (a
    LocalCluster of N single-threaded worker processes on this machine with WORKER_CONFIG,
    closed afterwards) or a scheduler address such as tcp://host:8786."""
    distributed = import_distributed()
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    scheduler = str(scheduler)
    if scheduler.startswith("local:"):
        try:
            n = int(scheduler.split(":", 1)[1])
            if n < 1:
                raise ValueError
        except ValueError:
            raise ValueError(f"--scheduler {scheduler!r}: local:N needs a positive number of workers N") from None
        import dask

        with (
            dask.config.set(WORKER_CONFIG),
            distributed.LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"
            ) as cluster,
            distributed.Client(cluster) as c,
        ):
            yield c
        return
    with distributed.Client(scheduler) as c:
        yield c


def chunks(items: Sequence, size: int) -> list[Sequence]:
    """Consecutive slices of `size` items (the last may be shorter)."""
    return [items[i : i + size] for i in range(0, len(items), size)]


def chunk_size(c, num_items: int, largest: int, multiple: int = 1) -> int:
    """Items per task: at most `largest`, small enough for 4 tasks per worker of client `c`
    (so that no worker waits long for the last), a multiple of `multiple`."""
    workers = max(len(c.scheduler_info().get("workers", {})), 1)
    size = min(largest, max(-(-num_items // (4 * workers)), 1))
    return -(-size // multiple) * multiple


def run_tasks(scheduler, function: Callable, tasks: Iterable[tuple], desc: str = "chunks") -> list:
    """function(*task) for each task on the cluster's workers; their results, in the order
    they finish. A task is retried on another worker when its worker dies (up to the
    scheduler's allowed-failures); a task's own error stops the run and is raised. Each
    task is cancelled (forgotten by the scheduler) as soon as its result is here: kept, a
    worker's death would make the scheduler run it again, possibly after the owner merged
    the parts."""
    distributed = import_distributed()
    tasks = list(tasks)
    with client(scheduler) as c:
        workers = len(c.scheduler_info().get("workers", {}))
        logger.info(f"Sending {len(tasks)} {desc} to the Dask scheduler {c.scheduler.address} ({workers} workers).")
        futures = [c.submit(function, *task, pure=False) for task in tasks]
        results = []
        try:
            for future in tqdm(distributed.as_completed(futures), total=len(futures), desc=desc):
                results.append(future.result())
                future.cancel()
        finally:
            for future in futures:
                future.cancel()
    return results
