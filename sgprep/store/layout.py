"""Where a scan's rows of a table live, in either layout, and ``sgprep pack``.

* **Per scan** (what the stages write): ``OUT/<dataset>/<table>/part-<scan_id>.parquet``.
* **Packed** (:func:`pack`): each table merged into ``packed-<split>-NNNNN.parquet`` files of about
  ``target_mb`` each, one row group per scan, in scan order; the manifest entry of each scan names
  its file and ``row_group``. Fewer files (a full 3RScan has ~9k shards) open faster on shared file
  systems and upload to the Hugging Face Hub as they are.

Readers go through :func:`read_scan` / :func:`scan_rows`, which take a scan's own shard when there is
one (a stage rerun after packing writes one) and its packed row group otherwise. Reruns keep packed
scans (their entries still verify: size and sha256 of the packed file); a scan recomputed later gets
its own shard again, and the next ``sgprep pack`` drops its old row group from the packed file.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from sgprep.store.manifest import MANIFEST, read_manifest, scan_splits, shard_entries
from sgprep.store.shards import sha256, write_json_atomic



@lru_cache(maxsize=8)
def _index(manifest: Path, size: int, mtime: int) -> dict[tuple[str, str, str], tuple[str, int | None]]:
    """(dataset, table, scan) → (shard path relative to OUT, row group or None), per manifest version."""
    return {(dataset, table, scan_id): (shard["path"], shard.get("row_group"))
            for dataset, scan_id, table, shard in shard_entries(read_manifest(manifest))}


def locate(out: str | Path, dataset: str, table: str, scan_id: str) -> tuple[Path, int | None] | None:
    """(file, row group or None) of one scan's rows of ``table``; None when it has none."""
    out = Path(out)
    part = out / dataset / table / f"part-{scan_id}.parquet"
    if part.is_file():
        return part, None
    manifest = out / MANIFEST
    if not manifest.is_file():
        return None
    stat = manifest.stat()
    found = _index(manifest, stat.st_size, stat.st_mtime_ns).get((dataset, table, scan_id))
    return None if found is None else (out / found[0], found[1])


def read_scan(out: str | Path, dataset: str, table: str, scan_id: str, columns=None) -> pa.Table | None:
    """One scan's rows of ``table`` in either layout; None when it has none."""
    where = locate(out, dataset, table, scan_id)
    if where is None:
        return None
    path, group = where
    return pq.read_table(path, columns=columns) if group is None else \
        pq.ParquetFile(path).read_row_group(group, columns=columns)


def read_folder_scan(folder: str | Path, scan_id: str, columns=None) -> pa.Table | None:
    """One scan's rows from a table folder given by path (e.g. features a user passes): its
    ``part-<scan>.parquet``, or, when the folder is ``OUT/<dataset>/<table>`` of a packed OUT, its
    row group there; None when it has neither."""
    folder = Path(folder)
    part = folder / f"part-{scan_id}.parquet"
    if part.is_file():
        return pq.read_table(part, columns=columns)
    if not (folder.parent.parent / MANIFEST).is_file():
        return None
    return read_scan(folder.parent.parent, folder.parent.name, folder.name, scan_id, columns)


def scan_rows(out: str | Path, dataset: str, table: str, scan_id: str) -> int:
    """How many rows one scan has in ``table`` (from the Parquet footer; 0 when it has none)."""
    where = locate(out, dataset, table, scan_id)
    if where is None:
        return 0
    meta = pq.ParquetFile(where[0]).metadata
    return meta.num_rows if where[1] is None else meta.row_group(where[1]).num_rows


def pack(out: str | Path, target_mb: float = 256.0) -> dict[str, int]:
    """Merge every table's per-scan shards under ``OUT`` into packed files (module docstring) and
    update the manifest; returns {"shards": merged, "files": written}. Scans already packed stay."""
    out = Path(out)
    data = read_manifest(out / MANIFEST)
    split_of = scan_splits(data)
    unpacked: dict[tuple[str, str, str], list[tuple[str, dict]]] = {}  # (dataset, table, split) → scans
    for dataset, scan_id, table, shard in shard_entries(data):
        if shard.get("row_group") is None:
            unpacked.setdefault((dataset, table, split_of.get((dataset, scan_id), "other")), []).append((scan_id, shard))
    written = sum(_write_packed(out, dataset, table, split, sorted(shards, key=lambda item: item[0]), target_mb * 1e6)
                  for (dataset, table, split), shards in sorted(unpacked.items()))
    _compact(out, data)
    write_json_atomic(out / MANIFEST, data)
    listed = {shard["path"] for *_, shard in shard_entries(data)}
    for path in sorted(out.glob("*/*/part-*.parquet")):
        if str(path.relative_to(out)) not in listed:
            path.unlink()  # merged into a packed file
    return {"shards": sum(len(v) for v in unpacked.values()), "files": written}


def _write_packed(out: Path, dataset: str, table: str, split: str, shards: list[tuple[str, dict]],
                  target: float) -> int:
    """Write the (scan id, shard entry) pairs of one table and split into packed files, in that order,
    and point the entries there; returns the files written."""
    folder = out / dataset / table
    first = len(list(folder.glob(f"packed-{split}-*.parquet")))
    files, writer, size, placed = 0, None, 0.0, []
    for _, shard in shards:
        part = out / shard["path"]
        rows = pq.read_table(part)
        if writer is None or size > target:
            if writer is not None:
                writer.close()
            path = folder / f"packed-{split}-{first + files:05d}.parquet"
            files, size, group = files + 1, 0.0, 0
            writer = pq.ParquetWriter(path, rows.schema, compression="zstd")
        writer.write_table(rows, row_group_size=max(1, rows.num_rows))
        placed.append((shard, path, group, rows.num_rows))
        group += 1
        size += part.stat().st_size
    if writer is not None:
        writer.close()
    digests = {p: (p.stat().st_size, sha256(p)) for p in {p for _, p, _, _ in placed}}
    for shard, path, group, rows in placed:
        shard.clear()
        shard.update({"path": str(path.relative_to(out)), "row_group": group, "rows": rows,
                      "bytes": digests[path][0], "sha256": digests[path][1]})
    return files


def _compact(out: Path, data: dict) -> None:
    """Rewrite packed files that hold row groups no entry points to any more (scans recomputed after
    an earlier pack got their own shards), so no reader ever sees a scan's rows twice."""
    users: dict[str, list[dict]] = {}
    for *_, shard in shard_entries(data):
        if shard.get("row_group") is not None:
            users.setdefault(shard["path"], []).append(shard)
    for rel, shards in users.items():
        path = out / rel
        source = pq.ParquetFile(path)
        if source.metadata.num_row_groups == len(shards):
            continue
        shards.sort(key=lambda sh: sh["row_group"])
        tmp = path.with_name(f".{path.name}.tmp")
        with pq.ParquetWriter(tmp, source.schema_arrow, compression="zstd") as writer:
            for new, shard in enumerate(shards):
                group = source.read_row_group(shard["row_group"])
                writer.write_table(group, row_group_size=max(1, group.num_rows))
                shard["row_group"] = new
        tmp.replace(path)
        size, digest = path.stat().st_size, sha256(path)
        for shard in shards:
            shard["bytes"], shard["sha256"] = size, digest
