"""``sgprep check``: clean data checks clean; each corruption is reported with the right file."""

import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sgprep.datasets.check import check_rscan, check_scannet
from sgprep.cli import app
from conftest import REPO
from sgprep.datasets.rscan import RScan


def _first_rescan(root: Path):
    ds = RScan(root)
    return ds, ds.scan(ds.meta[0]["scans"][0]["reference"])


def _rewrite_zip(path: Path, edit):
    """Rebuild a zip with ``edit(name, data) -> bytes | None`` (None drops the member)."""
    with zipfile.ZipFile(path) as zf:
        members = [(n, zf.read(n)) for n in zf.namelist()]
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members:
            new = edit(name, data)
            if new is not None:
                zf.writestr(name, new)


def _findings(report, check):
    return [f for f in report.findings if f.check == check]


def test_generated_data_checks_clean(rscan_root, scannet_root):
    for report in (check_rscan(rscan_root), check_scannet(scannet_root)):
        assert report.ok, [str(f) for f in report.findings]
        assert report.scans > 0


def _edit_json(path: Path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


RSCAN_CORRUPTIONS = {
    "missing-file": lambda ds, scan: scan.path("semseg.v2.json").unlink(),
    "pose-nan": lambda ds, scan: _rewrite_zip(scan.path("sequence.zip"), lambda n, d: b"nan " * 16
                                              if n == "frame-000001.pose.txt" else d),
    "pose-scaled": lambda ds, scan: _rewrite_zip(
        scan.path("sequence.zip"), lambda n, d: "\n".join(" ".join(f"{x * 1.2:.6f}" for x in row) for row in
                                                          np.loadtxt(d.decode().splitlines())[:3]).encode()
        + b"\n0 0 0 1\n" if n == "frame-000002.pose.txt" else d),
    "frame-gap": lambda ds, scan: _rewrite_zip(scan.path("sequence.zip"), lambda n, d: None
                                               if n.startswith("frame-000002.") else d),
    "vertex-count": lambda ds, scan: scan.path("mesh.refined.v2.obj").write_text(
        scan.path("mesh.refined.v2.obj").read_text() + "v 0 0 0\n"),
    "unknown-instance": lambda ds, scan: _edit_json(ds.root / "objects.json", lambda d: next(
        s for s in d["scans"] if s["scan"] == scan.scan_id)["objects"].pop(3)),
    "duplicate-color": lambda ds, scan: _edit_json(ds.root / "objects.json", lambda d: _dup_color(d, scan.scan_id)),
    "relationship": lambda ds, scan: _edit_json(ds.root / "relationships.json", lambda d: next(
        s for s in d["scans"] if s["scan"] == scan.scan_id)["relationships"].append([999, 1, 15, "standing on"])),
    "predicate": lambda ds, scan: _edit_json(ds.root / "relationships.json", lambda d: next(
        s for s in d["scans"] if s["scan"] == scan.scan_id)["relationships"].append([1, 2, 16, "standing on"])),
    "truncated-zip": lambda ds, scan: scan.path("sequence.zip").write_bytes(
        scan.path("sequence.zip").read_bytes()[:5000]),
    "truncated-ply": lambda ds, scan: scan.path("labels.instances.annotated.v2.ply").write_bytes(
        scan.path("labels.instances.annotated.v2.ply").read_bytes()[:-500]),
    "transform": lambda ds, scan: _edit_json(ds.root / "3RScan.json", lambda d: d[0]["scans"][0].update(
        transform=np.array(d[0]["scans"][0]["transform"]).reshape(4, 4).T.reshape(-1).tolist())),
    "info": lambda ds, scan: _rewrite_zip(scan.path("sequence.zip"), lambda n, d: d.replace(
        b"m_frames.size = 5", b"m_frames.size = 7") if n == "_info.txt" else d),
    "info-blank-line": lambda ds, scan: _rewrite_zip(scan.path("sequence.zip"), lambda n, d: d + b"\n\n"
                                                     if n == "_info.txt" else d),
    "segments": lambda ds, scan: _edit_json(scan.path("mesh.refined.0.010000.segs.v2.json"),
                                            lambda d: d["segIndices"].pop()),
}

# corruption → (check name, file the finding must name, words in the problem)
EXPECTED = {
    "missing-file": ("missing-file", "semseg.v2.json", "missing"),
    "pose-nan": ("pose", "sequence.zip", "frame(s) 1 have unusable poses (contains NaN or inf)"),
    "pose-scaled": ("pose", "sequence.zip", "frame(s) 2 have unusable poses (rotation part is not orthonormal"),
    "frame-gap": ("frame-gap", "sequence.zip", "missing frame(s) 2"),
    "vertex-count": ("vertex-count", "mesh.refined.v2.obj", "vertices"),
    "unknown-instance": ("unknown-instance", "labels.instances.annotated.v2.ply", "no objects.json entry"),
    "duplicate-color": ("color", "objects.json", "share ply_color"),
    "relationship": ("relationship", "relationships.json", "unknown object(s) [999]"),
    "predicate": ("predicate", "relationships.json", "predicate id 16"),
    "truncated-zip": ("truncated", "sequence.zip", "zip"),
    "truncated-ply": ("truncated", "labels.instances.annotated.v2.ply", "truncated"),
    "transform": ("scan-entry", "3RScan.json", "column-major"),
    "info": ("info", "_info.txt", "m_frames.size = 7"),
    "info-blank-line": ("sequence", "_info.txt", "is not 'key = value'"),
    "segments": ("segments", "mesh.refined.0.010000.segs.v2.json", "segIndices"),
}


def _dup_color(data, scan_id):
    objs = next(s for s in data["scans"] if s["scan"] == scan_id)["objects"]
    objs[4]["ply_color"] = objs[3]["ply_color"]


@pytest.mark.parametrize("name", sorted(RSCAN_CORRUPTIONS))
def test_each_rscan_corruption_is_reported_with_its_file(rscan_copy, name):
    ds, scan = _first_rescan(rscan_copy)
    RSCAN_CORRUPTIONS[name](ds, scan)
    report = check_rscan(rscan_copy)
    check, filename, words = EXPECTED[name]
    hits = [f for f in _findings(report, check) if filename in f.path and words in f.problem]
    assert hits, [str(f) for f in report.findings]
    assert not report.ok or check == "pose"  # unusable poses: a warning, the stages skip those frames


def test_mismatched_vertex_colour_is_reported(rscan_copy):
    ds, scan = _first_rescan(rscan_copy)
    path = scan.path("labels.instances.annotated.v2.ply")
    lines = path.read_text().split("\n")
    start = lines.index("end_header") + 1
    for k in range(start, start + 30):  # recolour the first vertices (the floor)
        cols = lines[k].split()
        cols[3:6] = ["1", "2", "3"]
        lines[k] = " ".join(cols)
    path.write_text("\n".join(lines))
    report = check_rscan(rscan_copy)
    assert [f for f in _findings(report, "color") if f.path == str(path) and "#010203" in f.problem]


SCANNET_CORRUPTIONS = {
    "truncated": lambda scan: scan.path(".sens").write_bytes(scan.path(".sens").read_bytes()[:-100_000]),
    "aggregation": lambda scan: _edit_json(scan.path(".aggregation.json"), lambda d: d["segGroups"][1]["segments"]
                                           .append(d["segGroups"][0]["segments"][0])),
    "labels": lambda scan: _edit_json(scan.path(".aggregation.json"), lambda d: d["segGroups"][3].update(
        label="tv" if d["segGroups"][3]["label"] != "tv" else "lamp")),
    "missing-file": lambda scan: scan.path("_vh_clean_2.labels.ply").unlink(),
}
SCANNET_EXPECTED = {
    "truncated": (".sens", "truncated"),
    "aggregation": (".aggregation.json", "belongs to objects"),
    "labels": ("_vh_clean_2.labels.ply", "disagrees with the TSV"),
    "missing-file": ("_vh_clean_2.labels.ply", "missing"),
}


@pytest.mark.parametrize("name", sorted(SCANNET_CORRUPTIONS))
def test_each_scannet_corruption_is_reported_with_its_file(scannet_copy, name):
    from sgprep.datasets.scannet import ScanNet

    scan = ScanNet(scannet_copy).scan("scene0000_01")
    if name == "truncated":
        for sub in ("color", "depth", "pose", "intrinsic"):
            for p in (scan.folder / sub).iterdir():
                p.unlink()
            (scan.folder / sub).rmdir()
    SCANNET_CORRUPTIONS[name](scan)
    report = check_scannet(scannet_copy)
    suffix, words = SCANNET_EXPECTED[name]
    hits = [f for f in _findings(report, name) if f.path.endswith("scene0000_01" + suffix) and words in f.problem]
    assert hits, [str(f) for f in report.findings]


def test_scannet_invalid_pose_is_reported(tmp_path):
    from sgprep.sample import write_scannet

    write_scannet(tmp_path, rooms=1, rescans=0, frames=3, seed=1, detail=1.5, invalid_pose=True)
    report = check_scannet(tmp_path)
    assert [f for f in _findings(report, "pose") if "frame(s) 1 have unusable" in f.problem]


def test_cli_exit_codes_and_json(rscan_root, rscan_copy):
    runner = CliRunner()
    ok = runner.invoke(app, ["check", "--dataset", "3rscan", "--root", str(rscan_root), "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["ok"] is True
    ds, scan = _first_rescan(rscan_copy)
    scan.path("semseg.v2.json").unlink()
    bad = runner.invoke(app, ["check", "--dataset", "3rscan", "--root", str(rscan_copy), "--json"])
    assert bad.exit_code == 1
    report = json.loads(bad.stdout)
    assert report["counts"] == {"missing-file": 1}
    assert report["findings"][0]["path"] == str(scan.path("semseg.v2.json"))


def test_cli_bad_input_is_one_line_not_a_traceback(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text((REPO / "configs" / "3rscan.yaml").read_text().replace("rooms: 2", "rooms: 0"))
    result = CliRunner().invoke(app, ["sample", "--dataset", "3rscan", "--out", str(tmp_path / "o"),
                                      "--config", str(cfg)])
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    assert re.search(r"error: .*bad\.yaml: field 'sample\.rooms'", result.output)
