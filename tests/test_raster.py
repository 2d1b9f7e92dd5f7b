"""The z-buffer is watertight and exact: each pixel centre of a surface is covered by exactly one of its
triangles (top-left rule, fixed-point edges), spans equal the per-pixel test, ties are deterministic,
and banded parallel output equals serial output."""

from __future__ import annotations

import numpy as np
import pytest

from sgprep.geometry import raster
from sgprep.geometry.camera import Camera


def _coverage(tris: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) how many of ``tris`` cover each pixel centre, each triangle rendered on its own."""
    count = np.zeros((height, width), np.int64)
    for t in tris:
        face, _ = raster.zbuffer(t[None], width, height, parallel=False)
        count += face >= 0
    return count


def _screen(u, v, faces, iz=1.0):
    """Screen triangles from pixel coordinates (u, v) of vertices and (F, 3) faces, all at 1/z = iz."""
    rows = [[u[a], v[a], iz, u[b], v[b], iz, u[c], v[c], iz, k] for k, (a, b, c) in enumerate(faces)]
    return np.array(rows, float)


def test_diagonal_square_has_no_hole_and_no_double_cover():
    # the square's diagonal runs through 64 pixel centres exactly: the old rasterizer left holes there
    u, v = np.array([0.0, 63, 63, 0]), np.array([0.0, 0, 63, 63])
    tris = _screen(u, v, [(0, 1, 2), (0, 2, 3)])
    count = _coverage(tris, 64, 64)
    assert count.max() == 1
    # every centre of the square is covered except its right column and bottom row (not top-left edges)
    assert (count[:63, :63] == 1).all() and count[63].sum() == 0 and count[:, 63].sum() == 0
    face, _ = raster.zbuffer(tris, 64, 64, parallel=False)
    diagonal = face[np.arange(63), np.arange(63)]
    assert len(set(diagonal.tolist())) == 1  # the shared edge belongs to one triangle only


def test_triangle_fan_covers_its_centre_once():
    # 12 triangles around a pixel centre: the shared vertex and every shared spoke are owned once
    angles = np.linspace(0, 2 * np.pi, 13)[:-1]
    u = np.concatenate([[32.0], 32 + 20 * np.round(np.cos(angles), 6)])
    v = np.concatenate([[32.0], 32 + 20 * np.round(np.sin(angles), 6)])
    faces = [(0, 1 + k, 1 + (k + 1) % 12) for k in range(12)]
    count = _coverage(_screen(u, v, faces), 64, 64)
    assert count.max() == 1 and count[32, 32] == 1
    inner = (np.hypot(*np.mgrid[0:64, 0:64] - 32.0) < 17)
    assert (count[inner] == 1).all()


def test_axis_aligned_grid_is_watertight():
    # a 9×9-vertex grid with vertices on pixel centres, split both ways: walls and floors look like this
    g = np.arange(9) * 7.0
    uu, vv = np.meshgrid(g, g)
    u, v = uu.ravel(), vv.ravel()
    faces = []
    for r in range(8):
        for c in range(8):
            a, b, d, e = r * 9 + c, r * 9 + c + 1, (r + 1) * 9 + c, (r + 1) * 9 + c + 1
            faces += [(a, b, e), (a, e, d)] if (r + c) % 2 else [(a, b, d), (b, e, d)]
    count = _coverage(_screen(u, v, faces), 64, 64)
    assert count.max() == 1 and (count[:56, :56] == 1).all()


def _sphere(rings: int = 8, segments: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere: (V, 3) unit points and (F, 3) faces, two poles and ``rings − 1`` circles."""
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments + 1)[:-1]
    t, p = np.meshgrid(theta, phi, indexing="ij")
    points = np.vstack([[0, 0, 1], np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
                        .reshape(-1, 3), [0, 0, -1]])
    ring = lambda r, k: 1 + r * segments + k % segments  # noqa: E731
    faces = [(0, ring(0, k), ring(0, k + 1)) for k in range(segments)]
    for r in range(rings - 2):
        for k in range(segments):
            faces += [(ring(r, k), ring(r + 1, k), ring(r + 1, k + 1)), (ring(r, k), ring(r + 1, k + 1), ring(r, k + 1))]
    last = len(points) - 1
    faces += [(last, ring(rings - 2, k + 1), ring(rings - 2, k)) for k in range(segments)]
    return points, np.array(faces, np.int32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_convex_closed_meshes_cover_each_pixel_once_per_surface(seed):
    rng = np.random.default_rng(seed)
    unit, faces = _sphere(rng.integers(5, 12), rng.integers(7, 20))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))  # a random rotation and stretch keep it convex and closed
    points = (unit * rng.uniform(0.6, 1.4, 3)) @ q.T + [*rng.uniform(-0.5, 0.5, 2), 4]
    cam = Camera(np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), 64, 48)
    tris = raster.screen_triangles(points, faces, cam.K, np.eye(4), 64, 48)
    du1, dv1 = tris[:, 3] - tris[:, 0], tris[:, 4] - tris[:, 1]
    du2, dv2 = tris[:, 6] - tris[:, 0], tris[:, 7] - tris[:, 1]
    front = du1 * dv2 - dv1 * du2 > 0
    near_side, far_side = _coverage(tris[front], 64, 48), _coverage(tris[~front], 64, 48)
    assert near_side.max() == 1 and far_side.max() == 1  # no pixel covered twice within one surface
    np.testing.assert_array_equal(near_side, far_side)  # a closed surface: no hole on either side
    assert near_side.sum() > 500


