"""Running a stage over a dataset: executing the stage's pure per-scan function
``fn(job, threads=…) -> entry`` serially, in loky processes, or as tasks of a Dask or Ray cluster
(:func:`run_scans`); frames of one scan run in threads through :func:`ordered_map`. Entries go to
:mod:`sgprep.store.manifest` as they finish.
"""

from __future__ import annotations

import errno
import os
import signal
import threading
import time
from collections import deque
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from sgprep.errors import DataError, OutputError, output_fault
from sgprep.io.files import inside, os_problem

#: errnos that end the run wherever they are met (docs/reliability.md, run-level): a full or read-only
#: disk, and the machine's own limits (open files, memory), which every later scan would meet alike
#: even when the file named is one of a scan's inputs
OUTPUT_FAULTS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EMFILE, errno.ENFILE, errno.ENOMEM)


class ScanFailure(dict):
    """The manifest entry of a scan that failed: no shards, the reason in ``report["error"]``."""


@contextmanager
def scan_errors(scan_id: str, report: dict, out: str | Path) -> Iterator[ScanFailure]:
    """Turn a scan's failure into its manifest entry, so one bad scan never stops the others.

    A DataError (bad data) becomes ``report["error"]``; so does an OS error on one of the scan's
    input files (permission denied, an I/O error), naming it. A fault of the output folder ``out``
    (an :class:`OutputError`, an OS error on a file in it or naming no file, a full or read-only
    disk) ends the run: every later scan would meet it alike. Any other exception is reported as
    a bug with its type, still without a traceback. Use as ``with scan_errors(...) as failed: …``
    and return ``failed`` once ``report["error"]`` is set.
    """
    failed = ScanFailure(scan_id=scan_id, shards={}, report=report)
    try:
        yield failed
    except OutputError:
        raise
    except DataError as err:
        report["error"] = str(err)
    except OSError as err:
        if err.errno is None:  # a library's own error dressed as OSError (no OS call failed): a bug
            report["error"] = _internal(scan_id, err)
        elif err.errno in OUTPUT_FAULTS or not err.filename or inside(out, Path(err.filename)):
            raise output_fault(err, out) from None
        else:
            report["error"] = str(os_problem(err.filename, err))
    except Exception as err:  # noqa: BLE001 - a bug must cost one scan, not the run
        report["error"] = _internal(scan_id, err)


def _internal(scan_id: str, err: Exception) -> str:
    return f"scan {scan_id}: internal error {type(err).__name__}: {err} (a bug in sgprep: please report it)"


@contextmanager
def workers_ignore_ctrl_c() -> Iterator[None]:
    """Processes started inside inherit SIGINT ignored: a Ctrl-C at the terminal (sent to the whole
    process group) reaches the main process only, which stops them, instead of every worker
    printing its own traceback. A no-op outside the main thread (where no signal can be set)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def follow_parent(parent: int) -> None:
    """Worker initializer: exit as soon as process ``parent`` (the main process) is gone, even before
    the worker's first task. A ``kill -9`` of the main process must not leave workers running. A
    Ctrl-C is the main process's to handle (:func:`workers_ignore_ctrl_c`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent:  # a dead parent's children are re-parented at once
            time.sleep(0.1)
        os._exit(1)

    threading.Thread(target=watch, name="sgprep-follow-parent", daemon=True).start()


def _in_worker(fn, job, threads: int):
    """Process entry point: cap numba/BLAS threads first (oversubscription costs more than it gives)."""
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(1)
    with threadpool_limits(1):
        return fn(job, threads=threads)


EXECUTORS = ("local", "dask", "ray")


