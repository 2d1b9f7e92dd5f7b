"""Loader speed: ms per item of FrameMapDataset read in order and at random, and of the shuffled
streaming FrameDataset, side by side on one projected synthetic set with built-in patch features.

    python benchmarks/loaders.py [--rooms 6] [--frames 10] [--passes 3]

Target (evaluation issue): random access within 2× of sequential access per item. Each order
starts from a fresh dataset, so both pay for reading every shard once.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def per_item_ms(make, order_of, passes: int) -> float:
    """Median over ``passes`` fresh datasets of the ms per item of reading them in ``order_of(n)``."""
    times = []
    for p in range(passes):
        ds = make()
        order = order_of(len(ds), p)
        start = time.perf_counter()
        for k in order:
            ds[k]
        times.append(1000 * (time.perf_counter() - start) / len(order))
    return sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=6)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--passes", type=int, default=3)
    args = ap.parse_args()

    import numpy as np

    from sgprep.config import load_config
    from sgprep.products.project import run as project
    from sgprep.sample import write_rscan
    from sgprep.train import features
    from sgprep.train.data import FrameDataset, FrameMapDataset

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_rscan(tmp / "data", rooms=args.rooms, rescans=1, frames=args.frames, seed=1, detail=2.0)
        cfg = load_config("3rscan", root=str(tmp / "data"), out=str(tmp / "out"))
        project(cfg)
        features.run(cfg)
        feats = tmp / "out" / "3rscan" / "patch_features"

        def make():
            return FrameMapDataset(tmp / "out", "3rscan", "all", feats, candidates=10)

        sequential = per_item_ms(make, lambda n, p: range(n), args.passes)
        shuffled = per_item_ms(make, lambda n, p: np.random.default_rng(p).permutation(n), args.passes)
        stream = []
        for p in range(args.passes):
            ds = FrameDataset(tmp / "out", "3rscan", "all", feats, candidates=10, shuffle=True, seed=p)
            start = time.perf_counter()
            count = sum(1 for _ in ds)
            stream.append(1000 * (time.perf_counter() - start) / count)
        print(f"{len(make())} items, {2 * args.rooms} scans, built-in features")
        print(f"FrameMapDataset sequential    {sequential:.3f} ms/item")
        print(f"FrameMapDataset random        {shuffled:.3f} ms/item   ratio random/sequential {shuffled / sequential:.2f}")
        print(f"FrameDataset shuffled stream  {sorted(stream)[len(stream) // 2]:.3f} ms/item")


if __name__ == "__main__":
    main()
