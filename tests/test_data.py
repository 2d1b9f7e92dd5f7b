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
    assert len(a) == len(b) == 15
    assert {(i["scan_id"], i["frame_idx"]) for i in a}.isdisjoint({(i["scan_id"], i["frame_idx"]) for i in b})
    item = a[0]
    assert item["patch_labels"].shape == (144,) and item["labels_reference"].shape == (144,)
    assert item["candidates"][0] == item["scan_id"] and len(item["candidates"]) == 4  # 2 rooms only: 1 + 3
    assert item["temporal_scan"] not in (None, item["scan_id"])


def _keys(items):
    return [(i["scan_id"], i["frame_idx"]) for i in items]


def test_shuffle_mixes_scans_and_reshuffles_every_epoch(out):
    ds = FrameDataset(out, "3rscan", split="all", candidates=3, shuffle=True, seed=1, buffer=64)
    first = _keys(ds)
    assert sorted(first) == sorted(_keys(FrameDataset(out, "3rscan", split="all", candidates=3)))  # each frame once
    assert len({s for s, _ in first[:8]}) >= 3  # a batch mixes scans: unshuffled, 8 items span 2 scans
    assert _keys(ds) == first  # same seed and epoch: same order
    ds.set_epoch(1)
    second = _keys(ds)
    assert second != first and sorted(second) == sorted(first)
    other_seed = FrameDataset(out, "3rscan", split="all", candidates=3, shuffle=True, seed=2, buffer=64)
    assert _keys(other_seed) != first
    unshuffled = _keys(FrameDataset(out, "3rscan", split="all", candidates=3))
    assert len({s for s, _ in unshuffled[:8]}) <= 2  # the control: without shuffling, batches are one scan's frames


@pytest.mark.parametrize("world_size,workers", [(4, 0), (4, 2), (7, 0), (3, 2)])
def test_every_rank_and_worker_gets_the_same_count(out, world_size, workers):
    total = 30
    counts, seen = [], []
    for rank in range(world_size):
        ds = FrameDataset(out, "3rscan", split="all", candidates=3, shuffle=True, rank=rank, world_size=world_size)
        if workers:
            per_worker = [len(ds.run(w, workers)) for w in range(workers)]
            assert len(set(per_worker)) == 1 and per_worker[0] > 0, per_worker
        got = _keys(DataLoader(ds, batch_size=None, num_workers=workers)) if workers else _keys(ds)
        counts.append(len(got))
        seen += got
    assert len(set(counts)) == 1 and counts[0] >= total / world_size, counts
    assert set(seen) == set(_keys(FrameDataset(out, "3rscan", split="all")))  # padding repeats, never loses


def test_val_split_over_four_ranks_is_never_empty(out):
    ds = [FrameDataset(out, "3rscan", split="val", rank=r, world_size=4) for r in range(4)]
    counts = [len(list(d)) for d in ds]
    assert counts == [len(d) for d in ds] and len(set(counts)) == 1 and counts[0] > 0, counts
    dropped = [_keys(FrameDataset(out, "3rscan", split="val", rank=r, world_size=4, drop_last=True)) for r in range(4)]
    flat = [k for d in dropped for k in d]
    assert len(flat) == len(set(flat)) and len({len(d) for d in dropped}) == 1  # drop_last: no repeats


def test_map_dataset_random_access_returns_the_sequential_items(out):
    ds = FrameMapDataset(out, "3rscan", split="all", candidates=3, features=None, cache_mb=0.001)  # evicts often
    sequential = [ds[k] for k in range(len(ds))]
    for k in [17, 3, 29, 0, 11, 3]:
        item = ds[k]
        assert _keys([item]) == _keys([sequential[k]]) and item["candidates"] == sequential[k]["candidates"]
        assert torch.equal(item["patch_labels"], sequential[k]["patch_labels"])
    item = ds[5]
    item["patch_labels"][:] = 9  # an item is a copy: editing it leaves the dataset unchanged
    assert not torch.equal(ds[5]["patch_labels"], item["patch_labels"])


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


def test_the_dataset_card_loads_every_table_with_its_dtypes(out):
    datasets = pytest.importorskip("datasets")
    import pyarrow.parquet as pq

    from sgprep.store.card import hf_features

    ds = datasets.load_dataset(str(out), "patches")  # OUT/README.md, written by the stage run
    assert sorted(ds) == ["train", "val"] and ds["train"].num_rows + ds["val"].num_rows == 30
    assert ds["train"].features["labels"] == datasets.List(datasets.Value("uint16"), length=144)
    for table in (out / "3rscan").iterdir():  # the card's features are what datasets reads from each schema
        shard = next(table.glob("*.parquet"), None)
        if shard is not None:
            schema = pq.read_schema(shard).remove_metadata()
            assert hf_features(schema) == datasets.Features.from_arrow_schema(schema)._to_yaml_list(), table.name
