"""Loaders over the shards, and reading them with other tools."""

import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from sgprep.config import load_config  # noqa: E402
from sgprep.train.data import FrameDataset, FrameMapDataset, collate  # noqa: E402
from sgprep.products.project import run  # noqa: E402


@pytest.fixture(scope="module")
def out(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    run(load_config("3rscan", root=str(rscan_root), out=str(out)))
    return out


def test_two_workers_yield_every_frame_exactly_once(out):
    ds = FrameDataset(out, "3rscan", split="all", candidates=3)
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate)
    seen = [(s, f) for batch in loader for s, f in zip(batch["scan_id"], batch["frame_idx"])]
    assert len(seen) == len(set(seen)) == 6 * 5
    mapped = FrameMapDataset(out, "3rscan", split="all", candidates=3)
    assert len(mapped) == 30 and {(mapped[i]["scan_id"], mapped[i]["frame_idx"]) for i in range(30)} == set(seen)


def test_batches_carry_the_candidate_graphs(out, rscan_root):
    from functools import partial

    from sgprep.train.index import load_graphs
    from sgprep.graphs.build import run as build_graphs
    from sgprep.datasets import select_scans

    cfg = load_config("3rscan", root=str(rscan_root), out=str(out))
    build_graphs(cfg)
    graphs = load_graphs(out, "3rscan", select_scans(cfg)[1])
    loader = DataLoader(FrameDataset(out, "3rscan", split="all", candidates=3), batch_size=5,
                        collate_fn=partial(collate, graphs=graphs))
    batch = next(iter(loader))
    needed = {s for c in batch["candidates"] for s in c} | set(batch["scan_id"])
    assert needed <= set(batch["graphs"])
    g = batch["graphs"][batch["scan_id"][0]]
    n = len(g["ids"])
    assert g["P"].shape == (n, 64, 3) and g["R"].shape == (n, 41) and g["S"].shape == (n, 3) and len(g["A"]) == n
    viewed = [v for v in g["views"].values() if v]
    assert viewed and len(viewed[0][0]["crops"]) == 3


def test_items_ranks_and_candidates(out):
    a = list(FrameDataset(out, "3rscan", split="all", rank=0, world_size=2))
    b = list(FrameDataset(out, "3rscan", split="all", rank=1, world_size=2))
    assert {i["scan_id"] for i in a}.isdisjoint({i["scan_id"] for i in b}) and len(a) + len(b) == 30
    item = a[0]
    assert item["patch_labels"].shape == (144,) and item["labels_reference"].shape == (144,)
    assert item["candidates"][0] == item["scan_id"] and len(item["candidates"]) == 4  # 2 rooms only: 1 + 3
    assert item["temporal_scan"] not in (None, item["scan_id"])


@pytest.mark.parametrize("tool", ["polars", "duckdb", "datasets"])
def test_other_readers(out, tool):
    pytest.importorskip(tool)
    path = str(out / "3rscan" / "patches" / "*.parquet")
    if tool == "polars":
        import polars as pl
        assert pl.read_parquet(path).height == 30
    elif tool == "duckdb":
        import duckdb
        assert duckdb.sql(f"select count(*) from '{path}'").fetchall() == [(30,)]
    else:
        from datasets import load_dataset
        assert load_dataset("parquet", data_files={"train": path})["train"].num_rows == 30
