"""Embree raycasting and the z-buffer see the same instance at every pixel centre."""

import numpy as np
import pytest

from conftest import SAMPLE
from sgprep.geometry import raster
from sgprep.geometry.engines import ENGINES, make_engine
from sgprep.geometry.camera import Camera
from sgprep.products.frame import face_labels
from sgprep.datasets.rscan import RScan
from sgprep.datasets.scannet import ScanNet


def _scans():
    ds = RScan(SAMPLE / "3rscan")
    yield from ((s.mesh(), s.info().color_camera, [f.pose for f in s.frames()][::3]) for s in ds)
    sn = ScanNet(SAMPLE / "scannet")
    for s in sn:
        yield s.mesh(), s.cameras()[0].scaled(448, 336), [f.pose for f in s.frames()][::3]


def test_engines_agree_on_instances():
    total = agree = interior = interior_agree = 0
    for mesh, cam, poses in _scans():
        labels = face_labels(mesh.instance.astype(np.int64), mesh.faces)
        z = make_engine("zbuffer", mesh.points, mesh.faces)
        e = make_engine("embree", mesh.points, mesh.faces, threads=2)
        for pose in poses:
            fz, dz = z.render(cam, pose)
            fe, de = e.render(cam, pose)
            iz = np.where(fz >= 0, labels[np.maximum(fz, 0)], 0)
            ie = np.where(fe >= 0, labels[np.maximum(fe, 0)], 0)
            total += iz.size
            agree += (iz == ie).sum()
            # away from triangle edges: the 3×3 neighbourhood lies on one triangle in Embree's map
            p = np.pad(fe, 1, mode="edge")
            same = np.ones_like(fe, bool)
            for dy in (0, 1, 2):
                for dx in (0, 1, 2):
                    same &= p[dy:dy + fe.shape[0], dx:dx + fe.shape[1]] == fe
            interior += same.sum()
            interior_agree += (iz == ie)[same].sum()
            hit = (fz >= 0) & (fe >= 0) & same
            np.testing.assert_allclose(dz[hit], de[hit], rtol=1e-4, atol=1e-4)
    assert agree / total >= 0.9995
    assert interior_agree == interior


def _pixel_cone(cam: Camera, pose: np.ndarray, depth: np.ndarray, step: int = 7, start: int = 2):
    """A closed mesh whose front is a grid of ``depth.shape`` vertices lying exactly on the rays of
    pixel centres ``start + step·k`` (u and v), split both ways, and whose back is a fan from the
    grid's outline to one apex behind it: rays through the front's inner pixel centres pass exactly
    through its shared vertices and diagonal edges. (V, 3) world points and (F, 3) faces."""
    n = depth.shape[0]
    g = start + step * np.arange(n, dtype=float)
    uu, vv = np.meshgrid(g, g)
    cam_pts = np.stack([(uu - cam.cx) / cam.fx * depth, (vv - cam.cy) / cam.fy * depth, depth], -1).reshape(-1, 3)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [(a, b, e), (a, e, d)] if (r + c) % 2 else [(a, b, d), (b, e, d)]
    ring = [*range(n - 1), *range(n - 1, n * n - 1, n), *range(n * n - 1, n * (n - 1), -1), *range(n * (n - 1), 0, -n)]
    apex = len(cam_pts)
    faces += [(ring[k + 1], ring[k], apex) for k in range(-1, len(ring) - 1)]
    centre = cam_pts.mean(0) * [1, 1, 0] + [0, 0, depth.max() + 2]  # behind the front
    points = np.vstack([cam_pts, centre]) @ pose[:3, :3].T + pose[:3, 3]
    return points, np.array(faces, np.int32)


