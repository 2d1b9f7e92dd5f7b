"""``sgprep project`` end to end on generated data."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.dataset as pds
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from conftest import SAMPLE
from sgprep.cli import app
from sgprep.config import load_config
from sgprep.io.images import decode_png16
from sgprep.products.project import run
from sgprep.datasets.rscan import RScan
from sgprep.store.shards import sha256
from test_patches import brute


RUN_LEVEL = {"split", "split_scheme", "jobs"}


def _run(dataset, root, out, **settings):
    cfg = load_config(dataset, root=str(root), out=str(out),
                      **{k if k in RUN_LEVEL else f"project.{k}": v for k, v in settings.items()})
    return run(cfg)


def _table(out, dataset, name):
    return pds.dataset(Path(out) / dataset / name, format="parquet").to_table()


@pytest.fixture(scope="module")
def projected(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("proj")
    manifest, results = _run("3rscan", rscan_root, out, save_id_maps=True, patch_rule="vlsg")
    return out, manifest, results


def test_tables_and_manifest(projected, rscan_root):
    out, manifest_path, results = projected
    section = json.loads(manifest_path.read_text())["datasets"]["3rscan"]
    manifest = section["project"]
    assert set(manifest["scans"]) == set(RScan(rscan_root).scan_ids())
    for entry in manifest["scans"].values():
        assert entry["report"]["error"] is None
        for shard in entry["shards"].values():
            path = out / shard["path"]
            assert sha256(path) == shard["sha256"] and path.stat().st_size == shard["bytes"]
            assert pq.ParquetFile(path).metadata.num_rows == shard["rows"]
            meta = json.loads(pq.read_schema(path).metadata[b"sgprep"])
            assert meta["patch_grid"] == [9, 16] and meta["patch_rule"] == "vlsg" and meta["engine"] == "zbuffer"
    frames = _table(out, "3rscan", "frames")
    assert frames.num_rows == 6 * 5
    assert min(frames.column("depth_agreement").to_pylist()) > 0.99
    assert set(section["splits"]) == {"train", "val", "test"}


def test_vlsg_labels_reproduce_the_rule_on_the_stored_id_maps(projected):
    out = projected[0]
    maps = {(r["scan_id"], r["frame_idx"]): r["png16"] for r in _table(out, "3rscan", "id_maps").to_pylist()}
    patches = _table(out, "3rscan", "patches").to_pylist()
    assert len(maps) == len(patches)
    for row in patches[::7]:
        ids = decode_png16(maps[row["scan_id"], row["frame_idx"]])
        assert ids.shape == (540, 960)
        want, _ = brute(ids, 9, 16, "vlsg")
        assert np.array(row["labels"]).reshape(9, 16).tolist() == want.tolist()


def test_temporal_classes_follow_3rscan_json(projected, rscan_root):
    out = projected[0]
    ds = RScan(rscan_root)
    corr = _table(out, "3rscan", "correspondences").to_pylist()
    by_scan = {}
    for r in corr:
        by_scan.setdefault(r["scan_id"], {})[r["object_id"]] = r
    for scene in ds.meta:
        ref_ids = set(ds.scan(scene["reference"]).objects())
        assert {r["change"] for r in by_scan[scene["reference"]].values()} == {"unchanged"}
        for rescan in scene["scans"]:
            rows = by_scan[rescan["reference"]]
            scan = ds.scan(rescan["reference"])
            for change in scan.rigid:
                row = rows[change.instance_rescan]
                assert row["change"] == "rigid"
                np.testing.assert_allclose(np.array(row["rescan_to_reference"]).reshape(4, 4),
                                           change.rescan_to_reference, atol=1e-9)
            assert {i for i, r in rows.items() if r["change"] == "removed"} == set(rescan["removed"])
            assert {i for i, r in rows.items() if r["change"] == "nonrigid"} == set(rescan["nonrigid"])
            new = {i for i, r in rows.items() if r["change"] == "new"}
            assert new and not new & ref_ids
    # rescan patches against the reference: new objects become 0, everything else is kept
    for row in _table(out, "3rscan", "patches").to_pylist():
        rows = by_scan[row["scan_id"]]
        new = {i for i, r in rows.items() if r["change"] == "new"}
        lab, ref = np.array(row["labels"]), np.array(row["labels_reference"])
        assert (ref[np.isin(lab, list(new))] == 0).all()
        assert (ref[~np.isin(lab, list(new))] == lab[~np.isin(lab, list(new))]).all()


def test_object_views_are_top_k_of_frame_objects(projected):
    out = projected[0]
    fo = _table(out, "3rscan", "frame_objects").to_pylist()
    for view in _table(out, "3rscan", "object_views").to_pylist()[:12]:
        rows = sorted((r for r in fo if r["scan_id"] == view["scan_id"] and r["object_id"] == view["object_id"]),
                      key=lambda r: (-r["pixels"], r["frame_idx"]))[:10]
        assert [v["frame_idx"] for v in view["views"]] == [r["frame_idx"] for r in rows]
        for v, r in zip(view["views"], rows):
            assert v["crops"][0] == r["bbox"]
            x0, y0, x1, y1 = r["bbox"]
            assert v["crops_upright"][0] == [540 - y1, x0, 540 - y0, x1]
            assert v["visibility"] is None or 0 < v["visibility"] <= 1.0 + 1e-6


def test_reruns_are_byte_identical_and_jobs_do_not_matter(rscan_root, projected, tmp_path):
    _run("3rscan", rscan_root, tmp_path / "a", save_id_maps=True, patch_rule="vlsg", jobs=2)
    first = projected[0]
    for path in sorted((first / "3rscan").rglob("*.parquet")):
        twin = tmp_path / "a" / path.relative_to(first)
        assert twin.read_bytes() == path.read_bytes(), path


def _edit_pose(scan, index, edit):
    path = scan.path("sequence.zip")
    with zipfile.ZipFile(path) as zf:
        members = [(n, zf.read(n)) for n in zf.namelist()]
    with zipfile.ZipFile(path, "w") as zf:
        for n, d in members:
            if n == f"frame-{index:06d}.pose.txt":
                d = edit(np.loadtxt(d.decode().splitlines()))
            zf.writestr(n, d)


def test_pose_qa_flags_a_perturbed_pose_and_bad_poses_are_skipped(rscan_copy, tmp_path):
    ds = RScan(rscan_copy)
    scan = ds.scan(ds.scan_ids()[0])

    def perturb(pose):
        c, s = np.cos(0.05), np.sin(0.05)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        pose[:3, :3] = rot @ pose[:3, :3]
        pose[:3, 3] += [0.1, 0.0, 0.05]
        return "\n".join(" ".join(f"{x:.6f}" for x in row) for row in pose).encode()

    _edit_pose(scan, 2, perturb)
    _edit_pose(scan, 4, lambda pose: b"nan " * 16)
    manifest, results = _run("3rscan", rscan_copy, tmp_path / "o", split="train")
    report = next(r for r in results if r["scan_id"] == scan.scan_id)["report"]
    assert report["skipped"] == {"invalid pose": [4]}
    rows = {r["frame_idx"]: r for r in _table(tmp_path / "o", "3rscan", "frames").to_pylist()
            if r["scan_id"] == scan.scan_id}
    assert 4 not in rows
    assert rows[2]["depth_agreement"] < 0.5
    assert all(rows[i]["depth_agreement"] > 0.99 for i in (0, 1, 3))
    totals = json.loads(manifest.read_text())["datasets"]["3rscan"]["project"]["totals"]
    assert totals["skipped"] == 1 and totals["projected"] == 5 * 3 - 1


def test_unreadable_scan_is_reported_not_raised(rscan_copy, tmp_path):
    ds = RScan(rscan_copy)
    scan = ds.scan(ds.scan_ids()[1])
    scan.path("labels.instances.annotated.v2.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    _, results = _run("3rscan", rscan_copy, tmp_path / "o")
    bad = next(r for r in results if r["scan_id"] == scan.scan_id)
    assert "labels.instances.annotated.v2.ply" in bad["report"]["error"] and bad["shards"] == {}
    assert sum(r["report"]["error"] is None for r in results) == len(results) - 1


def test_scannet_products_and_room_grouping(tmp_path):
    from sgprep.sample import write_scannet

    write_scannet(tmp_path / "sn", rooms=2, rescans=1, frames=3, seed=2, detail=1.5, invalid_pose=True)
    manifest, results = _run("scannet", tmp_path / "sn", tmp_path / "o")
    assert all(r["report"]["skipped"] == {"invalid pose": [1]} for r in results)
    patches = _table(tmp_path / "o", "scannet", "patches")
    assert patches.num_rows == 4 * 2 and len(patches.column("labels")[0]) == 24 * 32
    corr = _table(tmp_path / "o", "scannet", "correspondences").to_pylist()
    assert {r["scan_id"]: r["room_scans"] for r in corr}["scene0001_01"] == ["scene0001_00", "scene0001_01"]
    assert "labels_reference" not in patches.schema.names


def test_cli_project_on_the_bundled_sample(tmp_path):
    result = CliRunner().invoke(app, ["project", "--dataset", "3rscan", "--root", str(SAMPLE / "3rscan"),
                                      "--out", str(tmp_path), "--split", "val"])
    assert result.exit_code == 0, result.output
    frames = _table(tmp_path, "3rscan", "frames")
    assert frames.num_rows == 3 * 12


def test_a_rigid_move_may_give_the_object_another_id(rscan_copy, tmp_path):
    """3RScan.json's instance_rescan may differ from instance_reference: the rescan's object then
    corresponds to the reference's id, in correspondences and in labels_reference."""
    import faults as F

    meta = json.loads((rscan_copy / "3RScan.json").read_text())
    rescan_id = meta[0]["scans"][0]["reference"]
    _run("3rscan", rscan_copy, tmp_path / "before")
    labelled = [x for r in _table(tmp_path / "before", "3rscan", "patches").to_pylist() if r["scan_id"] == rescan_id
                for x in r["labels"]]
    moved = [r["instance_rescan"] for r in meta[0]["scans"][0]["rigid"]]
    old = max(moved, key=labelled.count)  # the moved object that labels the most patches
    assert labelled.count(old)
    new = 900
    rigid_index = moved.index(old)
    scan_index = F.rscan_ids(rscan_copy).index(rescan_id)
    F.set_object_id(rscan_copy, scan_index, old, new)
    F.edit_json(rscan_copy / "3RScan.json", lambda d: d[0]["scans"][0]["rigid"][rigid_index].__setitem__(
        "instance_rescan", new))

    def rename(data):
        entry = next(s for s in data["scans"] if s["scan"] == rescan_id)
        for o in entry["objects"]:
            o["id"] = str(new) if o["id"] == str(old) else o["id"]

    F.edit_json(rscan_copy / "objects.json", rename)
    F.edit_json(rscan_copy / "relationships.json", lambda d: [
        r.__setitem__(i, new) for s in d["scans"] if s["scan"] == rescan_id for r in s["relationships"]
        for i in (0, 1) if r[i] == old])
    _run("3rscan", rscan_copy, tmp_path / "o")
    rows = {r["object_id"]: r for r in _table(tmp_path / "o", "3rscan", "correspondences").to_pylist()
            if r["scan_id"] == rescan_id}
    assert rows[new]["change"] == "rigid" and rows[new]["reference_object_id"] == old and rows[new]["in_reference"]
    assert old not in rows  # the reference's object is this rescan's `new`, not a removed one
    patches = [r for r in _table(tmp_path / "o", "3rscan", "patches").to_pylist() if r["scan_id"] == rescan_id]
    seen = [(a, b) for r in patches for a, b in zip(r["labels"], r["labels_reference"]) if a == new]
    assert seen and all(b == old for _, b in seen)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 101, 1000, 30001])
