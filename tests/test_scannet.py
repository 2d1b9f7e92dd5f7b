"""The ScanNet reader on generated data, and the ScanNet generator checklist."""

import json

import numpy as np
import pytest

from geometry_helpers import backproject, point_triangle_distance
from sgprep.datasets.scannet import ScanNet


@pytest.fixture(scope="module")
def ds(scannet_root):
    return ScanNet(scannet_root)


def test_rooms_group_scans_by_prefix(ds):
    assert ds.rooms() == {"scene0000": ["scene0000_00", "scene0000_01"], "scene0001": ["scene0001_00", "scene0001_01"]}
    assert ds.split("train") == ["scene0000_00", "scene0000_01"] and ds.split("val") == ["scene0001_00", "scene0001_01"]


def test_mesh_segments_aggregation_and_labels_agree(ds):
    for scan in ds:
        mesh = scan.mesh()
        assert len(mesh.segments) == len(mesh.points)
        agg = json.loads(scan.path(".aggregation.json").read_text())
        ids = [g["objectId"] for g in agg["segGroups"]]
        assert ids == list(range(len(ids))) and all(g["id"] == g["objectId"] for g in agg["segGroups"])
        segs = [s for g in agg["segGroups"] for s in g["segments"]]
        assert len(segs) == len(set(segs)) and set(segs) <= set(mesh.segments.tolist())
        objects = scan.objects()
        for oid, o in objects.items():
            sel = mesh.instance == oid
            assert sel.any() and (mesh.nyu40[sel] == int(ds.label_map[o.label]["nyu40id"])).all()
        assert (mesh.nyu40[mesh.instance == 0] == 0).all()


def test_scans_of_a_room_share_no_ids_or_frame(ds):
    a, b = ds.scan("scene0000_00"), ds.scan("scene0000_01")
    la = {o.label: i for i, o in a.objects().items()}
    lb = {o.label: i for i, o in b.objects().items()}
    assert la != lb  # the same objects got other ids
    assert not np.allclose(a.axis_alignment(), b.axis_alignment())


def test_sens_header_and_frames(ds):
    scan = ds.scan("scene0000_00")
    h = scan.sens.header
    assert (h.color_width, h.color_height, h.depth_width, h.depth_height) == (1296, 968, 640, 480)
    assert h.depth_shift == 1000
    color, depth = scan.cameras()
    np.testing.assert_allclose(depth.K, color.scaled(640, 480).K, atol=1e-3)
    meta = scan.meta()
    assert list(meta) == sorted(meta) and meta["colorWidth"] == "1296"
    frame = next(scan.frames())
    assert frame.color().shape == (968, 1296, 3) and frame.depth().shape == (480, 640)
    assert frame.upright() is frame


def test_depth_and_pose_agree_with_the_mesh(ds):
    scan = ds.scan("scene0001_01")
    mesh = scan.mesh()
    tris = mesh.points[mesh.faces]
    rng = np.random.default_rng(1)
    for frame in scan.frames():
        depth = frame.depth()
        vs, us = np.nonzero(depth)
        pick = rng.choice(len(us), 40, replace=False)
        pts = backproject(depth, frame.depth_camera.K, frame.pose, np.stack([us[pick], vs[pick]], 1))
        assert np.median(point_triangle_distance(pts, tris)) < 0.005


def test_export_folders_read_like_the_sens(ds, scannet_copy):
    scan = ds.scan("scene0000_01")
    from_sens = [(f.index, f.pose, f.color(), f.depth()) for f in scan.frames()]
    copy = ScanNet(scannet_copy).scan("scene0000_01")
    copy.path(".sens").unlink()
    assert copy.has_export and not copy.has_sens
    cams = copy.cameras()
    np.testing.assert_allclose(cams[0].K, scan.cameras()[0].K, atol=1e-5)
    for (i, pose, color, depth), f in zip(from_sens, copy.frames()):
        assert i == f.index
        np.testing.assert_allclose(f.pose, pose, atol=1e-5)
        assert (f.color() == color).all() and (f.depth() == depth).all()


def test_instance_ids_above_uint16_are_refused_not_wrapped(scannet_copy):
    from sgprep.errors import DataError

    scan = ScanNet(scannet_copy).scan("scene0000_00")
    path = scan.path(".aggregation.json")
    agg = json.loads(path.read_text())
    agg["segGroups"][2]["id"] = agg["segGroups"][2]["objectId"] = 70000
    path.write_text(json.dumps(agg))
    with pytest.raises(DataError, match="above 65535"):
        scan.mesh()
