"""Parquet shards (zstd, atomic writes, schema metadata) and atomic JSON files."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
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


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` via a temporary file and a rename: readers see the old file or the new one."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: Path, data) -> None:
    """Write ``data`` as sorted, indented JSON, atomically."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
