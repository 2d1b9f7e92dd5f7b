"""Torch-free readers of a dataset's shards for training: which scans, splits and rooms there are
(:class:`ShardIndex`), and the per-scan node-encoder inputs (:func:`load_graphs`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from sgprep.errors import DataError
from sgprep.graphs.io import read_rows
from sgprep.store.layout import locate, read_folder_scan, read_scan, scan_rows


class ShardIndex:
    """The shards of one dataset under ``OUT``: splits, rooms and per-scan files."""

    def __init__(self, out: str | Path, dataset: str):
        self.out, self.dataset = Path(out), dataset
        manifest = self.out / "manifest.json"
        if not manifest.is_file():
            raise DataError(manifest, "is missing", f"run `sgprep project --dataset {dataset}` first")
        section = json.loads(manifest.read_text())["datasets"].get(dataset)
        if not section or "project" not in section:
            raise DataError(manifest, f"has no '{dataset}' projection", f"run `sgprep project --dataset {dataset}`")
        self.splits: dict[str, list[str]] = section["splits"]
        self.scans = sorted(s for s, e in section["project"]["scans"].items() if e["shards"])
        self.room_of = self._rooms()  # also sets has_reference: scans relate to a reference scan (3RScan)

    def _rooms(self) -> dict[str, str]:
        """Scan → room, from ``correspondences``: the reference scan where there is one, else the room."""
        table = pq.read_table(self.out / self.dataset / "correspondences")
        self.has_reference = "reference_id" in table.column_names
        key = "reference_id" if self.has_reference else "room_id"
        return dict(zip(table.column("scan_id").to_pylist(), table.column(key).to_pylist()))

    def split_scans(self, split: str) -> list[str]:
        wanted = set(self.scans) if split == "all" else set(self.splits[split])
        return [s for s in self.scans if s in wanted]

    def shard_path(self, table: str, scan_id: str) -> Path:
        """The file that holds one scan's rows of ``table`` (its per-scan name when none is listed)."""
        where = locate(self.out, self.dataset, table, scan_id)
        return where[0] if where else self.out / self.dataset / table / f"part-{scan_id}.parquet"

    def read(self, table: str, scan_id: str, columns=None):
        """One scan's rows of ``table`` (an Arrow table), per-scan or packed (:mod:`sgprep.store.layout`)."""
        rows = self._listed(table, scan_id, lambda: read_scan(self.out, self.dataset, table, scan_id, columns))
        if rows is None:
            raise DataError(self.shard_path(table, scan_id), "is missing", "rerun the stage that writes it")
        return rows

    def rows(self, table: str, scan_id: str) -> int:
        """How many rows one scan has in ``table``, from the Parquet footer (0 when none is listed)."""
        return self._listed(table, scan_id, lambda: scan_rows(self.out, self.dataset, table, scan_id))

    def _listed(self, table: str, scan_id: str, read):
        """``read()``, with a shard the manifest lists but the disk lacks as one line naming it."""
        try:
            return read()
        except FileNotFoundError:
            raise DataError(self.shard_path(table, scan_id), "is listed in manifest.json but missing",
                            "rerun the stage that writes it") from None


def load_graphs(out: Path, dataset: str, scan_ids: list[str], resolution: int = 64,
                view_features: str | Path | None = None, frame: str = "reference") -> dict[str, dict]:
    """Per scan the node encoder's inputs, as float32 arrays over its nodes (in ``nodes`` order).

    ``ids`` (N,) instance ids; ``P`` (N, resolution, 3) points centred on each node (the shape;
    where the object is lives in ``S``); ``A`` (N, |attributes|) and ``R`` (N, |predicates|) bags
    of words; ``S`` (N, 3) translation to the root; ``views`` object id → its top-K view records
    (frame, pixels, visibility, crop boxes); with ``view_features`` (a folder of
    ``part-<scan>.parquet`` with ``scan_id``, ``object_id``, ``features``, e.g. DINOv2 CLS tokens of
    the crops, or sgprep's built-in ``object_view_features``) also ``I`` (N, dims), zeros for
    objects never seen, as SceneGraphLoc does.

    ``frame``: ``"reference"`` (default) gives ``P`` and ``S`` of a rescan in its reference scan's
    frame, as the original aligns rescans to their reference before training (datasets without
    reference scans, and scans without a transform, stay in their own frame); ``"scan"`` keeps every
    scan in its own frame.
    """
    if frame not in ("reference", "scan"):
        raise ValueError(f"frame must be 'reference' or 'scan', not {frame!r}")
    graphs = {}
    for scan_id in scan_ids:
        nodes = read_rows(out, dataset, "nodes", scan_id)
        graphs[scan_id] = _graph(out, dataset, scan_id, nodes, resolution, frame == "reference")
        if view_features is not None:
            graphs[scan_id]["I"] = _view_features(Path(view_features), scan_id, nodes)
    return graphs


def _graph(out: Path, dataset: str, scan_id: str, nodes: list[dict], resolution: int, aligned: bool) -> dict:
    rows = {r["node_id"]: r for r in read_rows(out, dataset, "node_points", scan_id)}
    column = f"points_{resolution}"

    def chosen(row: dict, key: str):  # the reference-frame value where asked for and present
        return row[key + "_reference"] if aligned and row.get(key + "_reference") is not None else row[key]

    pts = np.stack([np.asarray(chosen(rows[n["node_id"]], column), np.float32).reshape(-1, 3) for n in nodes])
    table = read_scan(out, dataset, "object_views", scan_id)
    views = {} if table is None else {r["object_id"]: r["views"] for r in table.to_pylist()}
    return {"ids": np.array([n["node_id"] for n in nodes]), "P": pts - pts.mean(1, keepdims=True),
            "S": np.array([chosen(n, "rel_translation") for n in nodes], np.float32),
            "A": np.array([n.get("attr_bow", [0.0]) for n in nodes], np.float32),
            "R": np.array([n["rel_bow"] for n in nodes], np.float32),
            "views": {int(n["node_id"]): views.get(n["node_id"], []) for n in nodes}}


def _view_features(folder: Path, scan_id: str, nodes: list[dict]) -> np.ndarray:
    table = read_folder_scan(folder, scan_id)  # per-scan or packed
    if table is None:
        raise DataError(folder / f"part-{scan_id}.parquet", "is missing",
                        "supply view features for every scan (scan_id, object_id, features)")
    if "embeddings" in table.column_names:  # `sgprep features`' object_embeddings: the mean over the top-K views
        rows = {r["object_id"]: np.mean(np.asarray(r["embeddings"], np.float32), 0).tolist() for r in table.to_pylist()}
    else:
        rows = {r["object_id"]: r["features"] for r in table.to_pylist()}
    dims = len(next(iter(rows.values()))) if rows else 1
    return np.array([rows.get(n["node_id"], [0.0] * dims) for n in nodes], np.float32)
