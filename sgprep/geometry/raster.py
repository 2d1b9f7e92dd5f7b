"""An exact CPU z-buffer (numba): triangles rasterized at pixel centres, perspective-correct depth.

It samples exactly the points a ray caster shoots its rays through (pixel (u, v) ↔ ``K⁻¹ (u, v, 1)``,
see :mod:`sgprep.geometry.camera`), so it returns the same first-hit triangle as Embree everywhere except
on shared triangle edges, where the two break ties differently. Triangles crossing the near plane
are clipped, triangles outside the image culled. Rows are split into bands that run in parallel.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

NEAR = 0.01  # metres; geometry closer to the camera than this is clipped


@njit(cache=True, nogil=True)
def _emit(out, n, f, x0, y0, z0, x1, y1, z1, x2, y2, z2, fx, fy, cx, cy, width, height):
    """Project one camera-space triangle (all z ≥ near) and append it if it touches the image."""
    u0, v0 = fx * x0 / z0 + cx, fy * y0 / z0 + cy
    u1, v1 = fx * x1 / z1 + cx, fy * y1 / z1 + cy
    u2, v2 = fx * x2 / z2 + cx, fy * y2 / z2 + cy
    umin, umax = min(u0, u1, u2), max(u0, u1, u2)
    vmin, vmax = min(v0, v1, v2), max(v0, v1, v2)
    if umax < 0 or vmax < 0 or umin > width - 1 or vmin > height - 1:
        return n
    area = (u1 - u0) * (v2 - v0) - (v1 - v0) * (u2 - u0)
    if area == 0.0:
        return n
    out[n, 0], out[n, 1], out[n, 2] = u0, v0, 1.0 / z0
    out[n, 3], out[n, 4], out[n, 5] = u1, v1, 1.0 / z1
    out[n, 6], out[n, 7], out[n, 8] = u2, v2, 1.0 / z2
    out[n, 9] = f
    return n + 1


@njit(cache=True, nogil=True)
def _project(points, faces, rot, trans, fx, fy, cx, cy, width, height, near):
    """Screen-space triangles: (N, 10) rows ``u0 v0 1/z0 u1 v1 1/z1 u2 v2 1/z2 face``."""
    nv = points.shape[0]
    cam = np.empty((nv, 3))
    for i in range(nv):  # world → camera: Rᵀ (p − t)
        px, py, pz = points[i, 0] - trans[0], points[i, 1] - trans[1], points[i, 2] - trans[2]
        for k in range(3):
            cam[i, k] = rot[0, k] * px + rot[1, k] * py + rot[2, k] * pz
    out = np.empty((2 * faces.shape[0] + 1, 10))
    n = 0
    poly = np.empty((4, 3))
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        za, zb, zc = cam[a, 2], cam[b, 2], cam[c, 2]
        if za < near and zb < near and zc < near:
            continue
        if za >= near and zb >= near and zc >= near:
            n = _emit(out, n, f, cam[a, 0], cam[a, 1], za, cam[b, 0], cam[b, 1], zb, cam[c, 0], cam[c, 1], zc,
                      fx, fy, cx, cy, width, height)
            continue
        # Sutherland–Hodgman against z = near: a triangle becomes a triangle or a quad.
        m = 0
        idx = (a, b, c)
        for k in range(3):
            p, q = idx[k], idx[(k + 1) % 3]
            zp, zq = cam[p, 2], cam[q, 2]
            if zp >= near:
                poly[m, 0], poly[m, 1], poly[m, 2] = cam[p, 0], cam[p, 1], zp
                m += 1
            if (zp >= near) != (zq >= near):
                t = (near - zp) / (zq - zp)
                poly[m, 0] = cam[p, 0] + t * (cam[q, 0] - cam[p, 0])
                poly[m, 1] = cam[p, 1] + t * (cam[q, 1] - cam[p, 1])
                poly[m, 2] = near
                m += 1
        for k in range(1, m - 1):
            n = _emit(out, n, f, poly[0, 0], poly[0, 1], poly[0, 2], poly[k, 0], poly[k, 1], poly[k, 2],
                      poly[k + 1, 0], poly[k + 1, 1], poly[k + 1, 2], fx, fy, cx, cy, width, height)
    return out[:n]


@njit(cache=True, inline="always")
def _edge(ax, ay, bx, by, px, py):
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


@njit(cache=True, inline="always")
def _barycentric(u0, v0, u1, v1, u2, v2, inv_area, x, y):
    """Barycentric coordinates of pixel centre (x, y); all ≥ 0 inside or on the edges."""
    b0 = _edge(u1, v1, u2, v2, x, y) * inv_area
    b1 = _edge(u2, v2, u0, v0, x, y) * inv_area
    return b0, b1, 1.0 - b0 - b1


@njit(cache=True, nogil=True)
def _raster_band(tris, order, row0, row1, width, face_out, iz_out):
    for t in order:
        u0, v0, w0 = tris[t, 0], tris[t, 1], tris[t, 2]
        u1, v1, w1 = tris[t, 3], tris[t, 4], tris[t, 5]
        u2, v2, w2 = tris[t, 6], tris[t, 7], tris[t, 8]
        ys = max(row0, int(np.ceil(min(v0, v1, v2))))
        ye = min(row1 - 1, int(np.floor(max(v0, v1, v2))))
        xs = max(0, int(np.ceil(min(u0, u1, u2))))
        xe = min(width - 1, int(np.floor(max(u0, u1, u2))))
        inv = 1.0 / _edge(u0, v0, u1, v1, u2, v2)
        f = int(tris[t, 9])
        for y in range(ys, ye + 1):
            for x in range(xs, xe + 1):
                b0, b1, b2 = _barycentric(u0, v0, u1, v1, u2, v2, inv, x, y)
                if b0 < 0.0 or b1 < 0.0 or b2 < 0.0:
                    continue
                iz = b0 * w0 + b1 * w1 + b2 * w2  # 1/z is affine in screen space
                if iz > iz_out[y, x]:
                    iz_out[y, x] = iz
                    face_out[y, x] = f


@njit(cache=True, nogil=True)
def _bin_rows(tris, height, bands):
    """CSR lists of the triangles overlapping each band of rows (triangle order kept)."""
    first = np.empty(tris.shape[0], np.int64)
    last = np.empty(tris.shape[0], np.int64)
    counts = np.zeros(bands + 1, np.int64)
    for t in range(tris.shape[0]):
        ys = max(0, int(np.ceil(min(tris[t, 1], tris[t, 4], tris[t, 7]))))
        ye = min(height - 1, int(np.floor(max(tris[t, 1], tris[t, 4], tris[t, 7]))))
        # band b holds rows [b·H//B, (b+1)·H//B); the band of row y is ((y+1)·B − 1)//H
        first[t], last[t] = ((ys + 1) * bands - 1) // height, ((ye + 1) * bands - 1) // height
        if ys > ye:  # covers no pixel-centre row
            first[t], last[t] = 1, 0
        for b in range(first[t], last[t] + 1):
            counts[b + 1] += 1
    offsets = np.cumsum(counts)
    items = np.empty(offsets[-1], np.int64)
    fill = offsets[:-1].copy()
    for t in range(tris.shape[0]):
        for b in range(first[t], last[t] + 1):
            items[fill[b]] = t
            fill[b] += 1
    return offsets, items


@njit(cache=True, nogil=True)
def _zbuffer_serial(tris, width, height):
    face = np.full((height, width), -1, np.int32)
    iz = np.zeros((height, width))
    _raster_band(tris, np.arange(tris.shape[0]), 0, height, width, face, iz)
    return face, iz


@njit(cache=True, parallel=True)
def _zbuffer(tris, width, height, threads):
    face = np.full((height, width), -1, np.int32)
    iz = np.zeros((height, width))
    # Thin bands dealt round-robin: floors and ceilings cost differently, so contiguous halves would not balance.
    bands = 8 * threads
    offsets, items = _bin_rows(tris, height, bands)
    for t in prange(threads):
        for b in range(t, bands, threads):
            _raster_band(tris, items[offsets[b]:offsets[b + 1]], b * height // bands, (b + 1) * height // bands,
                         width, face, iz)
    return face, iz


@njit(cache=True, nogil=True)
def _visibility(tris, tri_object, n_objects, ax, bx, ay, by, width, height):
    """Per object: pixels visible (z-buffered) and pixels covered with nothing in front, on a camera
    whose pixels are an affine map of the triangles' (``u' = ax·u + bx``, ``v' = ay·v + by``).

    Triangles must come grouped by object, so the no-occlusion count sees each object's pixel once.
    """
    stamp = np.full((height, width), -1, np.int64)
    owner = np.full((height, width), -1, np.int64)
    iz_buf = np.zeros((height, width))
    cover = np.zeros(n_objects, np.int64)
    seen = np.zeros(n_objects, np.int64)
    for t in range(tris.shape[0]):
        u0, v0, w0 = ax * tris[t, 0] + bx, ay * tris[t, 1] + by, tris[t, 2]
        u1, v1, w1 = ax * tris[t, 3] + bx, ay * tris[t, 4] + by, tris[t, 5]
        u2, v2, w2 = ax * tris[t, 6] + bx, ay * tris[t, 7] + by, tris[t, 8]
        o = tri_object[t]
        ys, ye = max(0, int(np.ceil(min(v0, v1, v2)))), min(height - 1, int(np.floor(max(v0, v1, v2))))
        xs, xe = max(0, int(np.ceil(min(u0, u1, u2)))), min(width - 1, int(np.floor(max(u0, u1, u2))))
        area = _edge(u0, v0, u1, v1, u2, v2)
        if area == 0.0:
            continue
        inv = 1.0 / area
        for y in range(ys, ye + 1):
            for x in range(xs, xe + 1):
                b0, b1, b2 = _barycentric(u0, v0, u1, v1, u2, v2, inv, x, y)
                if b0 < 0.0 or b1 < 0.0 or b2 < 0.0:
                    continue
                if stamp[y, x] != o:
                    stamp[y, x] = o
                    cover[o] += 1
                iz = b0 * w0 + b1 * w1 + b2 * w2
                if iz > iz_buf[y, x]:
                    iz_buf[y, x] = iz
                    owner[y, x] = o
    for y in range(height):
        for x in range(width):
            if owner[y, x] >= 0:
                seen[owner[y, x]] += 1
    return seen, cover


def screen_triangles(points: np.ndarray, faces: np.ndarray, K: np.ndarray, pose: np.ndarray, width: int,
                     height: int, near: float = NEAR) -> np.ndarray:
    """Clip, cull and project triangles for one camera.

    Args:
        points: (V, 3) float64 world vertices.  faces: (F, 3) int32.
        K: (3, 3) intrinsics.  pose: (4, 4) camera-to-world.
    Returns:
        (N, 10) float64 rows ``u0 v0 1/z0 u1 v1 1/z1 u2 v2 1/z2 face``, in face order.
    """
    return _project(points, faces, np.ascontiguousarray(pose[:3, :3]), np.ascontiguousarray(pose[:3, 3]),
                    K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height, near)


def zbuffer(tris: np.ndarray, width: int, height: int, parallel: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize :func:`screen_triangles` output: (H, W) int32 face (−1 = miss), (H, W) float32 z (0 = miss).

    ``parallel`` splits rows over numba's threads; pass False when the caller runs several frames
    in threads of its own (the serial kernel releases the GIL).
    """
    threads = numba.get_num_threads()
    face, iz = _zbuffer(tris, width, height, threads) if parallel and threads > 1 else \
        _zbuffer_serial(tris, width, height)
    depth = np.zeros((height, width), np.float32)
    np.divide(1.0, iz, out=depth, where=iz > 0, casting="unsafe")
    return face, depth


def visibility(tris: np.ndarray, tri_object: np.ndarray, n_objects: int, src, dst) -> tuple[np.ndarray, np.ndarray]:
    """Occlusion-aware visibility counts on camera ``dst`` from :func:`screen_triangles` made for ``src``.

    ``dst`` is another pinhole at the same pose (e.g. ``src.scaled(...)``): pixels map affinely,
    ``u_dst = fx_dst (u_src − cx_src)/fx_src + cx_dst``, which is exact. ``dst``'s view must lie
    within ``src``'s (triangles culled for ``src`` are gone).

    Args:
        tri_object: (N,) int64 object of each triangle row; rows must be grouped by object.
    Returns:
        (seen, cover): (n_objects,) pixels visible, and pixels covered if nothing were in front.
    """
    ax, ay = dst.fx / src.fx, dst.fy / src.fy
    return _visibility(tris, tri_object, n_objects, ax, dst.cx - ax * src.cx, ay, dst.cy - ay * src.cy,
                       dst.width, dst.height)
