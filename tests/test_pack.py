"""`sgprep pack`: a few files per table, the same rows for every reader, and reruns that keep the
packed scans (or recompute one whose input changed, whose own shard then wins)."""

from __future__ import annotations

import shutil

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import load_config
from sgprep.graphs.build import run as build_graphs
from sgprep.graphs.io import load_graph
from sgprep.products.project import run as project
from sgprep.store.layout import read_scan
from sgprep.train.index import ShardIndex, load_graphs


def _rows(out, tables=("patches", "frame_objects", "object_views", "nodes", "edges", "node_points")):
    index = ShardIndex(out, "3rscan")
    return {(t, s): read_scan(out, "3rscan", t, s).to_pylist() for t in tables for s in index.scans}


@pytest.fixture()
def packed(rscan_root, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(rscan_root, root)
    cfg = load_config("3rscan", root=str(root), out=str(tmp_path / "out"))
    project(cfg)
    build_graphs(cfg)
    before = _rows(tmp_path / "out")
    files = len(list((tmp_path / "out").rglob("*.parquet")))
    result = CliRunner().invoke(app, ["pack", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    return cfg, tmp_path / "out", before, files


def test_pack_merges_shards_and_every_reader_sees_the_same_rows(packed):
    cfg, out, before, files = packed
    left = sorted(p.name for p in out.rglob("*.parquet"))
    assert len(left) < files and all(name.startswith("packed-") for name in left)
    assert _rows(out) == before
    for path in out.rglob("packed-*.parquet"):  # one row group per scan
        meta = pq.ParquetFile(path).metadata
        assert meta.num_row_groups == len({r["scan_id"] for r in pq.read_table(path, columns=["scan_id"]).to_pylist()}) \
            or meta.num_rows == 0
    index = ShardIndex(out, "3rscan")
    scan = index.scans[0]
    assert load_graph(out, "3rscan", scan).number_of_nodes() == len(before[("nodes", scan)])
    assert len(load_graphs(out, "3rscan", [scan])[scan]["ids"]) == len(before[("nodes", scan)])
    assert index.rows("patches", scan) == len(before[("patches", scan)])


def test_reruns_keep_packed_scans_and_a_changed_scan_gets_its_own_shard(packed):
    cfg, out, before, _ = packed
    packed_files = {p: p.read_bytes() for p in out.rglob("packed-*.parquet")}
    _, results = project(cfg)
    assert all(r.get("reused") for r in results)  # nothing recomputed after packing
    _, results = build_graphs(cfg)
    assert all(r.get("reused") for r in results)
    assert {p: p.read_bytes() for p in out.rglob("packed-*.parquet")} == packed_files
    scan = ShardIndex(out, "3rscan").scans[0]
    seq = cfg.root / scan / "sequence.zip"
    seq.touch()  # a changed input: this scan alone is recomputed
    import os

    os.utime(seq, ns=(seq.stat().st_atime_ns, seq.stat().st_mtime_ns + 10**9))
    _, results = project(cfg)
    assert [r["scan_id"] for r in results if not r.get("reused")] == [scan]
    assert (out / "3rscan" / "patches" / f"part-{scan}.parquet").is_file()
    assert read_scan(out, "3rscan", "patches", scan).to_pylist() == before[("patches", scan)]
    assert _rows(out, ("patches",)) == {k: v for k, v in before.items() if k[0] == "patches"}


def test_packing_again_drops_the_row_groups_of_recomputed_scans(packed):
    import os

    cfg, out, before, _ = packed
    scan = ShardIndex(out, "3rscan").scans[0]
    seq = cfg.root / scan / "sequence.zip"
    os.utime(seq, ns=(seq.stat().st_atime_ns, seq.stat().st_mtime_ns + 10**9))
    project(cfg)  # the scan gets its own shard; its old rows are still inside a packed file
    assert CliRunner().invoke(app, ["pack", str(out)]).exit_code == 0
    import pyarrow.dataset as pds

    rows = pds.dataset(out / "3rscan" / "patches", format="parquet").to_table(columns=["scan_id"]).column(0).to_pylist()
    assert rows.count(scan) == len(before[("patches", scan)])  # not twice
    assert _rows(out) == before
    _, results = project(cfg)
    assert all(r.get("reused") for r in results)  # the rewritten files still verify


def test_feature_folders_of_a_packed_out_still_load(rscan_root, tmp_path):
    torch = pytest.importorskip("torch")
    from sgprep.train import features
    from sgprep.train.data import FrameMapDataset

    cfg = load_config("3rscan", root=str(rscan_root), out=str(tmp_path / "out"))
    project(cfg)
    build_graphs(cfg)
    features.run(cfg)
    out = tmp_path / "out"
    folders = out / "3rscan" / "patch_features", out / "3rscan" / "object_view_features"

    def load():
        items = list(FrameMapDataset(out, "3rscan", "all", folders[0], candidates=3))
        graphs = load_graphs(out, "3rscan", ShardIndex(out, "3rscan").scans, view_features=folders[1])
        return items, graphs

    items, graphs = load()
    assert CliRunner().invoke(app, ["pack", str(out)]).exit_code == 0
    assert not list(folders[0].glob("part-*.parquet"))  # the user-facing feature folders are packed too
    packed_items, packed_graphs = load()
    for a, b in zip(items, packed_items):
        assert torch.equal(a["patch_features"], b["patch_features"])
    assert all((graphs[s]["I"] == packed_graphs[s]["I"]).all() for s in graphs)
