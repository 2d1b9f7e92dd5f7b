"""The reader on generated data, and every cross-file invariant of the 3RScan generator checklist."""

import json
import zipfile

import numpy as np
import pytest

from geometry_helpers import backproject, point_triangle_distance
from sgprep.geometry.transforms import invert_rigid, transform_points
from sgprep.datasets.rscan import RScan


@pytest.fixture(scope="module")
def ds(rscan_root):
    return RScan(rscan_root)


def test_dataset_structure(ds):
    assert len(ds.references()) == 2
    assert len(ds.scan_ids()) == 6
    types = [s["type"] for s in ds.meta]
    assert types == ["train", "validation"]
    for scene in ds.meta:
        for rescan in scene["scans"]:  # rescans are listed under the key "reference"
            assert set(rescan) >= {"reference", "transform", "rigid", "nonrigid", "removed"}
            assert len(rescan["transform"]) == 16


def test_obj_and_labels_ply_share_geometry(ds):
    for scan in ds:
        mesh = scan.mesh()
        v, f = scan.obj_mesh()
        assert len(v) == len(mesh.points) and (f == mesh.faces).all()
        np.testing.assert_allclose(v, mesh.points, atol=1e-5)


def test_labels_ply_header_is_the_v2_one(ds):
    scan = ds.scan(ds.scan_ids()[0])
    head = scan.path("labels.instances.annotated.v2.ply").read_bytes()[:600].decode()
    assert head.startswith("ply\nformat ascii 1.0\nelement vertex ")
    assert ("property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
            "property uchar blue\nproperty ushort objectId\nproperty ushort globalId\nproperty uchar NYU40\n"
            "property uchar Eigen13\nproperty uchar RIO27\nelement face ") in head
    assert "property list uchar int vertex_indices\nend_header\n" in head


def test_instances_colours_and_classes_agree_across_files(ds):
    mapping = ds.class_mapping
    raw_objects = json.loads((ds.root / "objects.json").read_text())["scans"]
    assert all(isinstance(o["id"], str) and isinstance(o["global_id"], str) for s in raw_objects for o in s["objects"])
    for scan in ds:
        mesh, objects = scan.mesh(), scan.objects()
        groups = {g["objectId"] for g in scan.seg_groups()}
        ids = set(np.unique(mesh.instance).tolist()) - {0}
        assert 0 in mesh.instance  # unannotated vertices exist, as in real scans
        assert ids <= set(objects) and ids <= groups
        colours = [o.ply_color for o in objects.values()]
        assert len(set(colours)) == len(colours)
        for oid in ids:
            o = objects[oid]
            sel = mesh.instance == oid
            assert (mesh.colors[sel] == [int(o.ply_color[k:k + 2], 16) for k in (1, 3, 5)]).all()
            assert (mesh.global_id[sel] == o.global_id).all() and (mesh.nyu40[sel] == o.nyu40).all()
            assert (mesh.eigen13[sel] == o.eigen13).all() and (mesh.rio27[sel] == o.rio27).all()
            assert mapping[o.global_id] == (o.label, o.nyu40, o.eigen13, o.rio27)
        assert {o.label for o in objects.values()} >= {"floor", "wall"}


def test_segments_are_a_disjoint_cover_of_each_group(ds):
    for scan in ds:
        mesh, seg = scan.mesh(), scan.segments()
        assert len(seg) == len(mesh.points)
        seen = set()
        for g in scan.seg_groups():
            segs = set(g["segments"])
            assert not segs & seen
            seen |= segs
            assert set(np.nonzero(np.isin(seg, list(segs)))[0]) == set(np.nonzero(mesh.instance == g["id"])[0])
            assert g["id"] == g["objectId"]


def test_relationships_reference_objects_and_predicate_line_index(ds):
    predicates = ds.predicates
    assert predicates[15] == "standing on" and predicates[14] == "attached to" and predicates[10] == "higher than"
    multi = 0
    for scan in ds:
        objects, rels = scan.objects(), scan.relationships()
        assert rels
        for r in rels:
            assert r.subject in objects and r.object in objects
            assert predicates[r.predicate] == r.name
        pairs = [(r.subject, r.object) for r in rels]
        multi += len(pairs) - len(set(pairs))
        floor = next(i for i, o in objects.items() if o.label == "floor")
        assert any(r.object == floor and r.name == "standing on" for r in rels)
    assert multi > 0  # multi-label pairs exist


def test_info_and_frames_follow_the_real_layout(ds):
    for scan in ds:
        with zipfile.ZipFile(scan.path("sequence.zip")) as zf:
            names = zf.namelist()
            info_text = zf.read("_info.txt").decode()
        assert names[0] == "_info.txt" and all("/" not in n for n in names)  # flat zip
        assert "\n\n" not in info_text and not info_text.endswith("\n")
        assert all(len(line.split(" = ")) == 2 for line in info_text.splitlines())
        info = scan.info()
        assert (info.color_camera.width, info.color_camera.height) == (960, 540)
        assert (info.depth_camera.width, info.depth_camera.height) == (224, 172) and info.depth_shift == 1000
        np.testing.assert_allclose(info.depth_camera.K, info.color_camera.scaled(224, 172).K, atol=1e-3)
        assert scan.frame_indices() == list(range(info.num_frames))
        frame = next(scan.frames())
        assert frame.color().shape == (540, 960, 3) and frame.color().dtype == np.uint8
        depth = frame.depth()
        assert depth.shape == (172, 224) and depth.dtype == np.uint16
        assert frame.pose_problem is None


def _tris(mesh, to_world=np.eye(4)):
    return transform_points(to_world, mesh.points)[mesh.faces]


