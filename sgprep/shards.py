"""Parquet shards (zstd, atomic writes, schema metadata) and the run manifest."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

TABLES = ("frames", "patches", "frame_objects", "object_views", "correspondences", "id_maps")


def pose_type() -> pa.DataType:
    return pa.list_(pa.float64(), 16)


def schemas(dataset: str, cells: int, levels: int) -> dict[str, pa.Schema]:
    """The Arrow schema of every table (docs/products.md explains each column)."""
    box = pa.list_(pa.int32(), 4)
    view = pa.struct([("frame_idx", pa.int32()), ("pixels", pa.int32()), ("visibility", pa.float32()),
                      ("crops", pa.list_(box, levels)), ("crops_upright", pa.list_(box, levels))])
    patches = [("scan_id", pa.string()), ("frame_idx", pa.int32()), ("labels", pa.list_(pa.uint16(), cells)),
               ("coverage", pa.list_(pa.float32(), cells))]
    if dataset == "3rscan":
        patches.append(("labels_reference", pa.list_(pa.uint16(), cells)))
    corr = ([("scan_id", pa.string()), ("reference_id", pa.string()), ("object_id", pa.uint16()),
             ("change", pa.string()), ("in_reference", pa.bool_()), ("in_scan", pa.bool_()),
             ("rescan_to_reference", pose_type()), ("symmetry", pa.int8())] if dataset == "3rscan" else
            [("scan_id", pa.string()), ("room_id", pa.string()), ("room_scans", pa.list_(pa.string()))])
    return {
        "frames": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()), ("pose", pose_type()),
                             ("visible_objects", pa.int32()), ("labelled_fraction", pa.float32()),
                             ("depth_valid_fraction", pa.float32()), ("depth_agreement", pa.float32()),
                             ("depth_median_error_m", pa.float32())]),
        "patches": pa.schema(patches),
        "frame_objects": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()),
                                    ("object_id", pa.uint16()), ("pixels", pa.int32()), ("bbox", box),
                                    ("visibility", pa.float32())]),
        "object_views": pa.schema([("scan_id", pa.string()), ("object_id", pa.uint16()), ("views", pa.list_(view))]),
        "correspondences": pa.schema(corr),
        "id_maps": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()), ("width", pa.int32()),
                              ("height", pa.int32()), ("png16", pa.binary())]),
    }


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(table: pa.Table, path: Path, metadata: dict) -> dict:
    """Write ``table`` to ``path`` atomically (temp name + rename); returns its manifest entry."""
    path.parent.mkdir(parents=True, exist_ok=True)
    table = table.replace_schema_metadata({"sgprep": json.dumps(metadata, sort_keys=True)})
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd", row_group_size=50_000)
    os.replace(tmp, path)
    return {"rows": table.num_rows, "bytes": path.stat().st_size, "sha256": sha256(path)}


def write_json_atomic(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
