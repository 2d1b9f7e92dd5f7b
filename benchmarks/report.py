"""Size and time of ``sgprep report`` on many generated scans, and how light its pages are: the bytes
a browser loads to show the index and a scan page (HTML and thumbnails) beside the bytes of the full
pictures they open on click, measured in one run.

    python benchmarks/report.py [--rooms 25] [--rescans 3] [--frames 4]   # 100 scans
"""

from __future__ import annotations

import argparse
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def loaded_bytes(page: Path) -> int:
    """Bytes of ``page`` and of the images it shows (``<img src>``), what opening it downloads."""
    html = page.read_text()
    return len(html.encode()) + sum((page.parent / src).stat().st_size for src in re.findall(r"<img src='([^']+)'", html))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=25)
    ap.add_argument("--rescans", type=int, default=3)
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()

    from sgprep.sample import write_rscan

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scans = args.rooms * (1 + args.rescans)
        print(f"generating, projecting and building graphs of {scans} scans × {args.frames} frames …", flush=True)
        write_rscan(tmp / "data", rooms=args.rooms, rescans=args.rescans, frames=args.frames, seed=2, detail=1.0)
        for stage in (["project", "--dataset", "3rscan"], ["graphs", "--dataset", "3rscan"]):
            subprocess.run([sys.executable, "-m", "sgprep", *stage, "--root", str(tmp / "data"), "--out",
                            str(tmp / "out")], check=True, capture_output=True)
        start, cpu = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-m", "sgprep", "report", str(tmp / "out")], check=True, capture_output=True)
        seconds, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = after.ru_utime + after.ru_stime - cpu.ru_utime - cpu.ru_stime  # steady on a loaded machine
        folder = tmp / "out" / "report"
        files = [p for p in folder.rglob("*") if p.is_file()]
        total = sum(p.stat().st_size for p in files)
        pages = sorted(folder.glob("3rscan/*/index.html"))
        page = sorted(loaded_bytes(p) for p in pages)[len(pages) // 2]
        full = sorted(sum(f.stat().st_size for f in p.parent.iterdir() if not f.name.startswith(("thumb-", "strip-"))
                          and f.suffix != ".html") for p in pages)[len(pages) // 2]
        print(f"report of {len(pages)} scan pages: {seconds:.1f} s wall, {cpu:.1f} s CPU ({cpu / len(pages):.2f} s a scan), "
              f"{total / 1e6:.1f} MB in {len(files)} files ({total / 1e6 / len(pages):.2f} MB a scan)")
        print(f"opening the index loads {loaded_bytes(folder / 'index.html') / 1e6:.2f} MB")
        print(f"opening a scan page loads {page / 1e6:.2f} MB (median); its full pictures, opened on click, "
              f"{full / 1e6:.2f} MB: {full / page:.1f}x more")


if __name__ == "__main__":
    main()
