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


def test_an_unknown_executor_is_refused():
    with pytest.raises(ValueError, match="unknown executor"):
        run_scans(whoami, [1], 1, executor="spark")
