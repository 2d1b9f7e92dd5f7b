"""Projection engines: the first-hit triangle of every pixel centre, by raycasting or z-buffer.

Both engines take a mesh once per scan and then render (face index, camera-z depth) maps per
camera and pose; they agree on the instance id of every pixel except ties on shared triangle
edges (tested), and both are watertight: a ray exactly through an edge or vertex shared by
triangles hits one of them (tested). ``zbuffer`` is the default: it is the faster one on CPUs
(benchmarks/project.py).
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
    (embreex releases the GIL).

    Watertight in two steps (tests/test_engines.py probes rays exactly through shared edges and
    vertices). Embree's default traversal and intersection let such rays slip through between
    neighbouring triangles, so the scene is built in robust mode (``RTC_SCENE_FLAG_ROBUST``), which
    closes the edges. It still leaves cracks a few ulps wide at shared vertices (Embree issues #181,
    #188), where the ray sees whatever lies behind the surface, or nothing. Such a pixel is deeper than
    each of its 8 neighbours (a miss counting as infinitely deep), so exactly those pixels are cast
    again through four points :data:`CRACK_NUDGE` px from their centre, and take the nearest of those
    hits where it is nearer: a real hole or gap wider than the nudge is still seen through.
    """

    name = "embree"

    def __init__(self, points: np.ndarray, faces: np.ndarray, threads: int = 1):
        try:
            from embreex.mesh_construction import TriangleMesh
            from embreex.rtcore_scene import EmbreeScene
        except ImportError as err:  # pragma: no cover - embreex is a core dependency
            raise ImportError("the embree engine needs embreex: pip install embreex") from err
        self.scene = EmbreeScene(robust=True)
        TriangleMesh(self.scene, np.ascontiguousarray(points, np.float32), np.ascontiguousarray(faces, np.int32))
        self.threads = max(1, threads)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._rays: dict[tuple, np.ndarray] = {}

    def _camera_rays(self, camera: Camera) -> np.ndarray:
        key = (camera.width, camera.height, *camera.K.ravel().tolist())
        if key not in self._rays:
            self._rays = {key: camera.rays()}
        return self._rays[key]

    def _cast(self, origin: np.ndarray, d: np.ndarray, threads: int) -> tuple[np.ndarray, np.ndarray]:
        """(N,) int32 face (−1 = miss) and (N,) float32 ray parameter of (N, 3) float32 rays from one origin."""
        o = np.empty_like(d)
        o[:] = origin
        chunks = np.array_split(np.arange(len(d)), threads)

        def cast(idx):
            hit = self.scene.run(o[idx[0]:idx[-1] + 1], d[idx[0]:idx[-1] + 1], output=True)
            return hit["primID"], hit["tfar"]

        parts = list(self._pool.map(cast, chunks)) if threads > 1 else [cast(chunks[0])]
        return np.concatenate([p[0] for p in parts]).astype(np.int32), np.concatenate([p[1] for p in parts])

    def render(self, camera: Camera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) int32 face index (−1 = miss) and (H, W) float32 camera-z depth in metres (0 = miss)."""
        d = world_directions(self._camera_rays(camera), pose).astype(np.float32)
        face, depth = self._cast(pose[:3, 3], d, self.threads)
        # d has z = 1 in camera coordinates, so tfar is the camera-z depth
        face, depth = face.reshape(camera.height, camera.width), depth.reshape(camera.height, camera.width)
        self._close_cracks(camera, pose, face, depth)
        depth[face < 0] = 0.0
        return face, depth

    def _close_cracks(self, camera: Camera, pose: np.ndarray, face: np.ndarray, depth: np.ndarray) -> None:
        """Recast, in place, the pixels deeper than each of their 8 neighbours (see the class docs)."""
        far = np.where(face >= 0, depth, np.inf)
        v, u = np.nonzero(deeper_than_neighbours(far))
        if not len(v):
            return
        nudge = CRACK_NUDGE * np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]])
        d_cam = camera.rays((u[:, None] + nudge[:, 0]).ravel(), (v[:, None] + nudge[:, 1]).ravel())
        f, t = self._cast(pose[:3, 3], world_directions(d_cam, pose).astype(np.float32), 1)
        t = np.where(f >= 0, t, np.inf).reshape(-1, 4)
        best = np.argmin(t, 1)
        nearest, rows = t[np.arange(len(v)), best], np.arange(len(v)) * 4 + best
        closer = nearest < far[v, u]
        face[v[closer], u[closer]] = f[rows[closer]]
        depth[v[closer], u[closer]] = nearest[closer]


#: How far (pixels) from a crack's centre its four rays are cast again: above the float32 rounding of a
#: ray's direction (≈6e-8 of its length: ≈1e-4 px at a focal length of 1,000 px), far below anything
#: an image resolves.
CRACK_NUDGE = 1e-3


def world_directions(d_cam: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) world directions of (N, 3) camera-frame ones under a (4, 4) camera-to-world pose."""
    r = pose[:3, :3]
    # Broadcasting, not a BLAS matmul: a GEMM here wakes OpenBLAS threads that steal the other core.
    return d_cam[:, :1] * r[:, 0] + d_cam[:, 1:2] * r[:, 1] + d_cam[:, 2:] * r[:, 2]


def deeper_than_neighbours(far: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels of an (H, W) depth map (``inf`` = miss) deeper than each of their 8
    neighbours, none of which misses; the image's border pixels never are."""
    h, w = far.shape
    p = np.pad(far, 1, constant_values=np.inf)
    out = np.ones((h, w), bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                out &= far > p[dy:dy + h, dx:dx + w]
    return out


def make_engine(name: str, points: np.ndarray, faces: np.ndarray, threads: int = 1):
    """An engine over one mesh: ``name`` in :data:`ENGINES`; points (V, 3) metres, faces (F, 3)."""
    if name == "zbuffer":
        return ZBufferEngine(points, faces, threads)
    if name == "embree":
        return EmbreeEngine(points, faces, threads)
    raise ValueError(f"unknown engine '{name}', use one of {ENGINES}")
