"""Parquet shards (zstd, atomic writes, schema metadata), and the safe writers every stage uses.

Every file sgprep writes goes through :func:`sgprep.io.files.replacing` (never through a link,
never half a file; the module docstring there); they are re-exported here, where the stages and
products import them from.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from sgprep.io.files import (create_new, fresh_temp, refuse_link, replacing, write_bytes_atomic,  # noqa: F401
                             write_json_atomic, write_text_atomic)


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(table: pa.Table, path: Path, metadata: dict) -> dict:
    """Write ``table`` to ``path`` atomically (temp name + rename); returns its manifest entry."""
    table = table.replace_schema_metadata({"sgprep": json.dumps(metadata, sort_keys=True)})
    with replacing(path) as fh:
        pq.write_table(table, fh, compression="zstd", row_group_size=50_000)
    return {"rows": table.num_rows, "bytes": path.stat().st_size, "sha256": sha256(path)}
