"""Projection engines: the first-hit triangle of every pixel centre, by raycasting or z-buffer.

Both engines take a mesh once per scan and then render (face index, camera-z depth) maps per
camera and pose; they agree on the instance id of every pixel except ties on shared triangle
edges (tested). ``zbuffer`` is the default: it is the faster one on CPUs (benchmarks/project.py).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from sgprep.geometry.camera import Camera

ENGINES = ("zbuffer", "embree")


class ZBufferEngine:
    """The numba z-buffer of :mod:`sgprep.geometry.raster` (threads: numba's, set with ``numba.set_num_threads``)."""

    name = "zbuffer"

    def __init__(self, points: np.ndarray, faces: np.ndarray, threads: int = 1):
        from sgprep.geometry import raster

        self._raster = raster
        self.points = np.ascontiguousarray(points, np.float64)
        self.faces = np.ascontiguousarray(faces, np.int32)

    def render(self, camera: Camera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) int32 face index (−1 = miss) and (H, W) float32 camera-z depth in metres (0 = miss)."""
        tris = self._raster.screen_triangles(self.points, self.faces, camera.K, pose, camera.width, camera.height)
        return self._raster.zbuffer(tris, camera.width, camera.height)


class EmbreeEngine:
    """Embree (via embreex) rays through pixel centres; ``threads`` Python threads each cast a slice
    (embreex releases the GIL)."""

    name = "embree"

    def __init__(self, points: np.ndarray, faces: np.ndarray, threads: int = 1):
        try:
            from embreex.mesh_construction import TriangleMesh
            from embreex.rtcore_scene import EmbreeScene
        except ImportError as err:  # pragma: no cover - embreex is a core dependency
            raise ImportError("the embree engine needs embreex: pip install embreex") from err
        self.scene = EmbreeScene(robust=False)
        TriangleMesh(self.scene, np.ascontiguousarray(points, np.float32), np.ascontiguousarray(faces, np.int32))
        self.threads = max(1, threads)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._rays: dict[tuple, np.ndarray] = {}

    def _camera_rays(self, camera: Camera) -> np.ndarray:
        key = (camera.width, camera.height, *camera.K.ravel().tolist())
        if key not in self._rays:
            v, u = np.mgrid[0:camera.height, 0:camera.width]
            self._rays = {key: np.stack([(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy,
                                         np.ones(u.size)], 1)}
        return self._rays[key]

    def render(self, camera: Camera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) int32 face index (−1 = miss) and (H, W) float32 camera-z depth in metres (0 = miss)."""
        d_cam = self._camera_rays(camera)
        r = pose[:3, :3]
        # Broadcasting, not a BLAS matmul: a GEMM here wakes OpenBLAS threads that steal the other core.
        d = (d_cam[:, :1] * r[:, 0] + d_cam[:, 1:2] * r[:, 1] + d_cam[:, 2:] * r[:, 2]).astype(np.float32)
        o = np.empty_like(d)
        o[:] = pose[:3, 3]
        chunks = np.array_split(np.arange(len(d)), self.threads)

        def cast(idx):
            hit = self.scene.run(o[idx[0]:idx[-1] + 1], d[idx[0]:idx[-1] + 1], output=True)
            return hit["primID"], hit["tfar"]

        parts = list(self._pool.map(cast, chunks)) if self._pool else [cast(chunks[0])]
        face = np.concatenate([p[0] for p in parts]).astype(np.int32)
        depth = np.concatenate([p[1] for p in parts])
        depth[face < 0] = 0.0  # d has z = 1 in camera coordinates, so tfar is the camera-z depth
        return face.reshape(camera.height, camera.width), depth.reshape(camera.height, camera.width)


def make_engine(name: str, points: np.ndarray, faces: np.ndarray, threads: int = 1):
    """An engine over one mesh: ``name`` in :data:`ENGINES`; points (V, 3) metres, faces (F, 3)."""
    if name == "zbuffer":
        return ZBufferEngine(points, faces, threads)
    if name == "embree":
        return EmbreeEngine(points, faces, threads)
    raise ValueError(f"unknown engine '{name}', use one of {ENGINES}")