def _random_pose(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q * np.sign(np.linalg.det(q)), rng.uniform(-3, 3, 3)
    return pose


def _probe_misses(engine: str, seeds=range(40), drop: int | None = None) -> tuple[int, int]:
    """(misses, pixel centres) over the inner front of random pixel cones: every one of them lies on
    the front, many exactly on a shared edge or vertex of it; a crack there shows the back or nothing."""
    misses = pixels = 0
    for seed in seeds:
        rng = np.random.default_rng(seed)
        fx = rng.uniform(40, 90)  # not a power of two: the rays' float32 rounding is not exact
        cam = Camera(np.array([[fx, 0, 31.5], [0, fx * rng.uniform(0.9, 1.1), 23.5], [0, 0, 1]]), 64, 48)
        pose = _random_pose(rng)
        depth = np.full((7, 7), 5.0)
        depth[1:-1, 1:-1] = rng.uniform(3, 4.5, (5, 5))  # the outline deepest: the back never occludes the front
        points, faces = _pixel_cone(cam, pose, depth)
        if drop is not None:  # a real hole: one front triangle missing, so the back shows through it
            faces[drop] = faces[-1]
        face, _ = make_engine(engine, points, faces).render(cam, pose)
        inner = face[3:44, 3:44]  # the front spans pixel centres 2..44; its outline is not shared
        assert (face[:, 45:] < 0).all() and (face[45:] < 0).all() and (face[:2] < 0).all()
        misses += int(((inner < 0) | (inner >= 2 * 6 * 6)).sum())  # front faces come first
        pixels += inner.size
    return misses, pixels


@pytest.mark.parametrize("engine", ENGINES)
def test_rays_through_shared_edges_and_vertices_hit(engine):
    misses, pixels = _probe_misses(engine)
    assert pixels == 40 * 41 * 41 and misses == 0, f"{misses} of {pixels} pixel centres on the surface missed"


@pytest.mark.parametrize("engine", ENGINES)
def test_the_probe_sees_a_real_hole(engine):
    # control: a triangle missing from the front (a 7-pixel cell's half) is not a crack to close
    misses, _ = _probe_misses(engine, seeds=[0], drop=2 * 6 * 3 + 5)
    assert 12 <= misses <= 30


def test_zbuffer_clips_triangles_through_the_near_plane():
    # a floor quad running from behind the camera to far in front of it
    pts = np.array([[-5, 1, -2], [5, 1, -2], [5, 1, 20], [-5, 1, 20]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    cam = Camera(np.array([[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1.0]]), 64, 48)
    fz, dz = make_engine("zbuffer", pts, faces).render(cam, np.eye(4))
    fe, de = make_engine("embree", pts, faces).render(cam, np.eye(4))
    assert (fz >= 0).sum() > 0.4 * fz.size
    # they differ only at pixel centres exactly on a silhouette edge (the sides x = ±5 project to
    # |u − cx| = 5 (v − cy), the far edge to v = 26), where the fill rule and Embree decide differently
    v, u = np.nonzero((fz >= 0) != (fe >= 0))
    assert len(v) <= 8 and np.all((np.abs(np.abs(u - 31.5) - 5 * (v - 23.5)) < 1e-9) | (v == 26)), (v, u)
    both = (fz >= 0) & (fe >= 0)
    np.testing.assert_allclose(dz[both], de[both], rtol=1e-4)


def test_visibility_counts_occluded_pixels():
    # square A (object 0) at z=2 in front of square B (object 1) at z=4, B twice as large on screen
    quad = lambda s, z: np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]], float)  # noqa: E731
    pts = np.vstack([quad(0.5, 2.0), quad(2.0, 4.0)])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    cam = Camera(np.array([[40, 0, 99.5], [0, 40, 99.5], [0, 0, 1.0]]), 200, 200)
    for dst in (cam, cam.scaled(100, 100)):
        _, _, seen, cover = raster.render(pts, faces, np.array([0, 0, 1, 1], np.int32), cam, np.eye(4),
                                          visibility=dst, full=False)
        side = dst.fx * 0.5 / 2.0 * 2  # A spans ±0.5 m at 2 m: fx/2 pixels
        assert cover[0] == seen[0] == pytest.approx(side ** 2, rel=0.05)
        assert cover[1] == pytest.approx(4 * cover[0], rel=0.05)
        assert seen[1] == cover[1] - cover[0]  # B loses exactly what A hides
