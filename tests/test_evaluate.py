"""``sgprep evaluate`` on the shards of generated rooms, with embeddings whose answer is known."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import load_config
from sgprep.graphs.build import run as build_graphs
from sgprep.products.project import run as project
from sgprep.sample import write_rscan
from sgprep.store.schemas import node_embedding_schema, patch_embedding_schema
from sgprep.train.index import ShardIndex


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("evaluate")
    write_rscan(tmp / "data", rooms=12, rescans=1, frames=4, seed=5, detail=2.0)
    cfg = load_config("3rscan", root=str(tmp / "data"), out=str(tmp / "out"))
    project(cfg)
    build_graphs(cfg)
    return tmp / "out"


def _write(out, tmp_path, embed_patch, embed_node, dataset="3rscan"):
    """Parquet inputs from functions of the ground truth: (room, label) → vector."""
    index = ShardIndex(out, dataset)
    nodes = pq.read_table(out / dataset / "nodes", columns=["scan_id", "node_id"]).to_pylist()
    pq.write_table(pa.Table.from_pylist([{"scan_id": n["scan_id"], "node_id": n["node_id"],
                                          "embedding": embed_node(index.room_of[n["scan_id"]], n["node_id"])}
                                         for n in nodes], node_embedding_schema()), tmp_path / "nodes.parquet")
    rows = []
    for r in pq.read_table(out / dataset / "patches", columns=["scan_id", "frame_idx", "labels"]).to_pylist():
        room = index.room_of[r["scan_id"]]
        rows.append({"scan_id": r["scan_id"], "frame_idx": r["frame_idx"],
                     "embeddings": np.concatenate([embed_patch(room, lab) for lab in r["labels"]]).tolist()})
    pq.write_table(pa.Table.from_pylist(rows, patch_embedding_schema()), tmp_path / "patches.parquet")
    return tmp_path / "patches.parquet", tmp_path / "nodes.parquet"


def _evaluate(out, patches, nodes, tmp_path, dataset="3rscan", *args, code=0) -> dict | str:
    """The report of ``sgprep evaluate`` (or, with ``code`` ≠ 0, its output)."""
    result = CliRunner().invoke(app, ["evaluate", "--dataset", dataset, "--out", str(out), "--patches", str(patches),
                                      "--nodes", str(nodes), "--report", str(tmp_path / "r.json"), *args])
    assert result.exit_code == code, result.output
    return json.loads((tmp_path / "r.json").read_text()) if code == 0 else result.output


def _rows(section: dict):
    """(split, scenario, N, row) of every row of a report section."""
    return [(split, scenario, name, row) for split, scenarios in section.items()
            for scenario, rows in scenarios.items() for name, row in rows.items()]


def _perfect(shards, tmp_path, poison=None):
    """Files of embeddings that tell every (room, instance) apart; ``poison`` edits a patch vector."""
    index = ShardIndex(shards, "3rscan")
    pairs = sorted({(index.room_of[n["scan_id"]], n["node_id"])
                    for n in pq.read_table(shards / "3rscan" / "nodes", columns=["scan_id", "node_id"]).to_pylist()})
    slot = {p: i for i, p in enumerate(pairs)}
    eye = np.eye(len(pairs), dtype=np.float32)
    zero = np.zeros(len(pairs), np.float32)

    def patch(room, lab):
        v = (eye[slot[(room, lab)]] if (room, lab) in slot else zero).copy()
        return poison(v) if poison else v
    return _write(shards, tmp_path, patch, lambda room, node: eye[slot[(room, node)]])


def test_perfect_and_constant_embeddings(shards, tmp_path):
    perfect = _evaluate(shards, *_perfect(shards, tmp_path), tmp_path, "3rscan", "--no-map-images")
    rows = _rows(perfect["retrieval"])
    assert {(split, scenario) for split, scenario, _, _ in rows} == {(s, c) for s in ("val", "test")
                                                                      for c in ("static", "temporal")}
    for split, scenario, name, row in rows:
        assert row["R@1"] == 1.0 and row["queries"] > 0, (split, scenario, name, row)
    assert all(r["R@1"] == 0.0 for *_, r in _rows(perfect["reference"]["tie_rule_control"]))
    assert all(r["chance_R@1"] <= r["R@1"] <= 1.0 for *_, r in _rows(perfect["reference"]["semantic_oracle"]))
    assert perfect["storage_mb_per_scene"] > 0 and perfect["retrieval_threads"] == 1
    assert set(perfect["retrieval_ms_per_query"]) == {name for *_, name, _ in rows}  # a time per candidate count


def test_the_report_is_per_split_with_test_as_headline(shards, tmp_path):
    """val and test are never pooled: each split's rows count its own frames, and each has 'all'."""
    report = _evaluate(shards, *_perfect(shards, tmp_path), tmp_path, "3rscan", "--no-map-images")
    index = ShardIndex(shards, "3rscan")
    assert report["headline"] == "test" and set(report["retrieval"]) == {"val", "test"}
    total = 0
    for split in ("val", "test"):
        frames = sum(index.rows("patches", s) for s in index.split_scans(split))
        assert report["coverage"][split]["frames"] == [frames, frames]
        static = report["retrieval"][split]["static"]
        assert "all" in static and 0 < static["all"]["queries"] <= frames, static
        assert static["all"]["candidates_max"] <= len(index.split_scans(split)) < 50  # the split's own scans only
        total += static["all"]["queries"]
    assert total + report["unlabelled"] == sum(report["coverage"][s]["frames"][0] for s in ("val", "test"))


