"""``OUT/README.md``: a Hugging Face dataset card, so ``datasets.load_dataset(OUT, "patches")`` reads the
shards with their own dtypes (uint16 labels stay uint16) and their train/val/test splits.

One card config per table: named ``<table>`` when OUT holds one dataset, ``<dataset>-<table>``
when it holds several; its splits list the shards of each split's scans. Written after every stage
run from the manifest, so it always describes what is on disk.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import yaml

from sgprep.store.manifest import MANIFEST, read_manifest
from sgprep.store.shards import write_text_atomic

CARD = "README.md"
SPLITS = ("train", "val", "test")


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


def write_card(out: str | Path) -> Path | None:
    """(Re)write ``OUT/README.md`` from ``OUT/manifest.json``; None when there is no manifest yet."""
    out = Path(out)
    if not (out / MANIFEST).is_file():
        return None
    datasets = read_manifest(out / MANIFEST)["datasets"]
    configs, infos = [], []
    for dataset, section in sorted(datasets.items()):
        for table, files in sorted(_shards(section).items()):
            name = table if len(datasets) == 1 else f"{dataset}-{table}"
            splits = [{"split": s, "path": sorted(set(files[s]))} for s in SPLITS if files.get(s)]  # packed: shared
            if not splits:
                continue
            configs.append({"config_name": name, "data_files": splits})
            first = out / splits[0]["path"][0]
            infos.append({"config_name": name, "features": hf_features(pq.read_schema(first).remove_metadata())})
    head = yaml.safe_dump({"configs": configs, "dataset_info": infos}, sort_keys=False, width=120)
    body = ("# sgprep shards\n\nGround truth for cross-modal localization on 3D scene graphs, written by sgprep: "
            "one Parquet shard per scan and table. Configs: " + ", ".join(c["config_name"] for c in configs) +
            ".\n\n```python\nfrom datasets import load_dataset\nds = load_dataset(\"" + str(out) + "\", \"" +
            (configs[0]["config_name"] if configs else "patches") + "\")\n```\n\nConventions (id 0, orientation, "
            "units) are in each shard's `sgprep` schema metadata and in sgprep's docs/conventions.md.\n")
    path = out / CARD
    write_text_atomic(path, f"---\n{head}---\n\n{body}")
    return path


def _shards(section: dict) -> dict[str, dict[str, list[str]]]:
    """table → split → shard paths (relative to OUT) of every stage of one dataset's section."""
    split_of = {s: name for name in SPLITS for s in section.get("splits", {}).get(name, [])}
    out: dict[str, dict[str, list[str]]] = {}
    for stage in section.values():
        if not isinstance(stage, dict) or "scans" not in stage:
            continue
        for scan_id, entry in stage["scans"].items():
            if scan_id not in split_of:
                continue
            for table, shard in entry.get("shards", {}).items():
                out.setdefault(table, {}).setdefault(split_of[scan_id], []).append(shard["path"])
    return out
