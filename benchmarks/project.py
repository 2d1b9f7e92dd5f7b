"""Projection speed, measured side by side in one run on one generated scan.

Prints raw engine throughput (zbuffer, embree), sgprep's end-to-end ``project`` throughput, and a
re-implementation of SceneGraphLoc's original pipeline on the same scan (Open3D raycast per frame,
id maps written as JPEG images plus a pickle, per-patch ``np.unique`` loops, pickled patch labels).

    python benchmarks/project.py [--frames 100] [--detail 17]   # ~200k triangles at detail 17

Needs open3d for the original pipeline (``pip install open3d``; on Debian also ``libusb-1.0-0``);
without it that row is skipped. Mpix/s = projected pixels per second (frames × 960 × 540).
"""

from __future__ import annotations

import argparse
import os
import pickle
import tempfile
import time
from pathlib import Path

import numpy as np

EMBREE_PACKET_LIMIT = 58.0  # Mrays/s, 2 cores, 960×540, C++ 16-ray packets (shared/reference/projection-engines.md)


def original_pipeline(scan, frames, workdir: Path) -> float:
    """SceneGraphLoc's scan3r_obj_projector + scan3r_obj_img_associate, reduced to their work."""
    import cv2
    import open3d as o3d

    t0 = time.perf_counter()
    mesh = scan.mesh()
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.points),
                                       o3d.utility.Vector3iVector(mesh.faces))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    info = scan.info()
    K = info.color_camera.K
    w, h = info.color_camera.width, info.color_camera.height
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
        out = np.zeros((9, 16), np.int32)
        ph, pw = h / 9, w / 16
        for r in range(9):
            for c in range(16):
                patch = ids[round(r * ph):round((r + 1) * ph), round(c * pw):round((c + 1) * pw)]
                u, n = np.unique(patch, return_counts=True)
                k = np.argmax(n)
                out[r, c] = u[k] if n[k] > 0.2 * patch.size else 0
        annos[f.index] = out
    with open(workdir / "patch_anno.pkl", "wb") as fh:
        pickle.dump(annos, fh)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--detail", type=float, default=17.0)
    args = ap.parse_args()

    import numba
    from threadpoolctl import threadpool_limits

    from sgprep.config import load_config
    from sgprep.geometry.engines import make_engine
    from sgprep.products.project import run
    from sgprep.datasets.rscan import RScan
    from sgprep.sample import write_rscan

    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(f"generating a scan: {args.frames} frames at 960×540, detail {args.detail} …", flush=True)
        write_rscan(tmp / "data", rooms=1, rescans=0, frames=args.frames, seed=11, detail=args.detail)
        ds = RScan(tmp / "data")
        scan = ds.scan(ds.scan_ids()[0])
        mesh, info = scan.mesh(), scan.info()
        frames = list(scan.frames())
        cam = info.color_camera
        mpix = len(frames) * cam.width * cam.height / 1e6
        print(f"scan: {len(mesh.faces):,} triangles, {len(frames)} frames, {mpix:.1f} Mpix; {cores} cores\n")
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
        cfg = load_config("3rscan", root=str(tmp / "data"), out=str(tmp / "out"))
        run(cfg)  # warm-up: numba loads its cache once per process
        t0 = time.perf_counter()
        run(cfg, force=True)  # recompute: a plain rerun keeps the complete scans
        e2e = time.perf_counter() - t0
        rows.append(("sgprep project end to end (zbuffer, all products, Parquet)", e2e))
        t0 = time.perf_counter()
        run(cfg)
        rows.append(("sgprep project rerun, nothing changed (resume check only)", time.perf_counter() - t0))
        try:
            work = tmp / "orig"
            work.mkdir()
            rows.append(("original pipeline (Open3D + JPEG + np.unique + pickles)", original_pipeline(scan, frames, work)))
        except ImportError as err:
            print(f"original pipeline skipped: {err}")
        width = max(len(r[0]) for r in rows)
        print(f"{'path':<{width}}  {'s':>7}  {'Mpix/s':>7}  {'vs original':>11}  {'vs packet limit':>15}")
        orig = next((t for name, t in rows if name.startswith("original")), None)
        for name, t in rows:
            speed = mpix / t
            ratio = f"{orig / t:10.1f}×" if orig else "        n/a"
            print(f"{name:<{width}}  {t:7.2f}  {speed:7.1f}  {ratio}  {speed / EMBREE_PACKET_LIMIT:14.2f}×")
        print(f"\npacket limit = {EMBREE_PACKET_LIMIT} Mrays/s (C++ Embree 16-ray packets, 2 cores, from the "
              "engines reference; not measurable from Python)")


if __name__ == "__main__":
    main()
