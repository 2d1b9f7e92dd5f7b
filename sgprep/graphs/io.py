"""Scene graphs read back from the shards as networkx, and exported as node-link JSON or GraphML.

``load_graph`` returns the identical ``networkx.MultiDiGraph`` that ``sgprep graphs`` built: node
key = instance id, node data = the ``nodes`` row, one multi-edge per ``edges`` row.
"""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import numpy as np

from sgprep.errors import DataError
from sgprep.store.layout import read_scan
from sgprep.store.schemas import graph_table_name
from sgprep.store.shards import replacing, write_text_atomic


def read_rows(out: str | Path, dataset: str, table: str, scan_id: str, source: str = "annotations") -> list[dict]:
    """The rows of one scan's graph table (``nodes``, ``edges`` or ``node_points``)."""
    name = graph_table_name(table, source)
    rows = read_scan(out, dataset, name, scan_id)
    if rows is None:
        raise DataError(Path(out) / dataset / name / f"part-{scan_id}.parquet", "is missing",
                        f"run `sgprep graphs --dataset {dataset}` first")
    return rows.to_pylist()


def graph_from_rows(scan_id: str, nodes: list[dict], edges: list[dict]) -> nx.MultiDiGraph:
    """The networkx graph of one scan from its ``nodes`` and ``edges`` rows (node key = instance id)."""
    graph = nx.MultiDiGraph(scan_id=scan_id)
    for row in nodes:
        data = {k: v for k, v in row.items() if k not in ("scan_id", "node_id")}
        data["attributes"] = {a["category"]: a["words"] for a in data["attributes"]}
        graph.add_node(row["node_id"], **data)
        if row["is_root"]:
            graph.graph["root"] = row["node_id"]
    for row in edges:
        data = {k: v for k, v in row.items() if k not in ("scan_id", "source", "target")}
        graph.add_edge(row["source"], row["target"], key=len(graph.edges), **data)
    return graph


def load_graph(out: str | Path, dataset: str, scan_id: str, source: str = "annotations") -> nx.MultiDiGraph:
    """One scan's scene graph, read back from ``OUT/<dataset>/{nodes,edges}`` (or ``*_sgfusion``)."""
    return graph_from_rows(scan_id, read_rows(out, dataset, "nodes", scan_id, source),
                           read_rows(out, dataset, "edges", scan_id, source))


def load_points(out: str | Path, dataset: str, scan_id: str, resolution: int = 512,
                reference_frame: bool = False, source: str = "annotations") -> dict[int, np.ndarray]:
    """Node id → (resolution, 3) float32 points (scan frame, or the reference scan's frame)."""
    column = f"points_{resolution}" + ("_reference" if reference_frame else "")
    rows = read_rows(out, dataset, "node_points", scan_id, source)
    if rows and column not in rows[0]:
        raise DataError(Path(out) / dataset / "node_points", f"has no column {column}", "check the resolution")
    return {r["node_id"]: np.asarray(r[column], np.float32).reshape(-1, 3) for r in rows if r[column] is not None}


def structure_edges(graph: nx.MultiDiGraph) -> np.ndarray:
    """(E, 2) node ids of the structure graph (S): every annotated pair once, undirected, sorted."""
    pairs = sorted({tuple(sorted((a, b))) for a, b in graph.edges()})
    return np.array(pairs, np.int64).reshape(-1, 2)


def export(graph: nx.MultiDiGraph, path: Path, file_format: str) -> None:
    """Write node-link JSON or GraphML (lists and dicts become JSON strings in GraphML)."""
    if file_format == "json":
        write_text_atomic(path, json.dumps(nx.node_link_data(graph, edges="edges"), sort_keys=True) + "\n")
        return
    flat = nx.MultiDiGraph(**graph.graph)
    enc = lambda d: {k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in d.items()}  # noqa: E731
    flat.add_nodes_from((n, enc(d)) for n, d in graph.nodes(data=True))
    flat.add_edges_from((a, b, k, enc(d)) for a, b, k, d in graph.edges(keys=True, data=True))
    with replacing(path) as fh:
        nx.write_graphml(flat, fh)
