"""Independent geometry used by the tests to judge frames against meshes."""

import numpy as np


def point_triangle_distance(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(N,) distance of each of (N, 3) points to the nearest of (F, 3, 3) triangles (brute force, chunked)."""
    out = np.full(len(points), np.inf)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    for i, p in enumerate(points):
        d_plane = ((p - a) * n).sum(1)
        q = p - d_plane[:, None] * n  # projection onto each plane
        inside = np.ones(len(tri), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, q - u) * n).sum(1) >= -1e-9
        d = np.where(inside, np.abs(d_plane), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):  # distance to edges for projections outside
            e = v - u
            t = np.clip(((p - u) * e).sum(1) / np.maximum((e * e).sum(1), 1e-12), 0, 1)
            d = np.minimum(d, np.linalg.norm(p - (u + t[:, None] * e), axis=1))
        out[i] = d.min()
    return out


def backproject(depth_mm: np.ndarray, K: np.ndarray, pose: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World points of (N, 2) integer (u, v) pixels of a depth image, OpenCV pinhole, camera-to-world pose."""
    u, v = pixels[:, 0], pixels[:, 1]
    z = depth_mm[v, u] / 1000.0
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return cam @ pose[:3, :3].T + pose[:3, 3]
