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


def _evaluate(out, patches, nodes, tmp_path, dataset="3rscan") -> dict:
    result = CliRunner().invoke(app, ["evaluate", "--dataset", dataset, "--out", str(out), "--patches", str(patches),
                                      "--nodes", str(nodes), "--report", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    return json.loads((tmp_path / "r.json").read_text())


def test_perfect_and_constant_embeddings(shards, tmp_path):
    index = ShardIndex(shards, "3rscan")
    pairs = sorted({(index.room_of[n["scan_id"]], n["node_id"])
                    for n in pq.read_table(shards / "3rscan" / "nodes", columns=["scan_id", "node_id"]).to_pylist()})
    slot = {p: i for i, p in enumerate(pairs)}
    eye = np.eye(len(pairs), dtype=np.float32)
    zero = np.zeros(len(pairs), np.float32)
    perfect = _evaluate(shards, *_write(shards, tmp_path, lambda room, lab: eye[slot[(room, lab)]] if (room, lab) in slot
                                        else zero, lambda room, node: eye[slot[(room, node)]]), tmp_path)
    for scenario in ("static", "temporal"):
        for name, row in perfect["retrieval"][scenario].items():
            assert row["R@1"] == 1.0 and row["queries"] > 0, (scenario, name, row)
    constant = perfect["reference"]["constant"]
    assert all(r["R@1"] == 0.0 for rows in constant.values() for r in rows.values())
    oracle = perfect["reference"]["semantic_oracle"]["static"]
    assert all(r["chance_R@1"] <= r["R@1"] <= 1.0 for r in oracle.values())
    assert perfect["storage_mb_per_scene"] > 0 and perfect["retrieval_ms_per_query"] >= 0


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
                                       lambda room, node: eye[slot[(room, node)]]), tmp_path)
    assert all(r["R@1"] < 1.0 for r in report["retrieval"]["static"].values())


def test_scannet_is_evaluated_temporally_only(tmp_path):
    from sgprep.sample import write_scannet

    write_scannet(tmp_path / "data", rooms=9, rescans=1, frames=3, seed=2, detail=2.0, validation=6)
    cfg = load_config("scannet", root=str(tmp_path / "data"), out=str(tmp_path / "out"))
    project(cfg)
    build_graphs(cfg)
    rng = np.random.default_rng(0)
    report = _evaluate(tmp_path / "out", *_write(tmp_path / "out", tmp_path, lambda room, lab: rng.normal(size=4),
                                                 lambda room, node: rng.normal(size=4), "scannet"), tmp_path, "scannet")
    assert set(report["retrieval"]) == {"temporal"} and report["retrieval"]["temporal"]
    assert all(set(rows) == {"temporal"} for rows in report["reference"].values())
