"""Extraction and matching on a Dask LocalCluster of 2 workers: the same files as one
process, also when a worker is killed mid-run (its chunk is redone by another)."""

import os
import signal
import threading
import time

import h5py
import pytest
import torch

distributed = pytest.importorskip(
    "distributed", reason='dask.distributed is not installed (pip install -e ".[distributed]")'
)

from mgnet_hloc import extract_features, match_features  # noqa: E402
from mgnet_hloc import distributed as mdist  # noqa: E402
from mgnet_hloc.io import names_to_pair  # noqa: E402
from pipelines import aachen, demo  # noqa: E402

FEATURES = {
    **extract_features.confs["sift-4096"],
    "model": {**extract_features.confs["sift-4096"]["model"], "max_keypoints": 256},
}


@pytest.fixture(scope="module")
def cluster():
    with (
        distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as c,
        distributed.Client(c) as client,
    ):
        yield client


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The tiny demo's 9 images, their features (one process) and all 36 pairs."""
    root = tmp_path_factory.mktemp("scene")
    images = demo.main(root / "dataset", "tiny") / "images_upright"
    features = extract_features.main(FEATURES, images, feature_path=root / "features.h5")
    names = extract_features.list_images(images)
    pairs = root / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1 :]))
    return images, features, pairs


def one_thread_run(conf, pairs, features, path):
    """match_features in this process with one thread, as each worker runs: float
    reductions, and so MGNet's scores, depend on the thread count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return match_features.main(conf, pairs, features, matches=path)
    finally:
        torch.set_num_threads(threads)


def contents(path):
    """{item/dataset: (dtype, bytes)} and {item/dataset/attr: value} of an h5 file."""
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out[name] = (obj.dtype.str, obj.shape, obj[()].tobytes())
            out.update({f"{name}@{k}": v for k, v in obj.attrs.items()})

    with h5py.File(path, "r") as fd:
        fd.visititems(visit)
    return out


def _signal_or_wait(done_file: str, release_file: str, value):
    """A task that, with done_file, marks its end by creating it; with release_file, waits for it."""
    if release_file:
        deadline = time.monotonic() + 120
        while not os.path.exists(release_file) and time.monotonic() < deadline:
            time.sleep(0.02)
    if done_file:
        open(done_file, "w").close()
    return value, None


@pytest.mark.slow  # ~5-7 s
def test_finished_tasks_are_forgotten_before_the_run_ends(cluster, tmp_path):
    """A chunk whose result has arrived is no longer held: if its worker died, the scheduler
    would otherwise run it again, possibly after the owner merged the parts (which left a
    part file behind in test_killed_worker_chunk_is_redone_and_files_equal). The slow task
    waits until the fast one has been seen forgotten (or a generous deadline), so the test
    does not depend on timing."""
    fast_done, release = tmp_path / "fast-done", tmp_path / "release"
    counts_after_fast = []

    def watch():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if fast_done.exists():
                counts_after_fast.append(cluster.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)))
                if counts_after_fast[-1] == 1:
                    break
            time.sleep(0.02)
        release.touch()

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        tasks = [(str(fast_done), "", "fast"), ("", str(release), "slow")]
        results = dict(mdist.run_tasks(cluster, _signal_or_wait, tasks))
    finally:
        release.touch()
        watcher.join()
    assert set(results) == {"fast", "slow"}
    # while the slow task still waited, the scheduler held only it
    assert counts_after_fast and counts_after_fast[-1] == 1, counts_after_fast


def test_distributed_extraction_equals_one_process(cluster, scene, tmp_path, monkeypatch):
    images, features, _ = scene
    monkeypatch.setattr(extract_features, "CHUNK_IMAGES", 2)
    out = extract_features.main(FEATURES, images, feature_path=tmp_path / "features.h5", scheduler=cluster)
    assert contents(out) == contents(features)
    assert len(contents(out)) > 9 * 5
    assert not (tmp_path / "features.h5.parts").exists()


@pytest.mark.parametrize("conf,batch_size", [("NN-mutual", None), ("mgnet", 1), ("mgnet", 3)])
def test_distributed_matching_equals_one_process(cluster, scene, tmp_path, monkeypatch, conf, batch_size):
    """Chunks of whole sort windows: batches of 3 pairs give a single process's matches too."""
    _, features, pairs = scene
    conf = {**match_features.confs[conf]}
    if conf["model"]["name"] == "mgnet":
        # fp32: bf16 kernels' rounding can depend on the process's thread setup
        conf = {**conf, "batch_size": batch_size, "model": {**conf["model"], "device": "cpu", "precision": "fp32"}}
    single = one_thread_run(conf, pairs, features, tmp_path / "single.h5")
    monkeypatch.setattr(match_features, "CHUNK_PAIRS", 5)  # mgnet: 8 (4 x 1) or 12 (4 x 3)
    spread = match_features.main(conf, pairs, features, matches=tmp_path / "spread.h5", scheduler=cluster)
    assert contents(spread) == contents(single)
    with h5py.File(spread) as fd:
        assert names_to_pair(*pairs.read_text().split("\n")[0].split()) in fd


