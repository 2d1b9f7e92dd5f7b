"""The Hugging Face dataset card ``OUT/README.md``: the documented call works on the documented output
(both datasets in one OUT, as the README's main job writes), the dtypes are what the docs say, and
the card describes the layout that is on disk, before and after ``sgprep pack``."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import load_config
from sgprep.products.project import run as project

datasets = pytest.importorskip("datasets")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "data.md"


def load(out: Path, config: str, tmp_path: Path):
    return datasets.load_dataset(str(out), config, cache_dir=str(tmp_path / "hf"))


@pytest.fixture(scope="module")
def both(rscan_root, scannet_root, tmp_path_factory) -> Path:
    """One OUT holding both datasets, as after the README's main job."""
    out = tmp_path_factory.mktemp("card") / "out"
    project(load_config("3rscan", root=str(rscan_root), out=str(out)))
    project(load_config("scannet", root=str(scannet_root), out=str(out)))
    return out


def test_the_documented_call_works_on_the_documented_output(both, tmp_path):
    calls = re.findall(r'load_dataset\("out", "([^"]+)"\)', DOCS.read_text())
    assert calls, "docs/data.md shows no load_dataset call"
    for config in calls:
        ds = load(both, config, tmp_path)
        assert sum(d.num_rows for d in ds.values()) == pq.ParquetDataset(both / "3rscan" / "patches").read().num_rows


def test_configs_are_named_by_dataset_and_table_and_by_table_alone_for_one_dataset(both, rscan_root, tmp_path):
    scannet = load(both, "scannet-patches", tmp_path)
    assert sum(d.num_rows for d in scannet.values()) == 4 * 4  # 2 rooms × 2 scans × 4 frames
    with pytest.raises(ValueError, match="3rscan-patches"):  # ambiguous with two datasets: the error lists the names
        load(both, "patches", tmp_path)
    single = tmp_path / "single"
    project(load_config("3rscan", root=str(rscan_root), out=str(single)))
    short, full = load(single, "patches", tmp_path), load(single, "3rscan-patches", tmp_path)
    assert {s: d.num_rows for s, d in short.items()} == {s: d.num_rows for s, d in full.items()}
    card = (single / "README.md").read_text()
    example = re.search(r'load_dataset\("[^"]+", "([^"]+)"\)', card).group(1)
    assert example == "3rscan-patches" and load(single, example, tmp_path)


def test_dtypes_are_what_the_docs_say(both, tmp_path):
    """uint16 in the features and in Arrow; int64 from the numpy formatter, which is datasets' own
    doing: a plain Parquet load without the card gives the same."""
    train = load(both, "3rscan-patches", tmp_path)["train"]
    assert train.features["labels"] == datasets.List(datasets.Value("uint16"), length=144)
    assert str(train.with_format("arrow")[:2]["labels"].type.value_type) == "uint16"
    assert str(train.data.schema.field("labels").type.value_type) == "uint16"
    assert train.with_format("numpy")[:2]["labels"].dtype == train.with_format("numpy")[0]["labels"].dtype == np.int64
    assert train.with_format("numpy")[:2]["labels"].shape == (2, 144)
    if datasets.config.TORCH_AVAILABLE:
        import torch
        assert train.with_format("torch")[:2]["labels"].dtype == torch.int64
    assert train.with_format("numpy", dtype=np.uint16).select_columns(["labels"])[:2]["labels"].dtype == np.uint16
    plain = datasets.load_dataset("parquet", data_files=str(both / "3rscan" / "patches" / "*.parquet"),
                                  cache_dir=str(tmp_path / "hf"))["train"]
    assert plain.features["labels"] == train.features["labels"]
    assert plain.with_format("numpy")[:2]["labels"].dtype == np.int64  # without the card too: datasets casts


def test_after_pack_the_card_describes_packed_files_and_still_loads(both, tmp_path):
    out = Path(shutil.copytree(both, tmp_path / "out"))
    configs = ("3rscan-patches", "scannet-patches", "3rscan-object_views")
    rows = {c: sum(d.num_rows for d in load(out, c, tmp_path).values()) for c in configs}
    assert "one Parquet shard per scan" in (out / "README.md").read_text()  # the control: before packing
    result = CliRunner().invoke(app, ["pack", str(out)])
    assert result.exit_code == 0, result.output
    card = (out / "README.md").read_text()
    assert "one Parquet shard per scan" not in card and "packed by `sgprep pack`" in card
    assert "part-" not in card and re.search(r"packed-train-00000-[0-9a-f]{16}\.parquet", card)
    assert {c: sum(d.num_rows for d in load(out, c, tmp_path).values()) for c in rows} == rows
