"""Projection speed, measured side by side in one run on one generated scan (3RScan, ScanNet, ScanNet++ or its DSLR).

Prints raw engine throughput (zbuffer, embree), sgprep's end-to-end ``project`` throughput, and a
re-implementation of SceneGraphLoc's original pipeline on the same scan (Open3D raycast per frame,
id maps written as JPEG images plus a pickle, per-patch ``np.unique`` loops, pickled patch labels).

    python benchmarks/project.py [--dataset 3rscan|scannet] [--frames 100] [--detail 17]   # ~175k triangles
    python benchmarks/project.py --frames 500 --detail 30 --skip-original   # ~500k triangles: memory
    python benchmarks/project.py --compare --frames 20   # end-to-end Mpix/s of each dataset, side by side

It also runs ``sgprep project`` once more in a subprocess and prints that process's peak RSS
(target: ≤ 1.5 GB for 500k triangles and 500 frames; frames are streamed, so it must not grow
with the frame count).

Needs open3d for the original pipeline (``pip install open3d``; on Debian also ``libusb-1.0-0``);
without it that row is skipped. Mpix/s = projected pixels per second (frames × width × height at
the resolution ``project`` labels at: 960×540 for 3RScan, 448×336 for ScanNet and ScanNet++, whose
1920×1440 iPhone frames are projected every frame here, not every ``frame_step``-th, and 504×336 for
ScanNet++'s DSLR stills).
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EMBREE_PACKET_LIMIT = 58.0  # Mrays/s, 2 cores, 960×540, C++ 16-ray packets (shared/reference/projection-engines.md)


def original_pipeline(scan, frames, cam, grid: tuple[int, int], workdir: Path) -> float:
    """SceneGraphLoc's scan3r_obj_projector + scan3r_obj_img_associate, reduced to their work."""
    import cv2
    import open3d as o3d

    t0 = time.perf_counter()
    mesh = scan.mesh()
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.points),
                                       o3d.utility.Vector3iVector(mesh.faces))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    K, w, h = cam.K, cam.width, cam.height
    obj_ids = mesh.instance.astype(np.int32)
    maps = {}
    for f in frames:
        rays = rc.create_rays_pinhole(intrinsic_matrix=o3d.core.Tensor(K), extrinsic_matrix=o3d.core.Tensor(
            np.linalg.inv(f.pose)), width_px=w, height_px=h)
        hit = rc.cast_rays(rays)["primitive_ids"].numpy()
        valid = hit < len(mesh.faces)
        ids = np.zeros(hit.shape, np.int32)
        ids[valid] = obj_ids[mesh.faces[hit[valid]][:, 0]]  # first vertex of the hit triangle
        cv2.imwrite(str(workdir / f"frame-{f.index:06d}.jpg"), ids)  # lossy, as the original
        maps[f.index] = ids
    with open(workdir / "obj_id.pkl", "wb") as fh:
        pickle.dump(maps, fh)
    annos = {}
    for f in frames:
        ids = cv2.imread(str(workdir / f"frame-{f.index:06d}.jpg"), cv2.IMREAD_UNCHANGED)
        rows, cols = grid
        out = np.zeros((rows, cols), np.int32)
        ph, pw = h / rows, w / cols
        for r in range(rows):
            for c in range(cols):
                patch = ids[round(r * ph):round((r + 1) * ph), round(c * pw):round((c + 1) * pw)]
                u, n = np.unique(patch, return_counts=True)
                k = np.argmax(n)
                out[r, c] = u[k] if n[k] > 0.2 * patch.size else 0
        annos[f.index] = out
    with open(workdir / "patch_anno.pkl", "wb") as fh:
        pickle.dump(annos, fh)
    return time.perf_counter() - t0


DATASETS = ("3rscan", "scannet", "scannetpp", "scannetpp-dslr")


def end_to_end(dataset: str, frames: int, detail: float, tmp: Path) -> tuple[int, str, float, float]:
    """(triangles, resolution, Mpix, seconds) of ``sgprep project`` (warm, recomputing) on one generated scan."""
    from sgprep.config import SampleConfig, load_config
    from sgprep.datasets import open_dataset
    from sgprep.products.project import run
    from sgprep.sample import write_sample

    cfg = load_config(dataset, root=str(tmp / dataset), out=str(tmp / f"out-{dataset}"), **{"project.frame_step": 1})
    write_sample(dataset, tmp / dataset, SampleConfig(rooms=1, rescans=0, frames=frames, seed=11, detail=detail,
                                                                stills=frames))
    ds = open_dataset(dataset, tmp / dataset)
    scan = ds.scan(ds.scan_ids()[0])
    cam = scan.cameras()[0]
    cam = cam if cfg.project.resolution is None else cam.scaled(*cfg.project.resolution)
    mpix = len(scan.frame_indices()) * cam.width * cam.height / 1e6
    run(cfg)  # warm-up: numba loads its cache once per process
    t0 = time.perf_counter()
    run(cfg, force=True)
    return len(scan.mesh().faces), f"{cam.width}×{cam.height}", mpix, time.perf_counter() - t0


