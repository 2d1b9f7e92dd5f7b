"""Colour and depth frames raycast from a room mesh with Embree, so images agree with the geometry."""

from __future__ import annotations

import numpy as np

from sgprep.geometry.camera import Camera
from sgprep.geometry.engines import world_directions
from sgprep.geometry.fisheye import Fisheye
from sgprep.sample.room import RoomMesh

BACKGROUND = np.array([18, 18, 22], np.uint8)
_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


class Renderer:
    """Raycasts a :class:`RoomMesh`: first-hit face, camera-z depth and a shaded colour per pixel."""

    def __init__(self, mesh: RoomMesh):
        from embreex.mesh_construction import TriangleMesh
        from embreex.rtcore_scene import EmbreeScene

        self.mesh = mesh
        # Embree's fast mode, as sample_data/ was made: its rare 1-pixel crack (docs/products.md) is a
        # sensor dropout in these frames, not a label.
        self.scene = EmbreeScene(robust=False)
        TriangleMesh(self.scene, mesh.vertices.astype(np.float32), mesh.faces)
        first = mesh.faces[:, 0]
        self.face_rgb = mesh.rgb[first].astype(np.float32)
        self.face_material = mesh.material[first]
        self.face_instance = mesh.instance[first]
        self._rays = (None, None)  # (camera, its rays): a fisheye's take a Newton solve per pixel

    def _camera_rays(self, camera) -> np.ndarray:
        if self._rays[0] is not camera:
            self._rays = (camera, camera.rays())
        return self._rays[1]

    def cast(self, camera: Camera | Fisheye, pose: np.ndarray):
        """Per pixel (row-major): face index (−1 = miss), camera-z depth in metres, world hit point,
        unit geometric normal, for a pinhole or fisheye ``camera``."""
        d = world_directions(self._camera_rays(camera), pose)
        origins = np.broadcast_to(pose[:3, 3].astype(np.float32), d.shape)
        hit = self.scene.run(np.ascontiguousarray(origins), d.astype(np.float32), output=True)
        face, t = hit["primID"], hit["tfar"].astype(np.float64)
        t[face < 0] = 0.0
        n = hit["Ng"].astype(np.float64)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return face, t, pose[:3, 3] + d * t[:, None], n, d

    def color(self, camera: Camera | Fisheye, pose: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB: per-object colour, a material pattern and Lambert + headlight shading."""
        return self.color_and_instances(camera, pose)[0]

    def color_and_instances(self, camera: Camera | Fisheye, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB (:meth:`color`) and (H, W) int64 instance ids (:meth:`instances`) of one cast."""
        face, _, p, n, d = self.cast(camera, pose)
        hit = face >= 0
        f = face[hit]
        view = d[hit] / np.linalg.norm(d[hit], axis=1, keepdims=True)
        shade = 0.35 + 0.4 * np.abs(n[hit] @ _LIGHT) + 0.3 * np.abs((n[hit] * view).sum(1))
        mat = self.face_material[f]
        q = p[hit]
        stripes = 0.9 + 0.1 * np.sin(q[:, 0] * 40 + q[:, 1] * 40 + 3 * np.sin(q[:, 2] * 9))
        checker = 0.92 + 0.08 * ((np.floor(q * 12).sum(1) % 2) * 2 - 1)
        pattern = np.where(mat == 1, stripes, np.where(mat == 2, checker, 1.0))
        out = np.tile(BACKGROUND, (len(face), 1))
        out[hit] = np.clip(self.face_rgb[f] * (shade * pattern)[:, None], 0, 255).astype(np.uint8)
        ids = np.where(hit, self.face_instance[np.maximum(face, 0)], 0)
        return out.reshape(camera.height, camera.width, 3), ids.reshape(camera.height, camera.width)

    def depth(self, camera: Camera, pose: np.ndarray, shift: float = 1000.0, max_m: float = 8.0) -> np.ndarray:
        """(h, w) uint16 sensor-style depth (1/shift metres; 0 = no return beyond ``max_m`` or a miss)."""
        face, t, *_ = self.cast(camera, pose)
        t[(face < 0) | (t > max_m)] = 0.0
        return np.round(t * shift).astype(np.uint16).reshape(camera.height, camera.width)
