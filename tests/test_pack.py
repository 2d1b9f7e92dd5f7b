"""`sgprep pack`: a few files per table, the same rows for every reader, reruns that keep the
packed scans (or recompute one whose input changed, whose own shard then wins), and crash safety:
a pack interrupted at any moment (a signal, a crash at any rename or removal, a missing shard),
then rerun, gives the bytes of an uninterrupted pack, and no reader meets a half-written file."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pyarrow.dataset as pds
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import load_config
from sgprep.graphs.build import run as build_graphs
from sgprep.graphs.io import load_graph
from sgprep.products.project import run as project
from sgprep.store.layout import pack, read_scan, table_dataset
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
    # its old rows are still in a packed file: the folder holds them twice, the manifest once
    rows = len(before[("patches", scan)])
    assert _scan_counts(out)["patches"][scan] == 2 * rows
    assert _manifest_counts(out)["patches"][scan] == rows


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


# -- crash safety: an interrupted pack, rerun, gives the bytes of an uninterrupted one -------------
def _files(out: Path) -> dict[str, bytes]:
    """Every file under OUT but the lock, by path (temporary files included: none may be left)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != ".sgprep.lock"}


def _sgprep(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sgprep", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "COLUMNS": "300"})


def _scan_counts(out: Path) -> dict[str, Counter]:
    """Table folder → rows per scan, as pyarrow.dataset reads the folder (it skips hidden files)."""
    return {folder.name: Counter(pds.dataset(folder, format="parquet").to_table(columns=["scan_id"]).column(0).to_pylist())
            for folder in sorted((out / "3rscan").iterdir()) if folder.is_dir()}


def _listed(out: Path) -> set[Path]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {out / s["path"] for section in manifest["datasets"].values() for stage in section.values()
            if isinstance(stage, dict) for e in stage.get("scans", {}).values() for s in e["shards"].values()}


def _manifest_counts(out: Path) -> dict[str, Counter]:
    """Table → rows per scan, as the manifest's reader (:func:`sgprep.store.layout.table_dataset`) reads it."""
    return {folder.name: Counter(table_dataset(out, "3rscan", folder.name).to_table(columns=["scan_id"]).column(0)
                                 .to_pylist()) for folder in sorted((out / "3rscan").iterdir()) if folder.is_dir()}


def _assert_readable(out: Path, counts: dict[str, Counter]) -> None:
    """No reader meets a half-written file; a reader of a table folder sees every scan once, except
    while the files the manifest lists are being swapped (new files renamed in, old ones not yet gone,
    which no order of renames can avoid); the readers that go through the manifest (sgprep's, and
    table_dataset, the README's) always do."""
    visible = {p for p in (out / "3rscan").glob("*/*.parquet")}
    now = _scan_counts(out)
    if visible == _listed(out):
        assert now == counts
    assert _manifest_counts(out) == counts
    for table, scans in counts.items():
        for scan, rows in scans.items():
            assert read_scan(out, "3rscan", table, scan).num_rows == rows


@pytest.fixture(scope="module")
def staged(rscan_root, tmp_path_factory):
    """(base, reference files, seconds) for ``base/out`` after project and graphs, whose intact copy is
    ``base/stages``, and the files of one uninterrupted ``sgprep pack`` of it, which took that long."""
    base = tmp_path_factory.mktemp("staged")
    cfg = load_config("3rscan", root=str(rscan_root), out=str(base / "out"))
    project(cfg)
    build_graphs(cfg)
    shutil.copytree(base / "out", base / "stages")
    start = time.monotonic()
    assert _sgprep("pack", base / "out", cwd=base).returncode == 0
    return base, _files(base / "out"), time.monotonic() - start


def _fresh(base: Path) -> Path:
    out = base / "out"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(base / "stages", out)
    return out


def test_a_pack_killed_at_any_moment_then_rerun_gives_the_uninterrupted_bytes(staged):
    base, reference, duration = staged
    counts, killed = _scan_counts(_fresh(base)), 0
    for sig in (signal.SIGKILL, signal.SIGINT, signal.SIGTERM):
        for share in (0.35, 0.6, 0.85):  # of an uninterrupted pack: start-up, reading, writing
            out = _fresh(base)
            proc = subprocess.Popen([sys.executable, "-m", "sgprep", "pack", str(out)], cwd=base,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(share * duration)
            if proc.poll() is None:
                killed += 1
                proc.send_signal(sig)
            proc.wait()
            _assert_readable(out, counts)
            rerun = _sgprep("pack", out, cwd=base)
            assert rerun.returncode == 0, rerun.stderr
            assert _files(out) == reference, f"{sig.name} at {share:.0%} of a pack"
    if not killed:
        pytest.skip("every pack finished before it could be interrupted (machine faster than expected)")


class Crash(BaseException):
    """Raised in place of one file operation of a pack: the process stops right there."""


@pytest.mark.parametrize("operation", ["replace", "unlink"])
def test_a_pack_stopped_before_any_rename_or_removal_then_rerun_gives_the_uninterrupted_bytes(staged, monkeypatch,
                                                                                          operation):
    base, reference, _ = staged
    counts = _scan_counts(_fresh(base))
    real = {"replace": os.replace, "unlink": Path.unlink}[operation]
    calls = []
    patch = (lambda *a, **k: (calls.append(a), real(*a, **k))[1])
    with monkeypatch.context() as m:  # how many of them one pack makes
        m.setattr(os, "replace", patch) if operation == "replace" else m.setattr(Path, "unlink", patch)
        pack(base / "out")
    total = len(calls)
    assert total > 3
    for stop in sorted({0, 1, total // 2, total - 2, total - 1}):
        out = _fresh(base)
        calls.clear()

        def crash(*a, **k):
            calls.append(a)
            if len(calls) == stop + 1:
                raise Crash
            return real(*a, **k)

        with monkeypatch.context() as m, pytest.raises(Crash):
            m.setattr(os, "replace", crash) if operation == "replace" else m.setattr(Path, "unlink", crash)
            pack(out)
        _assert_readable(out, counts)
        assert _sgprep("pack", out, cwd=base).returncode == 0
        assert _files(out) == reference, f"stopped at {operation} {stop + 1} of {total}"


def test_a_missing_shard_is_left_unpacked_and_after_repair_the_pack_converges(staged):
    base, reference, _ = staged
    out = _fresh(base)
    counts = _scan_counts(out)
    cfg = load_config("3rscan", root=json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["project"]
                      ["config"]["root"], out=str(out))
    scan = ShardIndex(out, "3rscan").scans[1]
    (out / "3rscan" / "patches" / f"part-{scan}.parquet").unlink()
    result = _sgprep("pack", out, cwd=base)
    assert result.returncode == 1 and f"patches/part-{scan}.parquet is missing" in result.stderr
    assert "Traceback" not in result.stderr
    left = _scan_counts(out)
    assert left["patches"] == counts["patches"] - Counter({scan: counts["patches"][scan]})  # once each, not twice
    assert {t: c for t, c in left.items() if t != "patches"} == {t: c for t, c in counts.items() if t != "patches"}
    _, results = project(cfg)  # the repair: that scan is recomputed, the packed ones kept
    assert [r["scan_id"] for r in results if not r.get("reused")] == [scan]
    assert _sgprep("pack", out, cwd=base).returncode == 0
    assert _files(out) == reference


def test_report_is_refused_while_another_run_holds_out(staged):
    base, _, _ = staged
    out = _fresh(base)
    with open(out / ".sgprep.lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = _sgprep("report", out, cwd=base)
    assert result.returncode == 2 and "in use by another sgprep run" in result.stderr
    assert not (out / "report").exists()
