"""The paper's retrieval protocol on the shards, for any model: patch embeddings of the held-out
frames and node embeddings of the scene graphs in, the Table 1/2 layout out, with its reference rows
(chance, the semantic oracle, a constant-encoder control). ``sgprep evaluate`` and
``sgprep train-minimal`` both report through :func:`evaluate_embeddings`. Torch-free.

Input Parquet (``store.schemas``): ``patch_embedding_schema`` (scan_id, frame_idx, embeddings:
list<float32> of patches × dims, row-major) and ``node_embedding_schema`` (scan_id, node_id,
embedding: list<float32>), as files or folders of files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.dataset as pds

from sgprep.errors import DataError
from sgprep.graphs.io import read_rows
from sgprep.train.index import ShardIndex
from sgprep.train.retrieval import Query, retrieval, with_classes

HELD_OUT = ("val", "test")


def read_patch_embeddings(path: str | Path) -> dict[tuple[str, int], np.ndarray]:
    """(scan id, frame) → flat float32 patch embeddings, from a Parquet file or folder."""
    table = _table(path, ("scan_id", "frame_idx", "embeddings"))
    return {(s, int(f)): np.asarray(e, np.float32) for s, f, e in zip(*(table.column(c).to_pylist()
                                                                        for c in ("scan_id", "frame_idx", "embeddings")))}


def read_node_embeddings(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """scan id → ((M,) node ids, (M, D) embeddings), from a Parquet file or folder."""
    table = _table(path, ("scan_id", "node_id", "embedding"))
    rows: dict[str, list] = {}
    for s, n, e in zip(*(table.column(c).to_pylist() for c in ("scan_id", "node_id", "embedding"))):
        rows.setdefault(s, []).append((n, e))
    out = {}
    for s, items in rows.items():
        dims = {len(e) for _, e in items}
        if len(dims) != 1:
            raise DataError(path, f"scan {s}: node embeddings of different lengths {sorted(dims)}", "use one width")
        out[s] = (np.array([n for n, _ in items]), np.asarray([e for _, e in items], np.float32))
    return out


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


def queries_of(out: Path, dataset: str, index: ShardIndex, patches: dict[tuple[str, int], np.ndarray]) -> list[Query]:
    """The held-out frames that have patch embeddings, with their ground-truth patch labels."""
    queries = []
    for split in HELD_OUT:
        for scan_id in index.split_scans(split):
            for row in index.read("patches", scan_id, ["frame_idx", "labels"]).to_pylist():
                flat = patches.get((scan_id, row["frame_idx"]))
                if flat is None:
                    continue
                cells = len(row["labels"])
                if flat.size % cells:
                    raise DataError(f"{scan_id} frame {row['frame_idx']}", f"has {flat.size} numbers, not a multiple "
                                    f"of its {cells} patches", "flatten patches × dims row-major")
                queries.append(Query(scan_id, row["frame_idx"], flat.reshape(cells, -1), np.asarray(row["labels"])))
    if not queries:
        raise DataError(index.out / "manifest.json", "has no val/test frame with patch embeddings",
                        "embed the frames of the val and test splits")
    return queries


def evaluate_embeddings(out: str | Path, dataset: str, patches: dict[tuple[str, int], np.ndarray],
                        nodes: dict[str, tuple[np.ndarray, np.ndarray]], seed: int = 0) -> dict:
    """The report: ``retrieval.<static|temporal>.<N10|N50|all>`` (R@1/3/5, chance, queries,
    candidates), ``reference.<semantic_oracle|constant>`` in the same layout, ``unlabelled``,
    ``storage_mb_per_scene`` and ``retrieval_ms_per_query``."""
    out = Path(out)
    index = ShardIndex(out, dataset)
    queries = queries_of(out, dataset, index, patches)
    split_of = {s: split for split in ("train", *HELD_OUT) for s in index.splits[split]}
    references = {s for s in index.scans if index.room_of.get(s) == s}  # 3RScan: a room is its reference scan
    embeddings = {s: e for s, (_, e) in nodes.items()}
    result = retrieval(queries, embeddings, split_of, index.room_of, references, seed)
    classes = {s: {int(r["node_id"]): int(r["nyu40"]) for r in read_rows(out, dataset, "nodes", s)} for s in nodes}
    node_classes = {s: np.array([classes[s].get(int(i), 0) for i in ids]) for s, (ids, _) in nodes.items()}
    class_of = {(s, n): c for s, m in classes.items() for n, c in m.items()}
    constant_queries = [Query(q.scan_id, q.frame_idx, np.ones_like(q.patches), q.labels) for q in queries]
    reference = {"semantic_oracle": retrieval(with_classes(queries, class_of), embeddings, split_of, index.room_of,
                                              references, seed, node_classes=node_classes),
                 "constant": retrieval(constant_queries, {s: np.ones_like(e) for s, e in embeddings.items()},
                                       split_of, index.room_of, references, seed)}
    storage = np.mean([e.nbytes for e in embeddings.values()]) / 1e6
    # as in the paper, datasets without reference scans (ScanNet) are evaluated temporally only
    scenarios = ("static", "temporal") if index.has_reference else ("temporal",)
    return {"retrieval": {k: v for k, v in result.items() if k in scenarios},
            "reference": {name: {k: v for k, v in r.items() if k in scenarios} for name, r in reference.items()},
            "unlabelled": result["unlabelled"], "storage_mb_per_scene": float(storage),
            "retrieval_ms_per_query": result["retrieval_ms_per_query"]}
