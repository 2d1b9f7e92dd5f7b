"""Running a stage over a dataset: choosing scans, executing the per-scan function, the manifest.

Each stage (``project``, ``graphs``) provides a pure per-scan function ``fn(job) -> entry``; this
module runs it serially or in joblib/loky processes and merges the entries into
``OUT/manifest.json`` under ``datasets.<dataset>.<stage>``.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Callable

from sgprep import __version__
from sgprep.config import Config
from sgprep.shards import write_json_atomic


def open_dataset(cfg: Config):
    if cfg.dataset == "3rscan":
        from sgprep.rscan import RScan

        return RScan(cfg.root)
    from sgprep.scannet import ScanNet

    return ScanNet(cfg.root)


def select_scans(cfg: Config) -> tuple[dict[str, list[str]], list[str]]:
    """(splits of the dataset, the scans of ``cfg.split`` in dataset order)."""
    from sgprep.splits import rscan_splits, scannet_splits

    ds = open_dataset(cfg)
    splits = (rscan_splits if cfg.dataset == "3rscan" else scannet_splits)(ds, cfg.split_scheme)
    every = ds.scan_ids()
    wanted = set(every) if cfg.split == "all" else set(splits[cfg.split])
    return splits, [s for s in every if s in wanted]


def _in_worker(fn, job, threads: int):
    """Process entry point: cap numba/BLAS threads first (oversubscription costs more than it gives)."""
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(1)
    with threadpool_limits(1):
        return fn(job, threads=threads)


def run_scans(fn: Callable, jobs: list, processes: int, on_scan: Callable[[dict], None] | None = None,
              **serial_kwargs) -> list[dict]:
    """Run ``fn(job, threads=…)`` for every job: in this process with all cores as threads when
    ``processes == 1``, else in ``processes`` loky workers sharing the cores."""
    import numba
    from threadpoolctl import threadpool_limits

    cores = os.cpu_count() or 1
    results = []
    if processes == 1:
        numba.set_num_threads(1)  # parallelism comes from the stage's own threads, not from kernels
        with threadpool_limits(1):
            for job in jobs:
                results.append(fn(job, threads=cores, **serial_kwargs))
                if on_scan:
                    on_scan(results[-1])
        return results
    from joblib import Parallel, delayed

    threads = max(1, cores // processes)
    parallel = Parallel(n_jobs=processes, backend="loky", return_as="generator_unordered")
    for result in parallel(delayed(_in_worker)(fn, job, threads) for job in jobs):
        results.append(result)
        if on_scan:
            on_scan(result)
    return results


def write_manifest(cfg: Config, stage: str, splits: dict, results: list[dict], extra: dict | None = None) -> Path:
    """Merge one stage's run into OUT/manifest.json (``datasets.<dataset>.<stage>``)."""
    path = Path(cfg.out) / "manifest.json"
    manifest = json.loads(path.read_text()) if path.is_file() else {"datasets": {}}
    results = sorted(results, key=lambda r: r["scan_id"])
    totals: dict[str, int] = defaultdict(int)
    for r in results:
        for key, value in r["report"].items():
            if isinstance(value, bool) or value is None:
                totals[f"{key}_scans"] += bool(value)
            elif isinstance(value, int):
                totals[key] += value
            elif isinstance(value, dict):  # e.g. {reason: [frames]} or {reason: count}
                totals[key] += sum(v if isinstance(v, int) else len(v) for v in value.values())
            elif isinstance(value, list):
                totals[key] += len(value)
            elif isinstance(value, str):
                totals[f"{key}_scans"] += 1
    manifest["sgprep_version"] = __version__
    section = manifest["datasets"].setdefault(cfg.dataset, {})
    section["splits"] = splits
    section[stage] = {"config": json.loads(cfg.model_dump_json()), "totals": dict(sorted(totals.items())),
                      **(extra or {}),
                      "scans": {r["scan_id"]: {"shards": r["shards"], "report": r["report"]} for r in results}}
    write_json_atomic(path, manifest)
    return path