def test_spans_equal_the_per_pixel_test():
    rng = np.random.default_rng(7)
    for _ in range(200):
        u, v = rng.uniform(-5, 40, 3), rng.uniform(-5, 40, 3)
        if rng.random() < 0.3:
            u, v = np.round(u), np.round(v)  # vertices on pixel centres: edges through centres
        tris = _screen(u, v, [(0, 1, 2)])
        face, _ = raster.zbuffer(tris, 36, 36, parallel=False)
        area, _, edges = raster._setup(*[raster._snap(c) for c in (u[0], v[0], u[1], v[1], u[2], v[2])])
        y, x = np.mgrid[0:36, 0:36]
        direct = np.ones((36, 36), bool) if area else np.zeros((36, 36), bool)
        for a, b, c, bias in edges:
            direct &= a * x + b * y + c + bias >= 0
        np.testing.assert_array_equal(face >= 0, direct)


def test_coplanar_ties_go_to_the_lower_face_whatever_the_order():
    u, v = np.array([2.0, 30, 2]), np.array([2.0, 2, 30])
    tris = np.vstack([_screen(u, v, [(0, 1, 2)])] * 3)
    tris[:, 9] = [5, 2, 9]
    for order in ([0, 1, 2], [2, 1, 0], [1, 2, 0]):
        face, _ = raster.zbuffer(tris[order], 32, 32, parallel=False)
        assert set(np.unique(face).tolist()) == {-1, 2}


def test_banded_parallel_equals_serial():
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread on this machine")
    before = numba.get_num_threads()  # the stages cap numba at one thread in-process: lift it here
    numba.set_num_threads(2)
    try:
        _compare_banded_and_serial()
    finally:
        numba.set_num_threads(before)


def _compare_banded_and_serial():
    from conftest import SAMPLE
    from sgprep.datasets.rscan import RScan

    scan = next(iter(RScan(SAMPLE / "3rscan")))
    mesh, cam = scan.mesh(), scan.info().color_camera
    for frame in list(scan.frames())[::4]:
        tris = raster.screen_triangles(mesh.points, mesh.faces, cam.K, frame.pose, cam.width, cam.height)
        serial = raster.zbuffer(tris, cam.width, cam.height, parallel=False)
        banded = raster.zbuffer(tris, cam.width, cam.height, parallel=True)
        np.testing.assert_array_equal(serial[0], banded[0])
        np.testing.assert_array_equal(serial[1], banded[1])


def test_guard_band_clipping_keeps_huge_triangles_exact():
    # a floor triangle 1 km wide a few centimetres below the camera projects to millions of pixels
    pts = np.array([[-1000.0, 0.05, 0.02], [1000.0, 0.05, 0.02], [0.0, 0.05, 1000.0]])
    cam = Camera(np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]]), 64, 48)
    tris = raster.screen_triangles(pts, np.array([[0, 1, 2]], np.int32), cam.K, np.eye(4), 64, 48)
    assert np.abs(tris[:, [0, 1, 3, 4, 6, 7]]).max() <= raster.GUARD + 65
    face, depth = raster.zbuffer(tris, 64, 48, parallel=False)
    # rows below the horizon see the floor: y/z = 0.05/z > 0 → v > cy
    v = np.arange(48)[:, None] * np.ones((1, 64))
    expected = v > 23.5 + 500 * 0.05 / 1000.0 * 1.0001
    np.testing.assert_array_equal(face[expected] >= 0, True)
    hit = face >= 0
    # 1/z is exact up to its gradient (0.04 per px here) times the snap (1/512 px)
    np.testing.assert_allclose(1 / depth[hit], (v[hit] - 23.5) / (500 * 0.05), atol=1e-4)


