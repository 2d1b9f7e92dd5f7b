"""Parquet shards (zstd, atomic writes, schema metadata) and atomic JSON files.

Every file sgprep writes (shards, the manifest, the card, the report's pages and pictures, exports,
checkpoints, JSON reports) goes through :func:`replacing`: a target that is a symbolic link is
refused (an :class:`~sgprep.errors.OutputError`, run-level), and the bytes go to a fresh temporary
name beside it, created with ``O_EXCL`` and ``O_NOFOLLOW`` (so never an existing file, nor the
target of a link someone left there), then renamed over the target: readers see the old file or
the new one, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from sgprep.errors import OutputError


def sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fresh_temp(path: Path) -> Path:
    """An unused temporary name beside ``path``: hidden (``.`` first, so pyarrow.dataset skips it)
    and ending ``.tmp`` (so a stage run removes it as stale when a crash leaves it behind)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def create_new(path: Path) -> BinaryIO:
    """Open ``path`` for writing only if nothing, not even a symbolic link, is there yet."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    return os.fdopen(os.open(path, flags, 0o666), "wb")  # 0o666: the user's umask decides, as for open()


def refuse_link(path: Path) -> Path:
    """``path``, unless a symbolic link is there (an OutputError): writing through it would change
    its target, and replacing it would drop a link someone made on purpose. A command that writes
    only at its end (a training run) calls it first, so that it stops before the work."""
    if Path(path).is_symlink():
        raise OutputError(path, "is a symbolic link", "remove it: sgprep writes this file itself, never through a link")
    return Path(path)


@contextmanager
def replacing(path: Path) -> Iterator[BinaryIO]:
    """A new file to write that replaces ``path`` when the block ends (its folder created if
    needed); nothing changes on an error. A symbolic link at ``path`` is refused (:func:`refuse_link`)."""
    path = refuse_link(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = fresh_temp(path)
    try:
        with create_new(tmp) as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_shard(table: pa.Table, path: Path, metadata: dict) -> dict:
    """Write ``table`` to ``path`` atomically (temp name + rename); returns its manifest entry."""
    table = table.replace_schema_metadata({"sgprep": json.dumps(metadata, sort_keys=True)})
    with replacing(path) as fh:
        pq.write_table(table, fh, compression="zstd", row_group_size=50_000)
    return {"rows": table.num_rows, "bytes": path.stat().st_size, "sha256": sha256(path)}


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` via a temporary file and a rename (:func:`replacing`)."""
    with replacing(path) as fh:
        fh.write(data)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) via a temporary file and a rename: readers see the old file or the new one."""
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: Path, data) -> None:
    """Write ``data`` as sorted, indented JSON, atomically."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")