def test_pose_qa_median_equals_numpys(n):
    from sgprep.products.depth_qa import _median

    rng = np.random.default_rng(n)
    for x in (np.abs(rng.normal(0, 0.05, n)), np.round(rng.uniform(0, 0.1, n), 2)):  # ties in the second
        x = x.astype(np.float32)
        assert _median(x) == float(np.median(x))
    assert _median(np.arange(n, dtype=np.float32)[::-1]) == float(np.median(np.arange(n)))


def test_pose_qa_agreement_compares_in_float32_as_numpy_does():
    """Errors equal to the tolerance's float32 count as outside it, as ``float32_errors < tolerance`` says."""
    from sgprep.products.depth_qa import depth_qa

    ds = RScan(SAMPLE / "3rscan")
    scan = ds.scan(ds.scan_ids()[0])
    frame, depth_cam = next(iter(scan.frames())), scan.cameras()[1]
    sensor = frame.depth_m()
    rendered = np.where(sensor > 0, sensor + np.float32(0.25) * (np.arange(sensor.size) % 3).reshape(sensor.shape),
                        0).astype(np.float32)
    err = np.abs(rendered - sensor)[(sensor > 0) & (rendered > 0)]
    tolerance = float(np.nextafter(float(err.max()), 1.0))  # above the largest error, equal to it in float32
    assert np.float32(tolerance) == err.max() and (err < tolerance).mean() < 1
    valid, agreement, median = depth_qa(frame, rendered, depth_cam, tolerance)
    assert agreement == float((err < tolerance).mean()) and median == float(np.median(err))