def usable_cpus() -> int:
    """The CPUs this process may run on: a batch job's share (SLURM, taskset, containers pinned to
    cores), not every core of the node that ``os.cpu_count()`` counts."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def run_scans(fn: Callable, jobs: list, processes: int, on_scan: Callable[[dict], None] | None = None,
              executor: str = "local", address: str | None = None, gpus: float = 0.0,
              no_workers: tuple | None = None, **serial_kwargs) -> list[dict]:
    """Run ``fn(job, threads=…)`` for every job, one task per job, calling ``on_scan`` with each
    result as it finishes (so the manifest is merged scan by scan, whoever ran it).

    ``executor``: ``local`` — in this process with all cores as threads when ``processes == 1``,
    else in ``processes`` loky workers sharing the cores; ``dask`` — on the Dask cluster at
    ``address`` (``tcp://host:8786``), or on a ``LocalCluster`` of ``processes`` single-threaded
    worker processes started for the run; ``ray`` — on the Ray cluster at ``address``
    (``ray://host:10001`` or ``auto``), or on a local Ray runtime with ``processes`` CPUs. Every
    worker caps numba/BLAS threads first; a Ray task asks for ``gpus`` GPUs. The job's inputs and
    ``OUT`` must be on a file system all workers share (docs/cluster.md). ``no_workers``: (warn
    after s, fail after s, say) for a Dask cluster left without workers, which would otherwise
    wait forever.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor '{executor}', use one of {EXECUTORS}")
    if not jobs:  # a resumed run with every scan kept: start no workers, join no cluster
        return []
    cores = usable_cpus()
    if executor == "local" and processes == 1:
        import numba
        from threadpoolctl import threadpool_limits

        results = []
        numba.set_num_threads(1)  # parallelism comes from the stage's own threads, not from kernels
        with threadpool_limits(1):
            for job in jobs:
                results.append(fn(job, threads=cores, **serial_kwargs))
                if on_scan:
                    on_scan(results[-1])
        return results
    # a remote worker's cores are its own business: one frame thread per task there
    threads = 1 if address else max(1, cores // processes)
    if executor == "dask":
        if no_workers is None:  # the config's defaults (a run through a stage always passes its own)
            from sgprep.config import Config

            no_workers = (Config.model_fields["workers_warn_s"].default, Config.model_fields["workers_fail_s"].default,
                          lambda _: None)
        finished = _dask(fn, jobs, processes, threads, address, no_workers)
    elif executor == "ray":  # only Ray schedules GPUs per task
        finished = _ray(fn, jobs, processes, threads, address, gpus=gpus)
    else:
        finished = _loky(fn, jobs, processes, threads, address)
    results = []
    for result in finished:
        results.append(result)
        if on_scan:
            on_scan(result)
    return results


def _loky(fn: Callable, jobs: list, processes: int, threads: int, address: str | None) -> Iterator[dict]:
    from concurrent.futures import as_completed

    from joblib.externals.loky import get_reusable_executor

    with workers_ignore_ctrl_c():
        executor = get_reusable_executor(max_workers=processes, initializer=follow_parent, initargs=(os.getpid(),))
        futures = [executor.submit(_in_worker, fn, job, threads) for job in jobs]
    try:
        for future in as_completed(futures):
            yield future.result()
    except BaseException:  # a Ctrl-C or a failure: the scans not started are not started
        for future in futures:
            future.cancel()
        raise


def _dask(fn: Callable, jobs: list, processes: int, threads: int, address: str | None,
          no_workers: tuple) -> Iterator[dict]:
    try:
        import dask
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise DataError("--executor dask", "needs dask.distributed", "pip install 'sgprep[dask]'") from err
    import logging
    import shutil
    import tempfile

    cluster, scratch = None, None
    if not address:  # our own cluster: its scratch folder is the run's, its shutdown chatter ours to mute
        logging.getLogger("distributed").setLevel(logging.CRITICAL)  # a scan's failure comes back as its result
        os.environ["DASK_LOGGING__DISTRIBUTED"] = "critical"  # … and in the worker processes, which read it
        scratch = tempfile.mkdtemp(prefix="sgprep-dask-")
        dask.config.set({"temporary-directory": scratch})  # the scheduler's (workers get local_directory)
        with workers_ignore_ctrl_c():
            # no dashboard; the scheduler's HTTP server (health routes) on a free local port, not 8787
            cluster = LocalCluster(n_workers=processes, threads_per_worker=1, processes=True, dashboard_address=None,
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, local_directory=scratch)
    client = Client(address or cluster)
    try:
        futures = [client.submit(_in_worker, fn, job, threads, pure=False) for job in jobs]
        yield from _finished(client, futures, *no_workers, where=address or "the local Dask cluster")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
            shutil.rmtree(scratch, ignore_errors=True)


def _finished(client, futures: list, warn_s: float, fail_s: float, say: Callable[[str], None],
              where: str) -> Iterator[dict]:
    """Results as they finish; while no worker is connected, say so once after ``warn_s`` and give
    up after ``fail_s`` (a scheduler whose workers all died would keep the run waiting forever)."""
    from dask.distributed import wait

    pending, alone_since, warned = set(futures), None, False
    while pending:
        try:
            done = wait(pending, timeout=min(1.0, warn_s), return_when="FIRST_COMPLETED").done
        except TimeoutError:
            done = set()
        for future in done:
            pending.discard(future)
            yield future.result()
        if done or client.scheduler_info()["workers"]:
            alone_since, warned = None, False
            continue
        alone_since = alone_since or time.monotonic()
        waited = time.monotonic() - alone_since
        if waited >= fail_s:
            raise DataError(where, f"has had no worker for {waited:.0f} s, {len(pending)} scans still to run",
                            "start workers for it (or raise workers_fail_s); a rerun keeps the scans done")
        if waited >= warn_s and not warned:
            say(f"{where} has no worker: waiting for one ({len(pending)} scans to run; the run fails after "
                f"{fail_s:.0f} s without any)")
            warned = True


def _ray(fn: Callable, jobs: list, processes: int, threads: int, address: str | None,
         gpus: float = 0.0) -> Iterator[dict]:
    try:
        import ray
    except ImportError as err:
        raise DataError("--executor ray", "needs ray", "pip install 'sgprep[ray]'") from err
    started = not ray.is_initialized()
    if started:
        # no address: a private runtime, even where a cluster already runs (ray.init(None) would join
        # it, found through RAY_ADDRESS or /tmp/ray, and refuse num_cpus)
        with workers_ignore_ctrl_c():
            ray.init(address=address or "local", num_cpus=None if address else processes, include_dashboard=False,
                     log_to_driver=False, logging_level="ERROR")
    try:
        task = ray.remote(num_cpus=1, num_gpus=gpus)(_in_worker)
        pending = [task.remote(fn, job, threads) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def ordered_map(fn: Callable, items, threads: int) -> Iterator:
    """``map(fn, items)`` over ``threads`` threads, in order, holding at most 2·threads results."""
    if threads == 1:
        yield from map(fn, items)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        pending: deque = deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
