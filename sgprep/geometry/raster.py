"""An exact, watertight CPU z-buffer (numba): triangles rasterized at pixel centres, perspective-correct depth.

It samples exactly the points a ray caster shoots its rays through (pixel (u, v) ↔ ``K⁻¹ (u, v, 1)``,
see :mod:`sgprep.geometry.camera`). Coverage is decided as GPUs decide it:

* **Fixed point.** Screen vertices are snapped to 1/256 px (:data:`SUBPIXEL`) and edge functions are
  evaluated in exact int64 arithmetic; triangles reaching past a guard band of :data:`GUARD` px around
  the image are clipped in camera space first, which bounds every product below 2⁶¹.
* **Top-left fill rule.** A pixel centre exactly on an edge belongs to the triangle for which that
  edge is a top or left edge, so a pixel on an edge shared by two triangles belongs to exactly one of
  them: no holes, no double cover (tests/test_raster.py).
* **Incremental.** Narrow triangles step their edge values across the box by exact integer additions;
  wider ones walk each edge's bound down the rows exactly (quotient and remainder), so every pixel
  taken is one the direct per-pixel test accepts: speed never changes a label.
* **Depth ties.** Coplanar ties go to the lower value written (a face index, or a label when faces are
  sorted by label), whatever the order triangles are drawn in.

Triangles crossing the near plane are clipped (at canonically ordered edges, so two triangles sharing
an edge clip it to the same point), triangles outside the image culled. :func:`render` draws a
frame's labels and its reduced-size visibility pass from one projection (what ``project`` uses);
:func:`zbuffer` draws face ids, its rows split into bands that run in parallel (banded and serial
output are identical). Against Embree (float32, its own tie rules) ids agree everywhere except pixel
centres on or within rounding of an edge.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic

NEAR = 0.01  # metres; geometry closer to the camera than this is clipped
SHIFT = 8
SUBPIXEL = 1 << SHIFT  # vertices snap to 1/SUBPIXEL px
GUARD = float(2 ** 20)  # px beyond the image edges a screen vertex may lie; farther, triangles are clipped
NARROW = 8  # px: narrower bounding boxes test every centre; wider ones walk their edges (both exact)


@intrinsic
def _scalar(typingctx):
    """An empty instruction the compiler must keep where it is, so LLVM leaves the loop it sits in scalar.

    LLVM vectorizes the pixel loops with masked loads and stores (``vmaskmovpd``, ``vpmaskmovd``),
    microcoded on AMD Zen 2, and spans here are a few pixels long: both passes of a frame took 21.7
    against 16.9 ms vectorized and scalar for 3RScan, 12.2 against 10.6 ms for ScanNet (interleaved
    A/B on the benchmark scan, identical outputs).
    """
    def codegen(context, builder, signature, args):
        builder.asm(ir.FunctionType(ir.VoidType(), []), "", "", [], side_effect=True)
        return context.get_dummy_value()
    return types.void(), codegen


@njit(cache=True, inline="always")
def _plane(k, x, y, z, planes):
    """Signed distance-like value of camera point (x, y, z) to clip plane ``k`` (≥ 0 inside)."""
    return planes[k, 0] * x + planes[k, 1] * y + planes[k, 2] * z + planes[k, 3]


@njit(cache=True, inline="always")
def _before(p, q):
    """Whether point ``p`` orders before ``q`` (lexicographic): edges are always clipped from their first point."""
    for k in range(3):
        if p[k] != q[k]:
            return p[k] < q[k]
    return False


@njit(cache=True, nogil=True)
def _clip(poly, m, planes, scratch):
    """Sutherland–Hodgman of the ``m``-gon ``poly`` against every plane; returns the vertex count left."""
    for k in range(planes.shape[0]):
        n = 0
        for i in range(m):
            p, q = poly[i], poly[(i + 1) % m]
            dp, dq = _plane(k, p[0], p[1], p[2], planes), _plane(k, q[0], q[1], q[2], planes)
            if dp >= 0:
                scratch[n, :] = p
                n += 1
            if (dp >= 0) != (dq >= 0):
                a, b, da, db = (p, q, dp, dq) if _before(p, q) else (q, p, dq, dp)
                t = da / (da - db)
                for c in range(3):
                    scratch[n, c] = a[c] + t * (b[c] - a[c])
                if k == 0:
                    scratch[n, 2] = planes[0, 3] * -1.0  # exactly on the near plane
                n += 1
        poly[:n] = scratch[:n]
        m = n
        if m < 3:
            return 0
    return m


@njit(cache=True, inline="always")
def _screen(p, fx, fy, cx, cy):
    """Screen (u, v, 1/z) of camera point ``p`` (z ≥ near)."""
    return fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy, 1.0 / p[2]


#: Outcode bits of a camera-space vertex: behind the near plane, outside the guard band (must clip),
#: and beyond each image border (a triangle with all three vertices beyond one border covers no pixel;
#: behind the near plane, "beyond" is the open side of the border's plane through the camera centre,
#: so triangles beside or behind the camera are culled without clipping them first).
_NEAR, _GUARD, _LEFT, _RIGHT, _TOP, _BOTTOM = 1, 2, 4, 8, 16, 32


@njit(cache=True, nogil=True)
def _vertices(points, rot, trans, fx, fy, cx, cy, width, height, near):
    """Per vertex: camera point, screen (u, v, 1/z) where in front of the near plane, and its outcode."""
    nv = points.shape[0]
    cam, screen = np.empty((nv, 3)), np.empty((nv, 3))
    code = np.zeros(nv, np.int64)
    for i in range(nv):  # world → camera: Rᵀ (p − t)
        px, py, pz = points[i, 0] - trans[0], points[i, 1] - trans[1], points[i, 2] - trans[2]
        for k in range(3):
            cam[i, k] = rot[0, k] * px + rot[1, k] * py + rot[2, k] * pz
        x, y, z = cam[i, 0], cam[i, 1], cam[i, 2]
        if z < near:  # the image borders as planes through the camera centre, which hold for any z
            c = _NEAR
            if fx * x + (cx + 0.5) * z < 0:
                c |= _LEFT
            if fx * x - (width - 0.5 - cx) * z > 0:
                c |= _RIGHT
            if fy * y + (cy + 0.5) * z < 0:
                c |= _TOP
            if fy * y - (height - 0.5 - cy) * z > 0:
                c |= _BOTTOM
            code[i] = c
            continue
        u, v = fx * x / z + cx, fy * y / z + cy
        screen[i, 0], screen[i, 1], screen[i, 2] = u, v, 1.0 / z
        c = 0
        if u < -GUARD or u > width + GUARD or v < -GUARD or v > height + GUARD:
            c |= _GUARD
        if u < -0.5:
            c |= _LEFT
        if u > width - 0.5:
            c |= _RIGHT
        if v < -0.5:
            c |= _TOP
        if v > height - 0.5:
            c |= _BOTTOM
        code[i] = c
    return cam, screen, code


@njit(cache=True, nogil=True)
def _clip_planes(fx, fy, cx, cy, width, height, near):
    """The near plane, then the guard band u ∈ [−G, W + G], v ∈ [−G, H + G], as planes in camera space."""
    return np.array([[0.0, 0.0, 1.0, -near],
                     [fx, 0.0, cx + GUARD, 0.0], [-fx, 0.0, width + GUARD - cx, 0.0],
                     [0.0, fy, cy + GUARD, 0.0], [0.0, -fy, height + GUARD - cy, 0.0]])


@njit(cache=True, nogil=True)
def _project(points, faces, rot, trans, fx, fy, cx, cy, width, height, near):
    """Screen-space triangles: (N, 10) rows ``u0 v0 1/z0 u1 v1 1/z1 u2 v2 1/z2 face``."""
    cam, screen, code = _vertices(points, rot, trans, fx, fy, cx, cy, width, height, near)
    planes = _clip_planes(fx, fy, cx, cy, width, height, near)
    kind = np.zeros(faces.shape[0], np.int8)  # 0: culled, 1: in the guard band as it is, 2: to clip
    rows = 0
    for f in range(faces.shape[0]):
        ca, cb, cc = code[faces[f, 0]], code[faces[f, 1]], code[faces[f, 2]]
        if ca & cb & cc:  # all behind the near plane, or all beyond one image border
            continue
        kind[f] = 1 if ((ca | cb | cc) & (_NEAR | _GUARD)) == 0 else 2
        rows += 1 if kind[f] == 1 else 6  # a clipped face becomes at most 6 triangles
    out = np.empty((rows, 10))
    n = 0
    poly, scratch = np.empty((8, 3)), np.empty((8, 3))
    for f in range(faces.shape[0]):
        if kind[f] == 0:
            continue
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if kind[f] == 1:
            out[n, 0], out[n, 1], out[n, 2] = screen[a, 0], screen[a, 1], screen[a, 2]
            out[n, 3], out[n, 4], out[n, 5] = screen[b, 0], screen[b, 1], screen[b, 2]
            out[n, 6], out[n, 7], out[n, 8] = screen[c, 0], screen[c, 1], screen[c, 2]
            out[n, 9] = f
            n += 1
            continue
        for j in range(3):
            poly[j, :] = cam[faces[f, j]]
        m = _clip(poly, 3, planes, scratch)
        for k in range(1, m - 1):  # a fan over the clipped polygon
            for j in range(3):
                out[n, 3 * j], out[n, 3 * j + 1], out[n, 3 * j + 2] = _screen(poly[0 if j == 0 else k + j - 1],
                                                                                fx, fy, cx, cy)
            out[n, 9] = f
            n += 1
    return out[:n]


@njit(cache=True, inline="always")
def _snap(u):
    """Screen coordinate (px) → fixed point (1/SUBPIXEL px), rounding half up."""
    return np.int64(np.floor(u * SUBPIXEL + 0.5))


@njit(cache=True, inline="always")
def _edge(ax, ay, bx, by):
    """(A, B, C, bias) of the edge a → b: E(x, y) = A·x + B·y + C at pixel centre (x, y) (integers) is
    positive on its left; ``bias`` is −1 off top-left edges, whose centres belong to the neighbour."""
    dx, dy = bx - ax, by - ay
    # E(p) = dx·(py − ay) − dy·(px − ax) with p = SUBPIXEL·(x, y)
    return -dy * SUBPIXEL, dx * SUBPIXEL, dy * ax - dx * ay, 0 if (dy < 0 or (dy == 0 and dx > 0)) else -1


@njit(cache=True, inline="always")
def _setup(X0, Y0, X1, Y1, X2, Y2):
    """Fixed-point edge functions of a triangle with vertices snapped by :func:`_snap`, its inside positive.

    Returns (area, swapped, edges): area in 1/SUBPIXEL² px² (0: skip); ``swapped`` tells vertices 1 and 2
    were exchanged to make the order positive; ``edges`` the :func:`_edge` of the edges opposite vertex
    0, 1, 2. A pixel is covered when E + bias ≥ 0 for all three.
    """
    area = (X1 - X0) * (Y2 - Y0) - (Y1 - Y0) * (X2 - X0)
    swapped = area < 0
    if swapped:
        X1, Y1, X2, Y2 = X2, Y2, X1, Y1
        area = -area
    return area, swapped, (_edge(X1, Y1, X2, Y2), _edge(X2, Y2, X0, Y0), _edge(X0, Y0, X1, Y1))


@njit(cache=True, inline="always")
def _range(a, b, c, lo, hi):
    """Pixel centres [first, last] between fixed-point coordinates min(a, b, c) and max(a, b, c), within [lo, hi]."""
    return max(lo, -((-min(a, b, c)) >> SHIFT)), min(hi, max(a, b, c) >> SHIFT)  # arithmetic shifts: floor division


@njit(cache=True, inline="always")
def _edge_walk(a, b, c, y):
    """Exact integer walk of one edge's bound on x down the rows, from row ``y``.

    Pixel (x, y) is inside edge E = a·x + b·y + c ≥ 0 (a ≠ 0) iff x ≥ ⌈N/a⌉ (a > 0) or x ≤ −⌈N/|a|⌉
    (a < 0), with N(y) = −(b·y + c). Returns (q, r, d, qb, rb): q = ⌈N/d⌉ and r = q·d − N ∈ [0, d) for
    d = |a|, and b = qb·d + rb, so the next row's q follows by additions alone (:func:`_edge_step`).
    """
    d = abs(a)
    n = -(b * y + c)
    q = -((-n) // d)
    qb = b // d
    return q, q * d - n, d, qb, b - qb * d


@njit(cache=True, inline="always")
def _edge_step(q, r, d, qb, rb):
    """The next row's (q, r) of :func:`_edge_walk`: N decreases by b = qb·d + rb."""
    r += rb
    carry = r >= d  # as data, not a branch: 1–5 % faster per frame (A/B)
    return q - qb - carry, r - (d if carry else 0)


