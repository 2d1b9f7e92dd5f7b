"""The inputs of the retrieval evaluation, read and checked: patch and node embeddings (Parquet, or
a model's output in memory) against the shards under ``OUT``. Torch-free.

Input Parquet (``store.schemas``): ``patch_embedding_schema`` (scan_id, frame_idx, embeddings:
list<float32> of patches × dims, row-major) and ``node_embedding_schema`` (scan_id, node_id,
embedding: list<float32>), as files or folders of files.

One rule for bad embeddings (docs/reliability.md): a row that is wrong (a duplicate key, an id or
scan OUT does not have, a width that differs, NaN or inf) is an error naming the file and the rows
(exit 2); rows that are *missing* (val/test scans without node embeddings, frames without patch
embeddings) are an error too, unless a partial evaluation is asked for (``partial=True``,
``sgprep evaluate --partial``): then each split's coverage is reported and warned about.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.dataset as pds

from sgprep.errors import DataError
from sgprep.train.index import ShardIndex
from sgprep.train.retrieval import Query

HELD_OUT = ("val", "test")
SHOWN = 3  # rows or scans named in a message
MODEL_FIX = "fix the model (an overflow, fp16, a diverged run): non-finite embeddings are not scored"


def _listed(items) -> str:
    items = list(items)
    more = f" and {len(items) - SHOWN} more" if len(items) > SHOWN else ""
    return ", ".join(map(str, items[:SHOWN])) + more


def refuse_non_finite(path, rows: np.ndarray, what: str, names: np.ndarray, fix: str = MODEL_FIX) -> None:
    """Refuse float ``rows`` (R, …) holding a NaN or inf anywhere (once, one inf per frame made every
    query a hit, and a NaN row ranks at random, silently): one DataError naming ``path`` and the
    rows, as ``what`` followed by their ``names`` (R,), e.g. ``"scan X: node"`` and node ids."""
    bad = np.flatnonzero(~np.isfinite(rows.reshape(len(rows), -1)).all(1))
    if len(bad):
        said = "holds" if len(bad) == 1 else f"({len(bad)} rows) hold"
        raise DataError(path, f"{what} {_listed(np.asarray(names)[bad])} {said} NaN or inf", fix)


def read_patch_embeddings(path: str | Path) -> dict[tuple[str, int], np.ndarray]:
    """(scan id, frame) → flat float32 patch embeddings, from a Parquet file or folder; a key
    given twice is an error (DataError naming the rows)."""
    table = _table(path, ("scan_id", "frame_idx", "embeddings"))
    keys = list(zip(table.column("scan_id").to_pylist(), map(int, table.column("frame_idx").to_pylist())))
    _unique(path, keys, "(scan_id, frame_idx)")
    return {k: np.asarray(e, np.float32) for k, e in zip(keys, table.column("embeddings").to_pylist())}


def read_node_embeddings(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """scan id → ((M,) node ids, (M, D) embeddings), from a Parquet file or folder; a (scan, node)
    given twice, or one scan's embeddings of different widths, is an error."""
    table = _table(path, ("scan_id", "node_id", "embedding"))
    scans, ids = table.column("scan_id").to_pylist(), table.column("node_id").to_pylist()
    _unique(path, list(zip(scans, ids)), "(scan_id, node_id)")
    rows: dict[str, list] = {}
    for s, n, e in zip(scans, ids, table.column("embedding").to_pylist()):
        rows.setdefault(s, []).append((n, e))
    out = {}
    for s, items in rows.items():
        dims = {len(e) for _, e in items}
        if len(dims) != 1:
            raise DataError(path, f"scan {s}: node embeddings of different lengths {sorted(dims)}", "use one width")
        out[s] = (np.array([n for n, _ in items]), np.asarray([e for _, e in items], np.float32))
    return out


def _unique(path, keys: list, what: str) -> None:
    seen: dict = {}
    repeated = [(k, seen[k], row) for row, k in enumerate(keys) if seen.setdefault(k, row) != row]
    if repeated:
        raise DataError(path, f"has {len(repeated)} repeated {what} key(s): "
                        + _listed(f"{k} in rows {first} and {row}" for k, first, row in repeated),
                        "write one row per key")


def _table(path: str | Path, columns: tuple[str, ...]):
    path = Path(path)
    if not path.exists():
        raise DataError(path, "is missing", "pass a Parquet file or folder of embeddings")
    try:
        table = pds.dataset(path, format="parquet").to_table()
    except (OSError, ValueError) as err:
        raise DataError(path, f"is not readable Parquet ({err})", "write it with pyarrow") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DataError(path, f"lacks the column(s) {missing}", f"the columns are {list(columns)} (docs/data.md)")
    return table


