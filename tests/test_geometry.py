import numpy as np
import pytest

from sgprep.geometry.camera import RAW_TO_UPRIGHT, Camera
from sgprep.geometry.transforms import (invert_rigid, matrix_from_column_major, rigid_problem, to_column_major,
                                        transform_points)


def _rigid(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = q, rng.normal(size=3)
    return m


def test_column_major_puts_translation_at_12_to_14():
    values = list(range(16))
    m = matrix_from_column_major(values)
    assert m[:3, 3].tolist() == [12, 13, 14]
    assert m[3].tolist() == [3, 7, 11, 15]
    assert to_column_major(m) == [float(v) for v in values]


def test_column_major_matches_row_vector_convention_of_3dssg():
    # 3DSSG: np.matrix(t).reshape(4,4) then points4f * matrix (row vectors) — the same map.
    m = _rigid(np.random.default_rng(0))
    flat = to_column_major(m)
    p = np.random.default_rng(1).normal(size=(5, 3))
    row_vec = np.hstack([p, np.ones((5, 1))]) @ np.array(flat).reshape(4, 4)
    np.testing.assert_allclose(row_vec[:, :3], transform_points(matrix_from_column_major(flat), p), atol=1e-12)


def test_invert_rigid_is_exact_inverse():
    m = _rigid(np.random.default_rng(2))
    np.testing.assert_allclose(invert_rigid(m) @ m, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("bad, words", [
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([1.1, 1, 1, 1]), "orthonormal"),
    (np.diag([-1.0, 1, 1, 1]), "reflection"),
])
def test_rigid_problem_names_the_defect(bad, words):
    assert words in rigid_problem(bad)


def test_rigid_problem_flags_a_row_major_mixup():
    m = _rigid(np.random.default_rng(3))
    assert rigid_problem(m) is None
    assert "last row" in rigid_problem(m.T)


def test_depth_intrinsics_scale_about_pixel_centres_like_real_3rscan():
    color = Camera(np.array([[877.5, 0, 479.75], [0, 877.5, 269.75], [0, 0, 1]]), 960, 540)
    depth = color.scaled(224, 172)
    assert depth.fx == pytest.approx(204.75) and depth.fy == pytest.approx(279.5)
    # the real _info.txt pair: 111.558 / 85.5793
    assert depth.cx == pytest.approx(111.558, abs=1e-3) and depth.cy == pytest.approx(85.5793, abs=1e-3)


def test_upright_rotation_moves_pixels_as_rot90_clockwise():
    rng = np.random.default_rng(4)
    raw = Camera(np.array([[877.5, 0, 479.75], [0, 870.0, 269.75], [0, 0, 1]]), 960, 540)
    up = raw.rotated_cw()
    assert (up.width, up.height) == (540, 960)
    pose = _rigid(rng)
    pose_up = pose @ RAW_TO_UPRIGHT
    # points in front of the camera
    pts_cam = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.5, 50), rng.uniform(1, 4, 50)])
    world = transform_points(pose, pts_cam)

    def project(cam, c2w):
        p = transform_points(invert_rigid(c2w), world)
        uv = p @ cam.K.T
        return uv[:, :2] / uv[:, 2:]

    u, v = project(raw, pose).T
    u2, v2 = project(up, pose_up).T
    np.testing.assert_allclose(u2, raw.height - 1 - v, atol=1e-9)
    np.testing.assert_allclose(v2, u, atol=1e-9)
    # and np.rot90(img, -1) moves pixel (u, v) exactly there
    img = np.zeros((540, 960), int)
    img[100, 700] = 1
    rot = np.rot90(img, -1)
    assert rot[700, 540 - 1 - 100] == 1