@njit(cache=True, inline="always")
def _rows_of(b, c, ys, ye):
    """Rows [ys, ye] on the inside b·y + c ≥ 0 of a horizontal edge (b ≠ 0)."""
    if b > 0:
        return max(ys, -(c // b)), ye  # y ≥ ⌈−c/b⌉
    return ys, min(ye, c // -b)  # y ≤ ⌊c/−b⌋


@njit(cache=True, inline="always")
def _triangle(u0, v0, w0, u1, v1, w1, u2, v2, w2, ax, bx, ay, by, row0, row1, width):
    """Setup of one projected triangle on the camera ``u' = ax·u + bx``, ``v' = ay·v + by``: scalars only,
    so the pass calling it per triangle counts no array references.

    Returns (ok, ys, ye, xs, xe, edges, iz0, dzx, dzy, xo, yo): ``ok`` False when no pixel centre of
    rows [row0, row1) can be covered; rows [ys, ye] and columns [xs, xe] to visit (a horizontal edge
    already bounds the rows); ``edges`` the three (A, B, C + bias) with inside E ≥ 0; 1/z at pixel
    (x, y) is ``iz0 + dzy·(y − yo) + dzx·(x − xo)``: its plane from the exact edge values at vertex 0's
    pixel, a function of (triangle, x, y) only, so row bands and drawing order cannot change it.
    """
    X0, Y0, X1, Y1 = _snap(ax * u0 + bx), _snap(ay * v0 + by), _snap(ax * u1 + bx), _snap(ay * v1 + by)
    X2, Y2 = _snap(ax * u2 + bx), _snap(ay * v2 + by)
    ys, ye = _range(Y0, Y1, Y2, row0, row1 - 1)
    xs, xe = _range(X0, X1, X2, 0, width - 1)
    area, swapped, ((a0, b0, c0, k0), (a1, b1, c1, k1), (a2, b2, c2, k2)) = _setup(X0, Y0, X1, Y1, X2, Y2)
    if ys > ye or xs > xe or area == 0:  # no pixel centre in its box (most triangles of a reduced pass)
        return False, 0, -1, 0, -1, ((0, 0, 0), (0, 0, 0), (0, 0, 0)), 0.0, 0.0, 0.0, 0, 0
    if swapped:
        w1, w2 = w2, w1
    inv = 1.0 / area
    xo, yo = X0 >> SHIFT, Y0 >> SHIFT
    iz0 = ((a0 * xo + b0 * yo + c0) * w0 + (a1 * xo + b1 * yo + c1) * w1 + (a2 * xo + b2 * yo + c2) * w2) * inv
    dzx = (a0 * w0 + a1 * w1 + a2 * w2) * inv
    dzy = (b0 * w0 + b1 * w1 + b2 * w2) * inv
    c0, c1, c2 = c0 + k0, c1 + k1, c2 + k2
    for a, b, c in ((a0, b0, c0), (a1, b1, c1), (a2, b2, c2)):
        if a == 0:
            ys, ye = _rows_of(b, c, ys, ye)
    return True, ys, ye, xs, xe, ((a0, b0, c0), (a1, b1, c1), (a2, b2, c2)), iz0, dzx, dzy, xo, yo


@njit(cache=True, inline="always")
def _span(xs, xe, a0, q0, a1, q1, a2, q2):
    """A row's span [lo, hi] within [xs, xe] from the three edges' walked bounds (:func:`_edge_walk`)."""
    lo, hi = xs, xe
    for a, q in ((a0, q0), (a1, q1), (a2, q2)):
        if a > 0:
            lo = max(lo, q)
        elif a < 0:
            hi = min(hi, -q)
    return lo, hi


@njit(cache=True, nogil=True)
def _pass(tris, ax, bx, ay, by, values, order, row0, row1, width, iz_buf, value_buf, stamp, cover):
    """Z-buffer rows ``order`` of :func:`_project` ``tris``, in that order, into rows [row0, row1) of the
    camera ``u' = ax·u + bx``, ``v' = ay·v + by``; the nearest 1/z wins, coplanar ties the lower
    ``values[t]`` (a face index, or the label of faces sorted by label: the same label either way).

    Narrow triangles test each centre of their box, edge values stepped by exact integer additions;
    wider ones take each row's span from walking the edges' bounds exactly: both take exactly the
    centres the direct per-pixel test accepts. With a ``stamp`` (None: the counting compiles away) it
    counts in ``cover[value]`` the pixels each value covers, once (the visibility pass's no-occlusion
    count). One call per pass, the loops written out: a helper taking the buffers, called per triangle,
    spent a third of the time counting array references; unsigned indices spare the wraparound. The
    pixel loop is written twice on purpose: one loop after a per-row span for both kinds measured
    3–13 % slower per frame (interleaved A/B, on two CPUs). Both stay scalar (:func:`_scalar`).
    """
    for i in order:
        t = np.uint64(i)
        ok, ys, ye, xs, xe, ((a0, b0, c0), (a1, b1, c1), (a2, b2, c2)), iz0, dzx, dzy, xo, yo = _triangle(
            tris[t, 0], tris[t, 1], tris[t, 2], tris[t, 3], tris[t, 4], tris[t, 5], tris[t, 6], tris[t, 7],
            tris[t, 8], ax, bx, ay, by, row0, row1, width)
        if not ok:
            continue
        value, narrow = values[t], xe - xs < NARROW
        r0, r1, r2 = a0 * xs + b0 * ys + c0, a1 * xs + b1 * ys + c1, a2 * xs + b2 * ys + c2
        idle = (0, 0, 1, 0, 0)  # no walk: narrow triangles test each centre, horizontal edges bound the rows
        q0, s0, d0, qb0, rb0 = idle if narrow or a0 == 0 else _edge_walk(a0, b0, c0, ys)
        q1, s1, d1, qb1, rb1 = idle if narrow or a1 == 0 else _edge_walk(a1, b1, c1, ys)
        q2, s2, d2, qb2, rb2 = idle if narrow or a2 == 0 else _edge_walk(a2, b2, c2, ys)
        for y in range(ys, ye + 1):
            izrow, yu = iz0 + dzy * (y - yo), np.uint64(y)
            if narrow:
                e0, e1, e2 = r0, r1, r2
                for xu in range(np.uint64(xs), np.uint64(xe + 1)):
                    _scalar()
                    if (e0 | e1 | e2) >= 0:
                        if stamp is not None and stamp[yu, xu] != value:
                            stamp[yu, xu] = value
                            cover[value] += 1
                        z = izrow + dzx * (np.int64(xu) - xo)
                        if z > iz_buf[yu, xu] or (z == iz_buf[yu, xu] and value < value_buf[yu, xu]):
                            iz_buf[yu, xu], value_buf[yu, xu] = z, value
                    e0, e1, e2 = e0 + a0, e1 + a1, e2 + a2
                r0, r1, r2 = r0 + b0, r1 + b1, r2 + b2
                continue
            lo, hi = _span(xs, xe, a0, q0, a1, q1, a2, q2)
            q0, s0 = _edge_step(q0, s0, d0, qb0, rb0)
            q1, s1 = _edge_step(q1, s1, d1, qb1, rb1)
            q2, s2 = _edge_step(q2, s2, d2, qb2, rb2)
            for xu in range(np.uint64(lo), np.uint64(hi + 1)):
                _scalar()
                if stamp is not None and stamp[yu, xu] != value:
                    stamp[yu, xu] = value
                    cover[value] += 1
                z = izrow + dzx * (np.int64(xu) - xo)
                if z > iz_buf[yu, xu] or (z == iz_buf[yu, xu] and value < value_buf[yu, xu]):
                    iz_buf[yu, xu], value_buf[yu, xu] = z, value


@njit(cache=True, nogil=True)
def _bin_rows(tris, height, bands):
    """CSR lists of the triangles overlapping each band of rows (triangle order kept)."""
    first = np.empty(tris.shape[0], np.int64)
    last = np.empty(tris.shape[0], np.int64)
    counts = np.zeros(bands + 1, np.int64)
    for t in range(tris.shape[0]):
        ys, ye = _range(_snap(tris[t, 1]), _snap(tris[t, 4]), _snap(tris[t, 7]), 0, height - 1)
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
    face, iz_buf = np.full((height, width), -1, np.int32), np.zeros((height, width))
    _pass(tris, 1.0, 0.0, 1.0, 0.0, tris[:, 9].astype(np.int32), np.arange(tris.shape[0]), 0, height, width,
          iz_buf, face, None, None)
    return face, iz_buf


@njit(cache=True, parallel=True)
def _zbuffer(tris, width, height, threads):
    values = tris[:, 9].astype(np.int32)
    face, iz_buf = np.full((height, width), -1, np.int32), np.zeros((height, width))
    # Thin bands dealt round-robin: floors and ceilings cost differently, so contiguous halves would not balance.
    bands = 8 * threads
    offsets, items = _bin_rows(tris, height, bands)
    for t in prange(threads):
        for b in range(t, bands, threads):
            _pass(tris, 1.0, 0.0, 1.0, 0.0, values, items[offsets[b]:offsets[b + 1]], b * height // bands,
                  (b + 1) * height // bands, width, iz_buf, face, None, None)
    return face, iz_buf


@njit(cache=True, nogil=True)
def _render(points, faces, values, miss, n_objects, rot, trans, fx, fy, cx, cy, width, height, near, full,
            ax, bx, ay, by, vis_width, vis_height):
    """One camera: the full-resolution z-buffer (when ``full``) and the visibility pass on a camera whose
    pixels are an affine map of the full one's (``u' = ax·u + bx``, ``v' = ay·v + by``; none when
    ``vis_width`` is 0), from one projection, culling and clipping of the triangles.

    Triangles are drawn in face order; for visibility, ``values`` must be the faces' labels, sorted, so
    the no-occlusion count sees each label's pixels once.
    """
    tris = _project(points, faces, rot, trans, fx, fy, cx, cy, width, height, near)
    tri_values = values[tris[:, 9].astype(np.int64)]
    order = np.arange(tris.shape[0])
    h, w = (height, width) if full else (0, 0)
    value_buf, iz_buf = np.full((h, w), miss, np.int32), np.zeros((h, w))
    cover, seen = np.zeros(n_objects, np.int64), np.zeros(n_objects, np.int64)
    if full:
        _pass(tris, 1.0, 0.0, 1.0, 0.0, tri_values, order, 0, height, width, iz_buf, value_buf, None, None)
    if vis_width:
        stamp = np.full((vis_height, vis_width), -1, np.int32)
        vis_value, vis_iz = np.full((vis_height, vis_width), -1, np.int32), np.zeros((vis_height, vis_width))
        _pass(tris, ax, bx, ay, by, tri_values, order, 0, vis_height, vis_width, vis_iz, vis_value, stamp, cover)
        for y in range(vis_height):
            for x in range(vis_width):
                if vis_value[y, x] >= 0:
                    seen[vis_value[y, x]] += 1
    return value_buf, iz_buf, seen, cover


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


def render(points: np.ndarray, faces: np.ndarray, values: np.ndarray, camera, pose: np.ndarray, visibility=None,
           miss: int = -1, full: bool = True, near: float = NEAR):
    """Rasterize one camera, and optionally count visibility on a second, from one projection of the triangles.

    The full-resolution map equals ``zbuffer(screen_triangles(...))`` with each face index replaced by
    its value (tested); ``visibility`` is another pinhole at the same pose whose view lies within
    ``camera``'s (e.g. ``camera.scaled(...)``): its pixels map affinely,
    ``u_vis = fx_vis (u − cx)/fx + cx_vis``, which is exact.

    Args:
        points: (V, 3) float64 world vertices.  faces: (F, 3) int32.  pose: (4, 4) camera-to-world.
        values: (F,) int32 ≥ 0 written for each face; ties between coplanar faces go to the lower value.
            With ``visibility``, they are the faces' labels in ascending order (faces grouped by label).
        miss: the value of pixels no triangle covers.  full: False skips the full-resolution map.
    Returns:
        values (H, W) int32, inverse depth 1/z (H, W) float64 in 1/m (0 = miss), and per label
        ``(seen, cover)``: (L,) int64 pixels visible, and pixels covered were nothing in front, on
        ``visibility`` (L = max value + 1; empty without ``visibility``).
    """
    if visibility is None:
        n, ax, bx, ay, by, vw, vh = 0, 1.0, 0.0, 1.0, 0.0, 0, 0
    else:
        n = int(values.max(initial=-1)) + 1
        ax, ay = visibility.fx / camera.fx, visibility.fy / camera.fy
        bx, by, vw, vh = visibility.cx - ax * camera.cx, visibility.cy - ay * camera.cy, visibility.width, \
            visibility.height
    return _render(points, faces, values, miss, n, np.ascontiguousarray(pose[:3, :3]),
                   np.ascontiguousarray(pose[:3, 3]), camera.fx, camera.fy, camera.cx, camera.cy, camera.width,
                   camera.height, near, full, ax, bx, ay, by, vw, vh)
