"""``--jobs``: wall time and CPU time of ``sgprep project`` per number of worker processes, measured
side by side in one run (alternating, so a load change on a shared machine hits every setting alike).

    python benchmarks/jobs.py [--rooms 6] [--rescans 2] [--frames 40] [--repeats 2] [--jobs 1 2]

Each run is the real CLI in a subprocess with ``--force`` on one generated dataset (default 18
scans × 40 frames). CPU time is the run's user + system time, its workers included: when a
setting needs more CPU for the same work, the extra is overhead (worker start-up, each worker
loading the rasterizer's JIT cache, threads fighting over cores), not idle cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(command: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of the process and its children) of one subprocess."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=6)
    ap.add_argument("--rescans", type=int, default=2)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    from sgprep.sample import write_rscan

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "3rscan"
        write_rscan(root, rooms=args.rooms, rescans=args.rescans, frames=args.frames, seed=0, detail=2.5)
        scans = args.rooms * (1 + args.rescans)
        base = [sys.executable, "-m", "sgprep", "project", "-d", "3rscan", "--root", str(root), "--force"]
        timed([*base, "--out", str(Path(tmp) / "warm")])  # the JIT cache is compiled once, before any timing
        runs: dict[int, list[tuple[float, float]]] = {j: [] for j in args.jobs}
        for _ in range(args.repeats):
            for jobs in args.jobs:
                runs[jobs].append(timed([*base, "--out", str(Path(tmp) / f"out-{jobs}"), "--jobs", str(jobs)]))
    first = statistics.median(w for w, _ in runs[args.jobs[0]])
    print(f"sgprep project, {scans} scans × {args.frames} frames, {os.cpu_count()} CPUs, median of {args.repeats}")
    print(f"{'--jobs':>7} {'wall s':>8} {'CPU s':>8} {'wall vs --jobs ' + str(args.jobs[0]):>18}   runs (wall s)")
    for jobs, times in runs.items():
        wall, cpu = statistics.median(w for w, _ in times), statistics.median(c for _, c in times)
        print(f"{jobs:>7} {wall:8.1f} {cpu:8.1f} {wall / first:17.2f}×   {' '.join(f'{w:.1f}' for w, _ in times)}")


if __name__ == "__main__":
    main()