@pytest.mark.parametrize("where", ["patch", "node"])
@pytest.mark.parametrize("bad", [float("inf"), float("nan")])
def test_one_non_finite_value_is_refused_naming_the_row(shards, tmp_path, where, bad):
    """Once, one inf per frame made every query a hit (R@1 = 1, exit 0)."""
    def poison(v):
        v[0] = bad
        return v
    if where == "patch":
        files = _perfect(shards, tmp_path, poison)
    else:
        files = _perfect(shards, tmp_path)
        table = pq.read_table(files[1]).to_pylist()
        table[5]["embedding"][0] = bad
        pq.write_table(pa.Table.from_pylist(table, node_embedding_schema()), files[1])
    output = " ".join(_evaluate(shards, *files, tmp_path, code=2).split())
    assert "NaN or inf" in output and "scan " in output and ("frame" if where == "patch" else "node") in output



def test_static_with_images_never_sees_its_query_frames(shards, tmp_path):
    """Maps built with images (the default): every (query, target) pair scored has no view of the
    target's objects taken from the query frame itself; a control: the static pairs all would."""
    from sgprep.store.layout import read_scan
    from sgprep.train.benchmark import Options, protocol_of

    report = _evaluate(shards, *_perfect(shards, tmp_path), tmp_path)
    assert set(report["scenarios"]) == {"temporal"} and "static_omitted" in report
    assert all(set(scenarios) == {"temporal"} for section in (report["retrieval"], *report["reference"].values())
               for scenarios in section.values())
    index = ShardIndex(shards, "3rscan")
    view_frames = {s: {(s, v["frame_idx"]) for r in read_scan(shards, "3rscan", "object_views", s).to_pylist()
                       for v in r["views"]} for s in index.scans}
    overlap = {}
    for with_images in (True, False):
        protocol, _ = protocol_of(index, Options(map_images=with_images))
        rooms = protocol.rooms()
        pairs = [(s, row["frame_idx"], target) for split in ("val", "test") for s in index.split_scans(split)
                 for row in index.read("patches", s, ["frame_idx"]).to_pylist()
                 for target in protocol.targets(s, rooms).values() if target]
        overlap[with_images] = [(s, f) in view_frames[t] for s, f, t in pairs]
    assert overlap[True] and not any(overlap[True])
    assert sum(overlap[False]) >= len(overlap[False]) // 2  # the static half: each frame is among its own views


def test_shuffled_embeddings_are_not_perfect(shards, tmp_path):
    """A control: patches that point at the wrong room's objects must not score R@1 = 1."""
    index = ShardIndex(shards, "3rscan")
    rooms = sorted(set(index.room_of.values()))
    shift = {r: rooms[(i + 1) % len(rooms)] for i, r in enumerate(rooms)}
    pairs = sorted({(index.room_of[n["scan_id"]], n["node_id"])
                    for n in pq.read_table(shards / "3rscan" / "nodes", columns=["scan_id", "node_id"]).to_pylist()})
    slot = {p: i for i, p in enumerate(pairs)}
    eye = np.eye(len(pairs), dtype=np.float32)
    zero = np.zeros(len(pairs), np.float32)
    report = _evaluate(shards, *_write(shards, tmp_path, lambda room, lab: eye[slot[(shift[room], lab)]]
                                       if (shift[room], lab) in slot else zero,
                                       lambda room, node: eye[slot[(room, node)]]), tmp_path, "3rscan", "--no-map-images")
    assert all(r["R@1"] < 1.0 for _, scenario, _, r in _rows(report["retrieval"]) if scenario == "static")


def test_scannet_is_evaluated_temporally_only(tmp_path):
    from sgprep.sample import write_scannet

    write_scannet(tmp_path / "data", rooms=9, rescans=1, frames=3, seed=2, detail=2.0, validation=6)
    cfg = load_config("scannet", root=str(tmp_path / "data"), out=str(tmp_path / "out"))
    project(cfg)
    build_graphs(cfg)
    rng = np.random.default_rng(0)
    report = _evaluate(tmp_path / "out", *_write(tmp_path / "out", tmp_path, lambda room, lab: rng.normal(size=4),
                                                 lambda room, node: rng.normal(size=4), "scannet"), tmp_path, "scannet")
    assert {scenario for _, scenario, _, _ in _rows(report["retrieval"])} == {"temporal"}
    assert all(scenario == "temporal" for section in report["reference"].values() for _, scenario, _, _ in _rows(section))
    assert all("all" in rows["temporal"] for rows in report["retrieval"].values())  # 'all' for every split size