@pytest.mark.parametrize("upright", [False, True])
def test_depth_and_pose_agree_with_the_mesh(ds, upright):
    """Backprojected sensor depth lands on the mesh surface, in raw and in upright orientation."""
    scan = ds.scan(ds.scan_ids()[1])  # a rescan: its own frame, not the reference's
    tris = _tris(scan.mesh())
    rng = np.random.default_rng(0)
    for frame in list(scan.frames())[::2]:
        f = frame.upright() if upright else frame
        depth = f.depth()
        assert depth.shape == (f.depth_camera.height, f.depth_camera.width)
        vs, us = np.nonzero(depth)
        pick = rng.choice(len(us), 60, replace=False)
        pts = backproject(depth, f.depth_camera.K, f.pose, np.stack([us[pick], vs[pick]], 1))
        assert np.median(point_triangle_distance(pts, tris)) < 0.005


def test_upright_frame_is_the_raw_frame_rotated_clockwise(ds):
    frame = next(ds.scan(ds.scan_ids()[0]).frames())
    up = frame.upright()
    np.testing.assert_array_equal(up.color(), np.rot90(frame.color(), 3))
    np.testing.assert_array_equal(up.depth(), np.rot90(frame.depth(), 3))
    assert (up.color_camera.width, up.color_camera.height) == (540, 960)
    assert up.upright() is up
    # the upright camera's up (−y) points to world +Z: the device was held portrait
    assert (-up.pose[:3, 1])[2] > 0.8


def test_rescan_alignment_unchanged_objects_coincide(ds):
    """Column-major rescan→reference transform: unchanged objects land on the reference's."""
    for ref_id in ds.references():
        ref = ds.scan(ref_id)
        ref_mesh = ref.mesh()
        for rescan in ds.meta[ds.references().index(ref_id)]["scans"]:
            scan = ds.scan(rescan["reference"])
            mesh = scan.mesh()
            T = scan.to_reference
            changed = scan.nonrigid | scan.removed | {r.instance_reference for r in scan.rigid}
            unchanged = (set(np.unique(mesh.instance).tolist()) & set(np.unique(ref_mesh.instance).tolist())) \
                - changed - {0}
            assert unchanged
            for oid in unchanged:
                a = transform_points(T, mesh.points[mesh.instance == oid])
                np.testing.assert_allclose(a, ref_mesh.points[ref_mesh.instance == oid], atol=2e-4)
            assert not np.allclose(T, np.eye(4), atol=0.1)  # a non-trivial transform


def test_rescan_changes_are_what_3rscan_json_says(ds):
    kinds = {"rigid": 0, "removed": 0, "nonrigid": 0}
    for ref_id in ds.references():
        ref_mesh = ds.scan(ref_id).mesh()
        for scene_rescan in ds.meta[ds.references().index(ref_id)]["scans"]:
            scan = ds.scan(scene_rescan["reference"])
            mesh, T = scan.mesh(), scan.to_reference
            for change in scan.rigid:
                kinds["rigid"] += 1
                ref_pts = ref_mesh.points[ref_mesh.instance == change.instance_reference]
                own = mesh.points[mesh.instance == change.instance_rescan]  # the rescan's own, unaligned frame
                # rio_lib's reading: the JSON matrix takes the reference object onto the moved one in the
                # rescan's own frame (it contains the scan alignment) …
                np.testing.assert_allclose(transform_points(change.reference_to_rescan, ref_pts), own, atol=2e-4)
                # … its inverse (what RIO::TransformInstance applies) brings the rescan's object back
                np.testing.assert_allclose(transform_points(change.rescan_to_reference, own), ref_pts, atol=2e-4)
                np.testing.assert_allclose(change.rescan_to_reference, invert_rigid(change.reference_to_rescan))
                # and the motion within the reference frame composes with the scan alignment
                moved = transform_points(T, own)
                np.testing.assert_allclose(transform_points(T @ change.reference_to_rescan, ref_pts), moved, atol=2e-4)
                assert not np.allclose(moved, ref_pts, atol=0.05)
            for oid in scan.removed:
                kinds["removed"] += 1
                assert oid in ref_mesh.instance and oid not in mesh.instance
                assert oid not in scan.objects()
            for oid in scan.nonrigid:
                kinds["nonrigid"] += 1
                a = transform_points(T, mesh.points[mesh.instance == oid])
                b = ref_mesh.points[ref_mesh.instance == oid]
                assert a.shape == b.shape and not np.allclose(a, b, atol=0.01)
            new = set(np.unique(mesh.instance).tolist()) - set(np.unique(ref_mesh.instance).tolist())
            assert new, "each rescan brings a new object"
    assert all(kinds.values()), kinds


def test_rooms_differ(ds):
    labels = [sorted(o.label for o in ds.scan(r).objects().values()) for r in ds.references()]
    sizes = [np.ptp(ds.scan(r).mesh().points, axis=0) for r in ds.references()]
    assert labels[0] != labels[1] or not np.allclose(sizes[0], sizes[1], atol=0.05)


def test_unzipped_sequence_folder_reads_the_same(rscan_copy):
    ds = RScan(rscan_copy)
    scan = ds.scan(ds.scan_ids()[0])
    zipped = [(f.index, f.pose, f.color()) for f in scan.frames()]
    with zipfile.ZipFile(scan.path("sequence.zip")) as zf:
        zf.extractall(scan.path("sequence"))
    scan.path("sequence.zip").unlink()
    scan = RScan(rscan_copy).scan(scan.scan_id)
    assert scan.sequence_path.name == "sequence"
    for (i, pose, color), f in zip(zipped, scan.frames()):
        assert i == f.index and (pose == f.pose).all() and (color == f.color()).all()
