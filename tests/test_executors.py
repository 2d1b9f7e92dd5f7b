"""Each scan is one task on a real Dask LocalCluster (2 worker processes) and a real local Ray
runtime; the tasks run on those workers, and the shards are byte-identical to a local run."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from sgprep.config import load_config
from sgprep.products.project import run as project
from sgprep.store.runner import run_scans


def whoami(job, threads: int = 1) -> dict:
    """A unit of work that reports the process it ran in (and the thread caps it ran under)."""
    import numba

    return {"job": job, "pid": os.getpid(), "numba_threads": numba.get_num_threads()}


def _hashes(out) -> dict:
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*.parquet"))}


@pytest.fixture(scope="module")
def local(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    project(load_config("3rscan", root=str(rscan_root), out=str(out)))
    return _hashes(out)


def test_dask_runs_each_scan_on_the_cluster_workers(rscan_root, tmp_path, local):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            workers = set(client.run(os.getpid).values())
        results = run_scans(whoami, list(range(6)), 2, executor="dask", address=cluster.scheduler_address)
        assert sorted(r["job"] for r in results) == list(range(6))
        assert {r["pid"] for r in results} <= workers and os.getpid() not in {r["pid"] for r in results}
        assert {r["numba_threads"] for r in results} == {1}  # the workers capped their threads
        cfg = load_config("3rscan", root=str(rscan_root), out=str(tmp_path / "out"), executor="dask",
                          address=cluster.scheduler_address)
        project(cfg)
    assert _hashes(tmp_path / "out") == local


def test_dask_without_an_address_starts_a_local_cluster(rscan_root, tmp_path, local):
    pytest.importorskip("dask.distributed")
    results = run_scans(whoami, list(range(4)), 2, executor="dask")
    assert len({r["pid"] for r in results} - {os.getpid()}) >= 1 and os.getpid() not in {r["pid"] for r in results}
    project(load_config("3rscan", root=str(rscan_root), out=str(tmp_path / "out"), executor="dask", jobs=2))
    assert _hashes(tmp_path / "out") == local


def test_the_local_dask_cluster_starts_no_dashboard_and_leaves_port_8787_alone():
    """Another program holds 8787 (a dashboard of another cluster): no "Port 8787 is already in use"."""
    import socket
    import warnings

    pytest.importorskip("dask.distributed")
    with socket.socket() as held:
        try:
            held.bind(("0.0.0.0", 8787))
        except OSError:
            pytest.skip("port 8787 is taken already")  # (then the run below would warn, if it used it)
        held.listen()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert len(run_scans(whoami, [0, 1], 2, executor="dask")) == 2
    assert not [w for w in caught if "8787" in str(w.message)], [str(w.message) for w in caught]


def test_ray_runs_each_scan_on_ray_workers(rscan_root, tmp_path, local):
    ray = pytest.importorskip("ray")
    import sys

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray workers cannot import tests/
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        results = run_scans(whoami, list(range(6)), 2, executor="ray")
        assert sorted(r["job"] for r in results) == list(range(6))
        pids = {r["pid"] for r in results}
        assert os.getpid() not in pids
        for pid in pids:  # Ray's worker processes (they rename themselves ray::…), not ours
            assert (Path("/proc") / str(pid) / "cmdline").read_bytes().startswith(b"ray::")
        assert {r["numba_threads"] for r in results} == {1}
        project(load_config("3rscan", root=str(rscan_root), out=str(tmp_path / "out"), executor="ray"))
    finally:
        ray.shutdown()
    assert _hashes(tmp_path / "out") == local


@pytest.fixture
def ray_head():
    """A Ray cluster already running on this machine, as `ray start --head` leaves one; yields its address.
    Stopped by its own process group (never `ray stop`, which stops every Ray on the machine)."""
    import shutil
    import signal
    import socket
    import subprocess
    import sys
    import tempfile
    import time

    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = str(Path(sys.executable).parent / "ray")
    temp = tempfile.mkdtemp(prefix="sgr-")  # short: Ray's socket paths live under it
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}  # a bare `ray start`
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", f"--port={port}", "--num-cpus=1",
                             "--include-dashboard=false", f"--temp-dir={temp}"], start_new_session=True, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while subprocess.run([ray_cli, "status", f"--address={address}"], capture_output=True, env=env).returncode:
            assert head.poll() is None and time.monotonic() < deadline, "the Ray head did not start"
            time.sleep(1)
        yield address
    finally:
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGTERM)
            head.wait(60)
        shutil.rmtree(temp, ignore_errors=True)


def test_ray_without_an_address_starts_a_private_runtime_beside_a_running_cluster(ray_head, rscan_root, tmp_path,
                                                                                   local):
    """No --address means a private local runtime, every time: RAY_ADDRESS (like /tmp/ray's record
    of the last `ray start`) points at the running cluster, and ray.init(None) would join it."""
    import subprocess
    import sys

    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "sgprep", "project", "-d", "3rscan", "--root", str(rscan_root),
                             "--out", str(out), "--executor", "ray", "--jobs", "2"], capture_output=True, text=True,
                            env={**os.environ, "RAY_ADDRESS": ray_head, "RAY_AUTH_MODE": "disabled"}, timeout=300,
                            cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert _hashes(out) == local


def slow(job, threads: int = 1) -> int:
    import time

    time.sleep(30)
    return job


def test_a_dask_cluster_whose_workers_are_gone_is_reported_then_given_up(tmp_path):
    """The cluster's only worker goes away mid-run: a note after workers_warn_s, then a run-level
    error naming the scheduler after workers_fail_s, instead of waiting forever."""
    import threading
    import time

    distributed = pytest.importorskip("dask.distributed")
    from sgprep.errors import DataError

    notes: list[str] = []
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        threading.Timer(2.0, lambda: cluster.scale(0)).start()  # the worker is gone while its task runs
        start = time.monotonic()
        with pytest.raises(DataError, match="has had no worker for"):
            run_scans(slow, [1, 2], 1, executor="dask", address=cluster.scheduler_address,
                      no_workers=(1.0, 4.0, notes.append))
        assert time.monotonic() - start < 25  # well before the tasks would have finished
    assert len(notes) == 1 and cluster.scheduler_address in notes[0] and "has no worker" in notes[0]


def test_an_unknown_executor_is_refused():
    with pytest.raises(ValueError, match="unknown executor"):
        run_scans(whoami, [1], 1, executor="spark")


def test_frame_threads_follow_the_cpus_this_process_may_use():
    """A batch job pinned to some cores (SLURM, taskset) gets that many frame threads, not the node's."""
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("no CPU affinity on this OS")
    seen = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(seen)})
        assert run_scans(whoami_threads, [0], 1) == [1]
    finally:
        os.sched_setaffinity(0, seen)
    assert run_scans(whoami_threads, [0], 1) == [len(seen)]


def whoami_threads(job, threads: int = 1) -> int:
    return threads
