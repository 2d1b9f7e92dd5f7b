"""Many small files: how long opening and counting each table takes before and after ``sgprep pack``,
side by side in one run on many small generated scans.

    python benchmarks/pack.py [--rooms 500] [--rescans 2] [--frames 2]   # 1,500 scans

Each table is opened as a pyarrow dataset (every file's footer read) and its rows counted, cold
from a fresh process's point of view (a new ``pyarrow.dataset`` each time), three times; the median
is printed per table, for the per-scan layout and for the packed one.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def count_tables(folder: Path) -> dict[str, tuple[int, int, float]]:
    """table → (files, rows, median seconds to open the folder as a dataset and count its rows)."""
    import pyarrow.dataset as pds

    out = {}
    for table in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = sorted(table.glob("*.parquet"))
        if not files:
            continue
        times, rows = [], 0
        for _ in range(3):
            start = time.perf_counter()
            rows = pds.dataset([str(f) for f in files], format="parquet").count_rows()
            times.append(time.perf_counter() - start)
        out[table.name] = (len(files), rows, sorted(times)[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=500)
    ap.add_argument("--rescans", type=int, default=2)
    ap.add_argument("--frames", type=int, default=2)
    args = ap.parse_args()

    from sgprep.sample import write_rscan

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scans = args.rooms * (1 + args.rescans)
        print(f"generating {scans} scans × {args.frames} frames …", flush=True)
        start = time.perf_counter()
        write_rscan(tmp / "data", rooms=args.rooms, rescans=args.rescans, frames=args.frames, seed=2, detail=1.0)
        print(f"  {time.perf_counter() - start:.0f} s; projecting and building graphs …", flush=True)
        for stage in (["project", "--dataset", "3rscan"], ["graphs", "--dataset", "3rscan"]):
            subprocess.run([sys.executable, "-m", "sgprep", *stage, "--root", str(tmp / "data"), "--out",
                            str(tmp / "out"), "--jobs", "2"], check=True, capture_output=True)
        before = count_tables(tmp / "out" / "3rscan")
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "sgprep", "pack", str(tmp / "out")], check=True, capture_output=True)
        packing = time.perf_counter() - start
        after = count_tables(tmp / "out" / "3rscan")
        print(f"\n{scans} scans; sgprep pack took {packing:.1f} s\n")
        print(f"{'table':<16} {'files':>6} → {'files':<6} {'rows':>8}  {'open+count s':>12} → {'s':<8} {'speed-up':>8}")
        for table, (files, rows, t) in before.items():
            pfiles, prows, pt = after[table]
            assert prows == rows, (table, rows, prows)
            print(f"{table:<16} {files:>6} → {pfiles:<6} {rows:>8}  {t:12.3f} → {pt:<8.3f} {t / pt:7.1f}×")


if __name__ == "__main__":
    main()