def compare(frames: int, detail: float) -> None:
    """Every dataset's end-to-end ``project`` throughput in one table."""
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for dataset in DATASETS:
            print(f"generating and projecting a {dataset} scan ({frames} frames, detail {detail}) …", flush=True)
            rows.append((dataset, *end_to_end(dataset, frames, detail, Path(tmp))))
    print(f"\n{'dataset':<15} {'triangles':>10} {'labelled at':>12} {'Mpix':>7} {'s':>7} {'Mpix/s':>7}")
    for dataset, faces, res, mpix, seconds in rows:
        print(f"{dataset:<15} {faces:>10,} {res:>12} {mpix:7.1f} {seconds:7.2f} {mpix / seconds:7.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", choices=DATASETS, default="3rscan")
    ap.add_argument("--compare", action="store_true", help="only end-to-end Mpix/s of every dataset, side by side")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--detail", type=float, default=17.0)
    ap.add_argument("--skip-original", action="store_true", help="leave out the original pipeline's row")
    args = ap.parse_args()
    if args.compare:
        return compare(args.frames, args.detail)

    import numba
    from threadpoolctl import threadpool_limits

    from sgprep.config import load_config
    from sgprep.datasets import open_dataset
    from sgprep.geometry.engines import make_engine
    from sgprep.products.project import run
    from sgprep.config import SampleConfig
    from sgprep.sample import write_sample

    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = load_config(args.dataset, root=str(tmp / "data"), out=str(tmp / "out"), **{"project.frame_step": 1})
        print(f"generating a {args.dataset} scan: {args.frames} frames, detail {args.detail} …", flush=True)
        write_sample(args.dataset, tmp / "data", SampleConfig(rooms=1, rescans=0, frames=args.frames, seed=11,
                                                              detail=args.detail))
        ds = open_dataset(args.dataset, tmp / "data")
        scan = ds.scan(ds.scan_ids()[0])
        mesh, frames = scan.mesh(), list(scan.frames())
        cam = scan.cameras()[0]
        if cfg.project.resolution is not None:
            cam = cam.scaled(*cfg.project.resolution)
        mpix = len(frames) * cam.width * cam.height / 1e6
        print(f"scan: {len(mesh.faces):,} triangles, {len(frames)} frames at {cam.width}×{cam.height}, "
              f"{mpix:.1f} Mpix; {cores} cores\n")
        rows = []
        with threadpool_limits(1):
            numba.set_num_threads(min(cores, numba.config.NUMBA_NUM_THREADS))
            for name in ("zbuffer", "embree"):
                engine = make_engine(name, mesh.points, mesh.faces, threads=cores)
                engine.render(cam, frames[0].pose)  # JIT / first-call costs out of the timing
                t0 = time.perf_counter()
                for f in frames:
                    engine.render(cam, f.pose)
                rows.append((f"raw engine: {name} ({cores} threads)", time.perf_counter() - t0))
        run(cfg)  # warm-up: numba loads its cache once per process
        t0 = time.perf_counter()
        run(cfg, force=True)  # recompute: a plain rerun keeps the complete scans
        e2e = time.perf_counter() - t0
        rows.append(("sgprep project end to end (zbuffer, all products, Parquet)", e2e))
        t0 = time.perf_counter()
        run(cfg)
        rows.append(("sgprep project rerun, nothing changed (resume check only)", time.perf_counter() - t0))
        try:
            if not args.skip_original:
                work = tmp / "orig"
                work.mkdir()
                rows.append(("original pipeline (Open3D + JPEG + np.unique + pickles)",
                             original_pipeline(scan, frames, cam, tuple(cfg.project.patch_grid), work)))
        except ImportError as err:
            print(f"original pipeline skipped: {err}")
        child = subprocess.Popen([sys.executable, "-m", "sgprep", "project", "--dataset", args.dataset, "--root",
                                  str(tmp / "data"), "--out", str(tmp / "rss")], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(child.pid, 0)  # this child's own peak (RUSAGE_CHILDREN is the max of all)
        child.returncode = os.waitstatus_to_exitcode(status)
        if child.returncode:
            raise SystemExit(f"sgprep project failed in the RSS run (exit {child.returncode})")
        peak = usage.ru_maxrss / 1024  # kB on Linux
        width = max(len(r[0]) for r in rows)
        print(f"{'path':<{width}}  {'s':>7}  {'Mpix/s':>7}  {'vs original':>11}  {'vs packet limit':>15}")
        orig = next((t for name, t in rows if name.startswith("original")), None)
        for name, t in rows:
            speed = mpix / t
            ratio = f"{orig / t:10.1f}×" if orig else "        n/a"
            print(f"{name:<{width}}  {t:7.2f}  {speed:7.1f}  {ratio}  {speed / EMBREE_PACKET_LIMIT:14.2f}×")
        print(f"\npeak RSS of `sgprep project` on this scan ({len(mesh.faces):,} triangles, {len(frames)} frames), "
              f"in a subprocess: {peak:.0f} MB")
        print(f"packet limit = {EMBREE_PACKET_LIMIT} Mrays/s (C++ Embree 16-ray packets, 2 cores, from the "
              "engines reference; not measurable from Python)")


if __name__ == "__main__":
    main()