def _floor_scene(n=7):
    """A floor grid 5 cm below a camera at the origin looking along +z (faces crossing its near plane
    in view), and a box standing on it; (points, faces, labels) with faces grouped by label."""
    xs, zs = np.linspace(-3, 3, n), np.linspace(-1, 6, n)
    gx, gz = np.meshgrid(xs, zs)
    floor = np.stack([gx.ravel(), np.full(gx.size, 0.05), gz.ravel()], 1)
    quads = [(i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j) for i in range(n - 1) for j in range(n - 1)]
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    box = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.4, 0.05) for z in (1.5, 2.1)])
    k = len(floor)
    box_faces = [(k + a, k + b, k + c) for a, b, c in [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
                                                      (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]]
    labels = np.array([1] * len(faces) + [2] * len(box_faces), np.int32)
    return np.vstack([floor, box]), np.array(faces + box_faces, np.int32), labels


def test_one_pass_render_equals_the_zbuffer_with_labels():
    """``render`` (one pass, labels written, visibility alongside) equals ``zbuffer(screen_triangles)``
    mapped through the labels: on the sample's frames, cameras moved among its objects, and a camera
    just above a floor whose triangles cross its near plane in view (the clipping path)."""
    from conftest import SAMPLE
    from sgprep.datasets.rscan import RScan
    from sgprep.products.frame import face_labels

    scan = next(iter(RScan(SAMPLE / "3rscan")))
    mesh, cam = scan.mesh(), scan.info().color_camera
    label = face_labels(mesh.instance.astype(np.int64), mesh.faces)
    order = np.argsort(label, kind="stable")
    rng = np.random.default_rng(3)
    scenes = []
    for frame in list(scan.frames())[::3]:
        for shift in (0.0, 1.2):  # the shifted camera sits among the objects
            pose = frame.pose.copy()
            pose[:3, 3] += rng.normal(0, shift, 3)
            scenes.append((mesh.points, np.ascontiguousarray(mesh.faces[order]), label[order].astype(np.int32), pose))
    scenes.append((*_floor_scene(), np.eye(4)))
    clipped = 0
    for points, faces, labels, pose in scenes:
        tris = raster.screen_triangles(points, faces, cam.K, pose, cam.width, cam.height)
        clipped += len(tris) - len(np.unique(tris[:, 9]))
        face, depth = raster.zbuffer(tris, cam.width, cam.height, parallel=False)
        by_face, iz, _, _ = raster.render(points, faces, np.arange(len(faces), dtype=np.int32), cam, pose)
        np.testing.assert_array_equal(by_face, face)
        np.testing.assert_array_equal(np.divide(1, iz, out=np.zeros(iz.shape), where=iz > 0).astype(np.float32),
                                      depth)
        by_label, _, seen, cover = raster.render(points, faces, labels, cam, pose, miss=0,
                                                 visibility=cam.scaled(cam.width // 4, cam.height // 4))
        np.testing.assert_array_equal(by_label, np.append(labels, 0)[face])  # ties: lower label = lower face
        assert (seen <= cover).all() and seen.sum() <= (cam.width // 4) * (cam.height // 4)
    assert clipped > 0  # the clipping path ran
    assert (face >= 0).mean() > 0.3  # the floor scene is in view


def test_triangles_beside_or_behind_the_camera_are_culled_not_clipped():
    # a wall strip through the camera's plane, entirely left of the view: once clipped and drawn for nothing
    pts = np.array([[-5.0, -1, -1], [-4.0, -1, 3], [-4.5, 1, 0.5]])
    cam = Camera(np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]]), 64, 48)
    face = np.array([[0, 1, 2]], np.int32)
    assert len(raster.screen_triangles(pts, face, cam.K, np.eye(4), 64, 48)) == 0  # was clipped into 2 pieces
    inside = np.array([[-0.2, -0.1, -1], [0.1, -0.1, 3], [0.0, 0.1, 2]])  # crossing the near plane in view
    tris = raster.screen_triangles(inside, face, cam.K, np.eye(4), 64, 48)
    assert len(tris) == 2 and (raster.zbuffer(tris, 64, 48, parallel=False)[0] >= 0).sum() > 1000
