"""Scene-graph speed: one ~100-object scan on one core (FPS 512/256/128/64 per node, edges, tables).

    python benchmarks/graphs.py [--boxes 80] [--detail 12]

Target (graphs issue): ≤ 2 s per 100-object scan on one core.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boxes", type=int, default=80, help="extra boxes on the floor of the room")
    ap.add_argument("--detail", type=float, default=12.0)
    args = ap.parse_args()

    import numba
    from threadpoolctl import threadpool_limits

    from sgprep.config import load_config
    from sgprep.graphs.build import GraphJob, graph_scan
    from sgprep.graphs.vocabulary import vocabulary
    from sgprep.datasets import select_scans
    from sgprep.sample import write_rscan

    numba.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        tmp = Path(tmp)
        write_rscan(tmp / "data", rooms=1, rescans=0, frames=1, seed=5, detail=args.detail, extra_boxes=args.boxes)
        cfg = load_config("3rscan", root=str(tmp / "data"), out=str(tmp / "out"))
        splits, scans = select_scans(cfg)
        job = GraphJob(cfg, scans[0], vocabulary(cfg, splits))
        graph_scan(job)  # warm-up: numba loads its cache once per process
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            entry = graph_scan(job)
            times.append(time.perf_counter() - t0)
        r = entry["report"]
        best = min(times)
        print(f"scan: {r['nodes']} nodes ({r['padded_nodes']} padded), {r['edges']} edges, detail {args.detail}")
        print(f"graph_scan on 1 core: best {best:.2f} s of {len(times)} runs "
              f"→ {best * 100 / r['nodes']:.2f} s per 100 objects (target ≤ 2 s)")


if __name__ == "__main__":
    main()
