"""``OUT/README.md``: a Hugging Face dataset card, so ``datasets.load_dataset(OUT, "patches")`` reads the
shards with their own dtypes (uint16 labels stay uint16) and their train/val/test splits.

One card config per dataset and table, ``<dataset>-<table>`` (``3rscan-patches``), a name that holds
whatever else OUT holds; while OUT holds one dataset, a second config named ``<table>`` lists the
same files. Its splits list the files of each split's scans. Written after every stage run and
``sgprep pack`` from the manifest, so it always describes what is on disk.

The features keep the shards' Arrow types: ``ds.features``, ``with_format("arrow")`` and
``ds.data`` give uint16 labels. ``with_format("numpy")`` and ``"torch"`` give int64 (and float32 for
floats) in batches: that is ``datasets``' own formatter, which casts every integer array to int64
whatever the features say (a plain ``load_dataset("parquet", …)`` without this card does the same).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import pyarrow as pa
import pyarrow.parquet as pq
import yaml

from sgprep.datasets.splits import SPLITS
from sgprep.store.manifest import MANIFEST, read_manifest, scan_splits, shard_entries
from sgprep.store.shards import write_text_atomic

CARD = "README.md"


def hf_features(schema: pa.Schema) -> list[dict]:
    """A schema as the dataset card's ``features`` list (the YAML ``datasets.Features`` reads)."""
    return [{"name": f.name, **_feature(f.type)} for f in schema]


def _feature(t: pa.DataType) -> dict:
    if pa.types.is_fixed_size_list(t):
        return {**_element(t.value_type), "length": t.list_size}
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return _element(t.value_type)
    if pa.types.is_struct(t):
        return {"struct": [{"name": f.name, **_feature(f.type)} for f in t]}
    return {"dtype": _dtype(t)}


def _element(t: pa.DataType) -> dict:
    """A list's element: a dtype name, a struct's field list, or a nested list's own mapping."""
    inner = _feature(t)
    if set(inner) == {"dtype"}:
        return {"list": inner["dtype"]}
    return {"list": inner["struct"] if "struct" in inner else inner}


def _dtype(t: pa.DataType) -> str:
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "string"
    if pa.types.is_boolean(t):
        return "bool"
    if pa.types.is_binary(t) or pa.types.is_large_binary(t):
        return "binary"
    if pa.types.is_floating(t):
        return {16: "float16", 32: "float32", 64: "float64"}[t.bit_width]
    if pa.types.is_integer(t):
        return str(t)  # int8 … uint64, as datasets names them
    raise ValueError(f"no dataset-card dtype for Arrow type {t}")


def write_card(out: str | Path, on_note: Callable[[str], None] | None = None) -> Path | None:
    """(Re)write ``OUT/README.md`` from ``OUT/manifest.json``; None when there is no manifest yet.
    A shard that is missing or not of its recorded size is left out of the card, and ``on_note``
    told which (one damaged scan never stops the card, nor the run that writes it)."""
    out = Path(out)
    if not (out / MANIFEST).is_file():
        return None
    data = read_manifest(out / MANIFEST)
    configs, infos, left = [], [], []
    for (dataset, table), files in sorted(_shards(out, data, left).items()):
        schema = _schema(out, sorted(set().union(*files.values())), left)  # unreadable ones go to left
        splits = [{"split": s, "path": sorted(files[s] - set(left))} for s in SPLITS if files.get(s, set()) - set(left)]
        if not splits or schema is None:
            continue
        features = hf_features(schema.remove_metadata())
        for name in [f"{dataset}-{table}"] + ([table] if len(data["datasets"]) == 1 else []):
            configs.append({"config_name": name, "data_files": splits})
            infos.append({"config_name": name, "features": features})
    if left and on_note:
        on_note(f"the dataset card {out / CARD} leaves out {len(left)} damaged shard(s), rerun the stage that wrote "
                f"them: {', '.join(left[:5])}{' …' if len(left) > 5 else ''}")
    names = [c["config_name"] for c in configs]
    example = next((n for n in names if n.endswith("patches")), names[0] if names else "3rscan-patches")
    head = yaml.safe_dump({"configs": configs, "dataset_info": infos}, sort_keys=False, width=120)
    body = ("# sgprep shards\n\nGround truth for cross-modal localization on 3D scene graphs, written by sgprep: "
            f"{_layout(data)}. Configs: " + ", ".join(names) + ".\n\n```python\nfrom datasets import load_dataset\n"
            f"ds = load_dataset(\"{out}\", \"{example}\")\n```\n\nLabels and ids keep their stored types (uint16) in "
            "`ds.features` and `ds.with_format(\"arrow\")`; `with_format(\"numpy\")` casts integer arrays to int64 "
            "(that is `datasets`' formatter). Conventions (id 0, orientation, units) are in each shard's `sgprep` "
            "schema metadata and in sgprep's docs/conventions.md.\n")
    path = out / CARD
    write_text_atomic(path, f"---\n{head}---\n\n{body}")
    return path


def _layout(data: dict) -> str:
    """How the tables are stored, in words: per-scan shards, packed files (``sgprep pack``), or both."""
    packed = {shard.get("row_group") is not None for *_, shard in shard_entries(data)}
    if packed == {True}:
        return "Parquet files packed by `sgprep pack`, one row group per scan, per table and split"
    if packed == {True, False}:
        return ("Parquet files packed by `sgprep pack` (one row group per scan), and one shard per scan "
                "for the scans recomputed since")
    return "one Parquet shard per scan and table"


def _shards(out: Path, data: dict, left: list[str]) -> dict[tuple[str, str], dict[str, set[str]]]:
    """(dataset, table) → split → the shard files (relative to OUT) holding its scans; a packed file
    holds many scans and is named once. Files missing or not of their recorded size go to ``left``."""
    split_of = scan_splits(data)
    out_files: dict[tuple[str, str], dict[str, set[str]]] = {}
    sizes: dict[str, bool] = {}
    for dataset, scan_id, table, shard in shard_entries(data):
        split, rel = split_of.get((dataset, scan_id)), shard["path"]
        if split is None:
            continue
        if rel not in sizes:
            path = out / rel
            sizes[rel] = path.is_file() and path.stat().st_size == shard["bytes"]
            if not sizes[rel]:
                left.append(rel)
        if sizes[rel]:
            out_files.setdefault((dataset, table), {}).setdefault(split, set()).add(rel)
    return out_files


def _schema(out: Path, paths: list[str], left: list[str]) -> pa.Schema | None:
    """The schema of the first of ``paths`` whose footer reads; the unreadable ones go to ``left``."""
    for rel in paths:
        try:
            return pq.read_schema(out / rel)
        except (OSError, ValueError):
            left.append(rel)
    return None
