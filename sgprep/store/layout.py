"""Where a scan's rows of a table live, in either layout, and ``sgprep pack``.

* **Per scan** (what the stages write): ``OUT/<dataset>/<table>/part-<scan_id>.parquet``.
* **Packed** (:func:`pack`): each table merged into ``packed-<split>-NNNNN-<sha256>.parquet`` files
  of about ``target_mb`` each (the name ends with the first 16 hex digits of the file's sha256), one
  row group per scan, in scan order; the manifest entry of each scan names its file and ``row_group``. Fewer files (a full 3RScan has ~9k shards) open faster on shared file
  systems and upload to the Hugging Face Hub as they are.

A whole table is read with :func:`table_dataset` (a ``pyarrow.dataset`` of the rows the manifest
lists). Readers of a scan go through :func:`read_scan` / :func:`scan_rows`, which take a scan's own shard when there is
one (a stage rerun after packing writes one) and its packed row group otherwise. Reruns keep packed
scans (their entries still verify: size and sha256 of the packed file); a scan recomputed later gets
its own shard again, and the next ``sgprep pack`` rewrites its split without the old row group.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from sgprep.io.files import inside
from sgprep.store.card import write_card
from sgprep.store.manifest import MANIFEST, read_manifest, scan_splits, shard_entries, shard_problem
from sgprep.store.shards import create_new, fresh_temp, sha256, write_json_atomic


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


def table_dataset(out: str | Path, dataset: str, table: str):
    """A ``pyarrow.dataset.Dataset`` of exactly the rows ``OUT/manifest.json`` lists for ``table``:
    each scan's own shard or its packed row group, once, in scan-id order. The one folder reader
    consistent at every moment: ``pyarrow.dataset("OUT/<dataset>/<table>")`` reads every file in
    the folder, so it sees a scan twice where a packed file and the scan's own shard are both there
    (while a pack swaps the files, after an interrupted pack, and after a stage recomputed a packed
    scan, until the next pack); the manifest, switched atomically, lists each scan once."""
    import pyarrow.dataset as pds
    from pyarrow.fs import LocalFileSystem

    out, fs = Path(out).resolve(), LocalFileSystem()
    data = read_manifest(out / MANIFEST)
    fmt = pds.ParquetFileFormat()
    fragments = [fmt.make_fragment(str(out / shard["path"]), fs, row_groups=None if shard.get("row_group") is None
                                   else [shard["row_group"]])
                 for d, scan_id, t, shard in sorted(shard_entries(data), key=lambda e: e[1])
                 if d == dataset and t == table]
    if not fragments:
        raise FileNotFoundError(out / dataset / table)
    schema = fragments[0].physical_schema.remove_metadata()
    return pds.FileSystemDataset(fragments, schema, fmt, fs)


def scan_rows(out: str | Path, dataset: str, table: str, scan_id: str) -> int:
    """How many rows one scan has in ``table`` (from the Parquet footer; 0 when it has none)."""
    where = locate(out, dataset, table, scan_id)
    if where is None:
        return 0
    meta = pq.ParquetFile(where[0]).metadata
    return meta.num_rows if where[1] is None else meta.row_group(where[1]).num_rows


def pack(out: str | Path, target_mb: float = 256.0) -> dict:
    """Merge every table's per-scan shards under ``OUT`` into packed files (module docstring), update
    the manifest and the dataset card; returns {"shards": merged, "files": written, "left": [why a
    scan's shard was left as it is]}.

    The packed files of a table and split are a function of its scans' rows alone: all its scans in
    scan-id order, cut into files of about ``target_mb``, each named after its sha256. A split whose
    scans are all packed, in files without unused row groups, is kept as it is; any other is
    rewritten whole. Crash-safe: new files are written under hidden temporary names and renamed to
    names no other content can have, the manifest is switched atomically, and only then are the files
    it no longer lists removed. A rerun after an interruption at any moment, or after repairing a
    shard that was left, gives the bytes of one uninterrupted pack."""
    out = Path(out)
    data = read_manifest(out / MANIFEST)
    _settle(out, data)  # what an interrupted pack left
    split_of, left, written = scan_splits(data), [], []
    groups: dict[tuple[str, str, str], list[tuple[str, dict]]] = {}  # (dataset, table, split) → scans
    for dataset, scan_id, table, shard in shard_entries(data):
        groups.setdefault((dataset, table, split_of.get((dataset, scan_id), "other")), []).append((scan_id, shard))
    merged = 0
    try:
        for (dataset, table, split), scans in sorted(groups.items()):
            if not _packed(out, scans):
                todo = _intact(out, scans, left)
                merged += sum(shard.get("row_group") is None for _, shard in todo)
                written += _write_packed(out / dataset / table, split, todo, target_mb * 1e6)
        for tmp, path, *_ in written:
            os.replace(tmp, path)
    finally:
        for tmp, *_ in written:
            tmp.unlink(missing_ok=True)
    for _, path, placed, size, digest in written:
        for group, (shard, rows) in enumerate(placed):
            shard.clear()
            shard.update({"path": str(path.relative_to(out)), "row_group": group, "rows": rows, "bytes": size,
                          "sha256": digest})
    write_json_atomic(out / MANIFEST, data)
    _settle(out, data)
    return {"shards": merged, "files": len(written), "left": left}


def _settle(out: Path, data: dict) -> None:
    """Write the card for the manifest ``data``, then remove the shards, packed files and temporary
    files in its table folders that it does not list (merged by pack, or left by an interrupted one)."""
    write_card(out)
    listed = {out / shard["path"] for *_, shard in shard_entries(data)}
    for dataset in data["datasets"]:
        for path in sorted((out / dataset).glob("*/*")):
            name = path.name
            if not inside(out, path.parent):
                continue  # a linked folder: nothing in it is sgprep's to remove
            stray = name.startswith(("part-", "packed-")) and name.endswith(".parquet") or \
                name.startswith(".") and name.endswith(".tmp")
            if stray and path not in listed and (path.is_file() or path.is_symlink()):
                path.unlink()  # a link itself, never its target


def _packed(out: Path, scans: list[tuple[str, dict]]) -> bool:
    """Whether every scan of a table and split is in a packed file whose every row group is in use."""
    users: dict[str, int] = {}
    for _, shard in scans:
        if shard.get("row_group") is None:
            return False
        users[shard["path"]] = users.get(shard["path"], 0) + 1
    return all(_row_groups(out / rel) == n for rel, n in users.items())


def _row_groups(path: Path) -> int:
    try:
        return pq.ParquetFile(path).metadata.num_row_groups
    except (OSError, ValueError):  # missing or unreadable: the split is rewritten, and the file named then
        return -1


def _intact(out: Path, scans: list[tuple[str, dict]], left: list[str]) -> list[tuple[str, dict]]:
    """The scans, in scan-id order, whose source (own shard or packed file) is as the manifest records
    it; the others stay as they are, and ``left`` says why."""
    problems: dict[str, str | None] = {}
    todo = []
    for scan_id, shard in sorted(scans, key=lambda item: item[0]):
        if shard["path"] not in problems:
            problems[shard["path"]] = shard_problem(out, shard)
        if problems[shard["path"]]:
            left.append(f"{scan_id}: {problems[shard['path']]}")
        else:
            todo.append((scan_id, shard))
    return todo


def _write_packed(folder: Path, split: str, scans: list[tuple[str, dict]], target: float) -> list[tuple]:
    """Write the scans' rows, in order, into packed files of about ``target`` bytes, each under a
    temporary name; returns (temporary name, final name, [(entry, rows)] in row-group order, bytes,
    sha256) per file. On an error no temporary file is left."""
    files: list[list] = []
    try:
        for _, shard in scans:
            rows = _source_rows(folder.parent.parent, shard)
            if not files or files[-1][3].tell() > target:
                _close(files)
                tmp = fresh_temp(folder / f"packed-{split}.parquet")
                sink = create_new(tmp)
                files.append([tmp, [], pq.ParquetWriter(sink, rows.schema, compression="zstd"), sink])
            files[-1][2].write_table(rows, row_group_size=max(1, rows.num_rows))
            files[-1][1].append((shard, rows.num_rows))
        _close(files)
    except BaseException:
        for tmp, _, writer, sink in files:
            writer.close()
            sink.close()
            tmp.unlink(missing_ok=True)
        raise
    done = []
    for n, (tmp, placed, _, _) in enumerate(files):
        digest = sha256(tmp)
        done.append((tmp, folder / f"packed-{split}-{n:05d}-{digest[:16]}.parquet", placed, tmp.stat().st_size, digest))
    return done


def _close(files: list[list]) -> None:
    """Finish the last packed file being written (its footer), so its bytes are final."""
    if files and not files[-1][3].closed:
        files[-1][2].close()
        files[-1][3].close()


def _source_rows(out: Path, shard: dict) -> pa.Table:
    """One scan's rows, from its own shard or its packed row group."""
    if shard.get("row_group") is None:
        return pq.read_table(out / shard["path"])
    return pq.ParquetFile(out / shard["path"]).read_row_group(shard["row_group"])