def check_nodes(index: ShardIndex, nodes: dict[str, tuple[np.ndarray, np.ndarray]],
                known: dict[str, set[int]], source: str) -> int:
    """Refuse node embeddings of scans OUT lacks, of node ids a scan's graph lacks (or missing some),
    of different widths, or not finite; returns the width D. ``known``: scan → its graph's node ids."""
    foreign = sorted(set(nodes) - set(index.scans))
    if foreign:
        raise DataError(source, f"has node embeddings of {len(foreign)} scan(s) that {index.out} has no "
                        f"{index.dataset} projection of: {_listed(foreign)}", "pass the --out and --dataset the "
                        "embeddings were made from")
    for s, (ids, emb) in sorted(nodes.items()):
        unknown, absent = sorted(set(map(int, ids)) - known[s]), sorted(known[s] - set(map(int, ids)))
        if unknown or absent:
            raise DataError(source, f"scan {s}: node ids {_listed(unknown)} are not in its scene graph"
                            if unknown else f"scan {s}: {len(absent)} of its {len(known[s])} nodes have no "
                            f"embedding ({_listed(absent)})", "embed every node of `nodes` (node_id) once")
        refuse_non_finite(source, emb, f"scan {s}: the embedding of node", ids)
    widths = {s: e.shape[1] for s, (_, e) in nodes.items()}
    if len(set(widths.values())) > 1:
        raise DataError(source, f"has node embeddings of widths {sorted(set(widths.values()))} "
                        f"(e.g. scan {min(widths, key=widths.get)})", "use one width")
    return next(iter(widths.values()), 0)


def queries_of(index: ShardIndex, patches: dict[tuple[str, int], np.ndarray], width: int, source: str,
               splits: tuple[str, ...] = HELD_OUT) -> tuple[list[Query], dict]:
    """The held-out frames' queries with their ground-truth patch labels, and per split the
    coverage ``{"frames": [embedded, projected]}``. Patch rows of frames OUT does not have, of a
    width other than the nodes' ``width``, or not finite are refused (DataError)."""
    queries, coverage, wanted = [], {}, set(patches)
    for split in splits:
        projected, before = 0, len(queries)
        for scan_id in index.split_scans(split):
            for row in index.read("patches", scan_id, ["frame_idx", "labels"]).to_pylist():
                projected += 1
                key = (scan_id, row["frame_idx"])
                wanted.discard(key)
                if key in patches:
                    queries.append(_query(key, patches[key], np.asarray(row["labels"]), width, source))
        coverage[split] = {"frames": [len(queries) - before, projected]}
    extra = sorted(k for k in wanted if k[0] not in set(index.split_scans("train")))
    if extra:
        raise DataError(source, f"has {len(extra)} frame(s) that {index.out} has no {index.dataset} val/test "
                        f"projection of: {_listed(f'{s} frame {f}' for s, f in extra)}",
                        "pass the --out and --dataset the embeddings were made from")
    return queries, coverage


def _query(key: tuple[str, int], flat: np.ndarray, labels: np.ndarray, width: int, source: str) -> Query:
    scan_id, frame = key
    if flat.size != len(labels) * width:
        raise DataError(source, f"scan {scan_id} frame {frame}: {flat.size} numbers, not its {len(labels)} "
                        f"patches × the node embeddings' width {width}", "embed patches and nodes into one "
                        "space; flatten patches × dims row-major")
    patches = flat.reshape(len(labels), width)
    refuse_non_finite(source, patches, f"scan {scan_id} frame {frame}: the embedding of patch", np.arange(len(labels)))
    return Query(scan_id, frame, patches, labels)


def coverage_of(index: ShardIndex, nodes: dict, coverage: dict, sources: tuple[str, str], partial: bool,
                maps: str = "node embeddings") -> list[str]:
    """Complete each split's coverage with ``scans`` [with node embeddings, projected]; missing
    rows are an error, or with ``partial`` one warning per short split (returned). ``nodes``: the
    scans of the map (their keys), which ``maps`` names (a baseline's map: its feature table)."""
    warnings = []
    for split, row in coverage.items():
        scans = index.split_scans(split)
        missing = [s for s in scans if s not in nodes]
        row["scans"] = [len(scans) - len(missing), len(scans)]
        (embedded, projected) = row["frames"]
        if not missing and embedded == projected:
            continue
        problem = (f"{split}: {row['scans'][0]} of {len(scans)} scans have {maps}, {embedded} of "
                   f"{projected} frames patch embeddings" + (f" (no {maps} for {_listed(missing)})" if missing else ""))
        if not partial:
            source = sources[1] if missing else sources[0]
            raise DataError(source, f"covers part of the held-out data: {problem}",
                            "embed every val and test frame and scene graph, or pass --partial to score what is there")
        warnings.append(f"partial evaluation, {problem}")
    return warnings