@pytest.mark.slow  # ~5 s
def test_killed_worker_chunk_is_redone_and_files_equal(cluster, scene, tmp_path, monkeypatch):
    _, features, pairs = scene
    conf = {**match_features.confs["mgnet"], "batch_size": 1}
    conf["model"] = {**conf["model"], "device": "cpu", "precision": "fp32"}
    single = one_thread_run(conf, pairs, features, tmp_path / "single.h5")
    monkeypatch.setattr(match_features, "CHUNK_PAIRS", 4)  # 9 chunks
    match_path = tmp_path / "spread.h5"
    parts = tmp_path / "spread.h5.parts"
    killed = {}

    def kill_one_worker_mid_run():
        deadline = time.time() + 60
        while time.time() < deadline:
            busy = [w for w, tasks in cluster.processing().items() if tasks]
            if parts.exists() and len(list(parts.glob("part-*.h5"))) >= 1 and busy:
                pid = cluster.run(os.getpid, workers=[busy[0]])[busy[0]]
                killed["parts_before"] = len(list(parts.glob("part-*.h5")))
                os.kill(pid, signal.SIGKILL)
                killed["pid"] = pid
                return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_one_worker_mid_run)
    killer.start()
    match_features.main(conf, pairs, features, matches=match_path, scheduler=cluster)
    killer.join()
    assert "pid" in killed, "no worker was killed while chunks were left"
    assert killed["parts_before"] < 9
    assert contents(match_path) == contents(single)
    assert not parts.exists()


def test_local_scheduler_argument_and_errors(scene, tmp_path):
    _, features, pairs = scene
    with pytest.raises(ValueError, match="local:N"):
        with mdist.client("local:0"):
            pass
    single = match_features.main(match_features.confs["NN-mutual"], pairs, features, matches=tmp_path / "a.h5")
    spread = match_features.main(
        match_features.confs["NN-mutual"], pairs, features, matches=tmp_path / "b.h5", scheduler="local:1"
    )
    assert contents(spread) == contents(single)


def test_chunks_and_their_size(cluster):
    assert mdist.chunks(list(range(5)), 2) == [[0, 1], [2, 3], [4]]
    assert mdist.chunks([], 3) == []
    assert mdist.chunk_size(cluster, 1000, 256) == 125  # 4 per worker of 2
    assert mdist.chunk_size(cluster, 10**6, 256) == 256
    assert mdist.chunk_size(cluster, 1000, 256, multiple=128) == 128
    assert mdist.chunk_size(cluster, 3, 256) == 1


def test_aachen_pipeline_passes_the_scheduler(cluster, tmp_path):
    """pipelines.aachen.run(AachenOptions(scheduler=...)): the same features and matches as in one process."""
    dataset = demo.main(tmp_path / "dataset", "tiny")
    runs = {}
    for name, scheduler in (("single", None), ("spread", cluster)):
        outputs = tmp_path / name
        options = aachen.AachenOptions(
            dataset, outputs, ["NN-mutual"], num_covis=3, num_loc=2, feature_conf=FEATURES, scheduler=scheduler
        )
        aachen.run(options)
        runs[name] = outputs
    for file in ("feats-sift-n4096.h5", "NN-mutual/matches-db.h5", "NN-mutual/matches-query.h5"):
        assert contents(runs["spread"] / file) == contents(runs["single"] / file), file


@pytest.mark.slow
def test_scale_benchmark_compares_one_process_with_the_cluster(cluster, tmp_path):
    from pipelines import scale

    conf = {**scale.confs["default"], "width": 128, "height": 96, "focal": 105.0, "max_keypoints": 128}
    conf.update(num_covis=3, num_loc=3)
    rows = scale.compare_scheduler(tmp_path, 6, cluster, ["NN-mutual"], conf, None, "cpu")
    assert set(rows) == {"extraction", "matching/NN-mutual"}
    assert all(len(r) == 2 and all(seconds > 0 for seconds, _ in r.values()) for r in rows.values())
    report = (tmp_path / "db6" / "compare-scheduler" / "report.md").read_text()
    assert "| 8 of 8 |" in report and "| 11 of 11 |" in report and "Dask cluster: 2 workers" in report
    (_, single), (_, spread) = rows["extraction"].values()
    assert scale.equal_items(single, spread) == (8, 8)  # 6 database images and 2 queries
    assert scale.equal_items(single, rows["matching/NN-mutual"]["one process"][1]) == (0, 8 + 11)
