"""Where a frame's time goes: ms per frame of each stage of ``sgprep project``, one thread, on the
benchmark scan of ``benchmarks/project.py`` (the table of docs/products.md § Speed).

    python benchmarks/stages.py [--dataset 3rscan|scannet] [--frames 100] [--detail 17] [--passes 5]

Each stage runs alone over every frame, ``--passes`` times; the minimum is printed (this machine
class is noisy). The rasterizer's work is counted too: triangles in view, how many take the
narrow path (each centre of the box tested) or the span walk, their rows and covered pixels.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def work(tris: np.ndarray, width: int, height: int) -> np.ndarray:
    """Per-frame counts of :func:`sgprep.geometry.raster._pass` on the full camera: triangles drawn,
    narrow ones and their box pixels and rows, wide ones and their rows, covered pixels."""
    from sgprep.geometry import raster

    n = np.zeros(6)
    for t in tris:
        ok, ys, ye, xs, xe, edges, *_ = raster._triangle(*t[:9], 1.0, 0.0, 1.0, 0.0, 0, height, width)
        if not ok:
            continue
        y, x = np.mgrid[ys:ye + 1, xs:xe + 1]
        n[0] += 1
        n[5] += np.all([a * x + b * y + c >= 0 for a, b, c in edges], axis=0).sum()
        if xe - xs < raster.NARROW:
            n[1:4] += (1, x.size, ye - ys + 1)
        else:
            n[4] += ye - ys + 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", choices=("3rscan", "scannet"), default="3rscan")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--detail", type=float, default=17.0)
    ap.add_argument("--passes", type=int, default=5)
    args = ap.parse_args()

    import numba

    from sgprep.config import SampleConfig, load_config
    from sgprep.datasets import open_dataset
    from sgprep.geometry import raster
    from sgprep.products.depth_qa import depth_at, depth_qa
    from sgprep.products.frame import FrameProjector, colour_fault
    from sgprep.products.patches import frame_stats
    from sgprep.sample import write_sample

    numba.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        write_sample(args.dataset, root, SampleConfig(rooms=1, rescans=0, frames=args.frames, seed=11,
                                                      detail=args.detail))
        ds = open_dataset(args.dataset, root)
        scan = ds.scan(ds.scan_ids()[0])
        p = load_config(args.dataset, root=str(root), out=str(Path(tmp) / "out")).project
        fp = FrameProjector(scan, p)
        frames = [f for f in scan.frames() if f.index % p.frame_step == 0]
        cam, vis = fp.color_cam, fp.vis_cam
        both = {f.index: raster.render(fp.points, fp.faces, fp.labels, cam, f.pose, visibility=vis, miss=0)
                for f in frames}
        rendered = {i: depth_at(fp.depth_pixels, iz=r[1]) for i, r in both.items()}
        stages = {
            "colour-image check (header only)": lambda f: colour_fault(f, fp.stored_cam),
            "projection, culling, clipping": lambda f: raster.screen_triangles(fp.points, fp.faces, cam.K, f.pose,
                                                                               cam.width, cam.height),
            "projection + full-resolution pass": lambda f: raster.render(fp.points, fp.faces, fp.labels, cam,
                                                                         f.pose, miss=0),
            "projection + visibility pass": lambda f: raster.render(fp.points, fp.faces, fp.labels, cam, f.pose,
                                                                    visibility=vis, miss=0, full=False),
            "both passes as project runs them (one projection)": lambda f: raster.render(
                fp.points, fp.faces, fp.labels, cam, f.pose, visibility=vis, miss=0),
            "rendered depth at the depth pixels": lambda f: depth_at(fp.depth_pixels, iz=both[f.index][1]),
            "patch and object statistics": lambda f: frame_stats(both[f.index][0], *p.patch_grid, p.patch_rule,
                                                                 p.patch_threshold, values=fp.ids),
            "depth decode + pose QA": lambda f: depth_qa(f, rendered[f.index], fp.depth_cam, p.depth_tolerance_m),
            "whole frame (FrameProjector)": fp,
        }
        best = dict.fromkeys(stages, np.inf)
        for _ in range(args.passes):
            for name, stage in stages.items():
                start = time.perf_counter()
                for f in frames:
                    stage(f)
                best[name] = min(best[name], 1000 * (time.perf_counter() - start) / len(frames))
        sample = frames[::max(1, len(frames) // 5)]
        counts = sum(work(raster.screen_triangles(fp.points, fp.faces, cam.K, f.pose, cam.width, cam.height),
                          cam.width, cam.height) for f in sample) / len(sample)
    print(f"{args.dataset}: {len(fp.faces):,} triangles, {len(frames)} frames at {cam.width}×{cam.height}, "
          f"visibility at {vis.width}×{vis.height}; one thread, min of {args.passes} passes\n")
    width = max(map(len, best))
    for name, ms in best.items():
        print(f"{name:<{width}}  {ms:6.2f} ms/frame")
    drawn, narrow, box, narrow_rows, wide_rows, covered = counts
    print(f"\nfull-resolution pass, per frame (mean of {len(sample)}): {drawn:,.0f} triangles drawn, "
          f"{narrow:,.0f} narrow ({box:,.0f} box pixels, {narrow_rows:,.0f} rows), {drawn - narrow:,.0f} walked "
          f"({wide_rows:,.0f} rows); {covered:,.0f} pixels covered = {covered / (cam.width * cam.height):.1f}× "
          "overdraw")


if __name__ == "__main__":
    main()
