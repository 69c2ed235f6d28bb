"""`triseek sweep --cluster`: the points on a Dask scheduler give the rows a local sweep gives,
bit for bit, a worker killed mid-sweep loses none of them, and no process is left behind."""

import os
import signal

import psutil
import pytest

from deploy.study.sweep import load_sweep, run_sweep

SWEEP = """name = "cl"
base = "paper-field1"
seeds = [1, 2]
estimators = ["latest", "aligned"]
[grid]
delay = [0.0, 3.0]
loss = [0.0, 0.5]
[links]
jitter_fraction = 0.1
[run]
duration = {duration}
"""
TIMEOUT_S = 120.0


def _sweep(tmp_path, duration=10.0):
    path = tmp_path / "cl.toml"
    path.write_text(SWEEP.format(duration=duration))
    return load_sweep(path)


def _rows(summary):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in summary["results"]]


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("local")
    return _rows(run_sweep(_sweep(tmp), jobs=1, out=tmp / "out", plots=False))


def _children():
    """This process's live descendants but multiprocessing's resource tracker (one per
    interpreter, started by the first spawn, it ends with this process)."""
    out = {}
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(p.cmdline()):
                out[p.pid] = p
        except psutil.Error:  # gone meanwhile
            pass
    return out


def _stop_left(before):
    left = [p for pid, p in _children().items() if pid not in before]
    for p in left:
        p.kill()
    return [p.pid for p in left]


def test_a_local_cluster_gives_the_local_rows_and_spawns_its_workers(tmp_path, local_rows):
    before = _children()
    seen = {}

    def progress(done, total, elapsed, row):
        for pid, p in _children().items():
            if pid not in before:
                try:
                    seen[pid] = " ".join(p.cmdline())
                except psutil.Error:
                    pass

    try:
        summary = run_sweep(_sweep(tmp_path), jobs=2, out=tmp_path / "out", cluster="local", progress=progress,
                            cluster_timeout=TIMEOUT_S, plots=False)
    finally:
        left = _stop_left(before)
    assert not left
    assert _rows(summary) == local_rows and summary["cluster"] == "local"
    # the workers are spawned (a fresh interpreter running spawn_main), never forked from this process
    assert len(seen) >= 2 and all("multiprocessing.spawn import spawn_main" in c for c in seen.values()), seen


def test_a_worker_killed_mid_sweep_has_its_points_run_again(tmp_path, local_rows):
    from dask.distributed import Client, LocalCluster

    before = _children()
    cluster = LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                           dashboard_address=None)
    killed = []
    try:
        with Client(cluster) as client:
            client.wait_for_workers(2, timeout=30)
            pids = list(client.run(os.getpid).values())  # each worker's, as it reports it

            def progress(done, total, elapsed, row):
                if not killed:  # one worker dies, its running and queued points with it
                    os.kill(pids[0], signal.SIGKILL)
                    killed.append(pids[0])

            summary = run_sweep(_sweep(tmp_path), jobs=2, out=tmp_path / "out", cluster=cluster.scheduler_address,
                                progress=progress, cluster_timeout=TIMEOUT_S, plots=False)
    finally:
        cluster.close()
        left = _stop_left(before)
    assert killed and killed[0] not in _children()
    assert not left
    assert _rows(summary) == local_rows
    assert all(r["status"] == "ok" for r in summary["results"])
