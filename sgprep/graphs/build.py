"""``sgprep graphs``: one multi-modal 3D scene graph per scan, stored as Parquet.

Per scan: nodes (objects with ≥ ``min_points`` points), edges (every annotated or derived
relationship, multi-label pairs kept, no ``none`` edges) and per-node point clouds at several
resolutions, in the scan's frame and, where there is one, its reference scan's frame.
:func:`graph_scan` is the unit of work; :func:`run` runs it over a dataset. docs/graphs.md
documents every field and rule.
"""

from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa

from sgprep import __version__
from sgprep.config import Config, GraphsConfig
from sgprep.datasets import open_dataset, select_scans
from sgprep.errors import DataError
from sgprep.geometry.boxes import yaw_box
from sgprep.geometry.transforms import transform_points
from sgprep.graphs.io import export, load_graph
from sgprep.graphs.relations import extract
from sgprep.graphs.sampling import cascade
from sgprep.graphs.scene import Scene, annotated_scene
from sgprep.graphs.sgfusion import sgfusion_scene
from sgprep.graphs.vocabulary import VOCAB_FILE, vocabulary
from sgprep.store.manifest import settings_hash
from sgprep.store.output import locked
from sgprep.store.runner import scan_errors
from sgprep.store.schemas import graph_schemas, graph_table_name
from sgprep.store.shards import write_shard
from sgprep.store.stage import Stage, run_stage

#: nyu40 ids of the ScanNet benchmark's 20 classes; ``scannet20`` = 1-based index here, 0 = other.
SCANNET20 = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)


@dataclass(frozen=True)
class GraphJob:
    """Everything :func:`graph_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str
    vocab: dict


def graph_scan(job: GraphJob, threads: int = 1) -> dict:
    """Build and write one scan's graph; returns its manifest entry. Bad data is reported, not raised."""
    report = {"nodes": 0, "edges": 0, "too_few_points": [], "missing_from_objects_json": [], "dropped_edges": {},
              "padded_nodes": 0, "oov_attributes": [], "no_relationships": False, "error": None}
    with scan_errors(job.scan_id, report, job.cfg.out) as failed:
        tables = scan_tables(job, report)
    if report["error"]:
        return failed
    cfg = job.cfg
    meta = {"sgprep_version": __version__, "dataset": cfg.dataset, "resolutions": list(cfg.graphs.resolutions),
            "min_points": cfg.graphs.min_points, "seed": cfg.graphs.seed,
            "attribute_vocabulary": len(job.vocab["attributes"]), "predicates": len(job.vocab["predicates"]),
            "frames": "points in the scan's own frame; *_reference: in its reference scan's frame (3RScan)"}
    shards = {}
    for name, table in tables.items():
        path = Path(cfg.out) / cfg.dataset / graph_table_name(name, cfg.graphs.source) / f"part-{job.scan_id}.parquet"
        shards[name] = {"path": str(path.relative_to(Path(cfg.out))), **write_shard(table, path, {**meta, "table": name})}
    return {"scan_id": job.scan_id, "shards": shards, "report": report}


def scan_tables(job: GraphJob, report: dict) -> dict[str, pa.Table]:
    """The ``nodes``, ``edges`` and ``node_points`` tables of one scan; fills ``report``."""
    cfg, g, vocab = job.cfg, job.cfg.graphs, job.vocab
    scan = open_dataset(cfg.dataset, cfg.root).scan(job.scan_id)
    scene = sgfusion_scene(scan, vocab) if g.source == "sgfusion" else annotated_scene(scan, report)
    nodes = _select_nodes(scene, g.min_points, report, scan.folder)
    edges = _relations(scene, nodes, vocab, g, report)
    root = _root([n for n, _ in nodes], edges, {n: len(p) for n, p in nodes})
    rel_bow = {n: np.zeros(len(vocab["predicates"]), np.float32) for n, _ in nodes}
    for s, _, pid, _ in edges:  # each edge counted once, for its own predicate: no misalignment
        rel_bow[s][pid] += 1
    root_centroid = dict(nodes)[root].mean(0)
    word_index = {w: i for i, w in enumerate(vocab["attributes"])}
    oov: set[str] = set()
    rows, point_rows = [], []
    for oid, pts in nodes:
        samples = cascade(pts, g.resolutions, np.random.default_rng([g.seed, zlib.crc32(job.scan_id.encode()), oid]))
        report["padded_nodes"] += any(padded for _, padded in samples.values())
        row = _node_row(oid, pts, scene, root, root_centroid, rel_bow[oid], samples, scan.dataset.has_reference)
        row.update(_attribute_columns(scene.records[oid], word_index, oov))
        rows.append(row)
        point_rows.append(_point_row(oid, pts, samples, scene.to_ref, scan.dataset.has_reference))
    report["oov_attributes"] = sorted(oov)
    report["nodes"], report["edges"] = len(rows), len(edges)
    schemas = graph_schemas(g.resolutions, scan.dataset.has_reference, vocab)
    sid = job.scan_id
    return {"nodes": pa.Table.from_pylist([{"scan_id": sid, **r} for r in rows], schemas["nodes"]),
            "edges": pa.Table.from_pylist([{"scan_id": sid, **_edge_row(e, vocab)} for e in edges], schemas["edges"]),
            "node_points": pa.Table.from_pylist([{"scan_id": sid, **p} for p in point_rows], schemas["node_points"])}


def _select_nodes(scene: Scene, min_points: int, report: dict, folder: Path) -> list[tuple[int, np.ndarray]]:
    """(id, (n, 3) points) of every object that becomes a node, ascending ids; the others reported."""
    order = np.argsort(scene.instance, kind="stable")
    present, starts = np.unique(scene.instance[order], return_index=True)
    bounds = dict(zip(present.tolist(), zip(starts, np.r_[starts[1:], len(order)])))
    nodes = []
    for oid in sorted(set(present.tolist()) - {0}):
        a, b = bounds[oid]
        if oid not in scene.records:
            report["missing_from_objects_json"].append(oid)
        elif b - a < min_points:
            report["too_few_points"].append(oid)
        else:
            nodes.append((oid, scene.points[order[a:b]]))
    if not nodes:
        raise DataError(folder, f"has no object with ≥ {min_points} points", "lower graphs.min_points")
    return nodes


def _relations(scene: Scene, nodes: list, vocab: dict, g: GraphsConfig, report: dict) -> list[tuple]:
    """The edges kept between nodes: annotated ones, or ones derived from the geometry where the
    scene has none; the dropped ones are counted by reason."""
    objects, num_points = scene.records, {n: len(p) for n, p in nodes}
    raw = scene.edges
    if raw is None:
        boxes = {n: (q.min(0), q.max(0)) for n, q in ((n, transform_points(scene.align, p)) for n, p in nodes)}
        raw = extract(boxes, {n: objects[n].label for n, _ in nodes}, g.close_by_m, g.contact_m)
    keep, dropped = [], Counter()
    for s, o, pid, name in raw:
        if s not in objects or o not in objects:
            dropped["unknown object"] += 1
        elif s == o:
            dropped["self loop"] += 1
        elif s not in num_points or o not in num_points:
            dropped["node filtered (too few points)"] += 1
        elif pid >= len(vocab["predicates"]) or vocab["predicates"][pid] != name:
            dropped["predicate not in the vocabulary"] += 1
        else:
            keep.append((s, o, pid, name))
    report["dropped_edges"] = dict(sorted(dropped.items()))
    return keep


def _root(node_ids: list[int], edges: list[tuple], num_points: dict[int, int]) -> int:
    """SceneGraphLoc's root: the node in most distinct (subject, object) pairs, so a pair annotated
    both ways counts twice (ties: smallest id, as its ``argmax``); no edges: most points."""
    degree = Counter()
    for pair in {(s, o) for s, o, *_ in edges}:
        degree.update(pair)
    if degree:
        return min(node_ids, key=lambda n: (-degree[n], n))
    return min(node_ids, key=lambda n: (-num_points[n], n))


def _obb(scene: Scene, oid: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The annotated box, else a gravity-aligned one found in the room-aligned frame, in the scan frame."""
    if oid in scene.obbs:
        box = scene.obbs[oid]
        return box.centroid, box.axes, box.lengths
    c, axes, lengths = yaw_box(transform_points(scene.align, pts))
    inv = np.linalg.inv(scene.align)
    return transform_points(inv, c[None])[0], axes @ inv[:3, :3].T, lengths


def _node_row(oid: int, pts: np.ndarray, scene: Scene, root: int, root_centroid: np.ndarray,
              rel_bow: np.ndarray, samples: dict, has_reference: bool) -> dict:
    """A ``nodes`` row without its attribute columns."""
    obj = scene.records[oid]
    nyu = int(obj.nyu40)
    centroid = pts.mean(0)
    obb = _obb(scene, oid, pts)
    rel = root_centroid - centroid
    frames = {} if not has_reference else \
        {"rel_translation_reference": None if scene.to_ref is None else (scene.to_ref[:3, :3] @ rel).tolist()}
    return {"node_id": oid, "label": obj.label, "nyu40": nyu,
            "global_id": int(obj.global_id), "eigen13": int(obj.eigen13), "rio27": int(obj.rio27),
            "scannet20": SCANNET20.index(nyu) + 1 if nyu in SCANNET20 else 0,
            "num_points": len(pts), "centroid": centroid.tolist(), "obb_centroid": obb[0].tolist(),
            "obb_axes": obb[1].reshape(-1).tolist(), "obb_lengths": obb[2].tolist(), "is_root": oid == root,
            "rel_translation": rel.tolist(), "rel_bow": rel_bow.tolist(),
            "padded": [r for r in sorted(samples, reverse=True) if samples[r][1]], **frames}


def _attribute_columns(obj, word_index: dict[str, int], oov: set[str]) -> dict:
    """``attributes`` (and ``attr_bow`` over the vocabulary, where it has words); unknown words go to ``oov``."""
    attrs = dict(sorted(obj.attributes.items()))
    bow = np.zeros(len(word_index), np.float32)
    for values in attrs.values():
        for w in values:
            if w in word_index:
                bow[word_index[w]] += 1
            else:
                oov.add(w)
    out = {"attributes": [{"category": k, "words": list(v)} for k, v in attrs.items()]}
    if word_index:
        out["attr_bow"] = bow.tolist()
    return out


def _point_row(oid: int, pts: np.ndarray, samples: dict, to_ref: np.ndarray | None, has_reference: bool) -> dict:
    row = {"node_id": oid}
    for r, (idx, _) in samples.items():
        row[f"points_{r}"] = pts[idx].astype(np.float32).reshape(-1)
        if has_reference:
            row[f"points_{r}_reference"] = None if to_ref is None else \
                transform_points(to_ref, pts[idx]).astype(np.float32).reshape(-1)
    return row


def _edge_row(edge: tuple, vocab: dict) -> dict:
    s, o, pid, name = edge
    row = {"source": s, "target": o, "predicate_id": pid, "predicate": name}
    coarse = vocab.get("coarse")
    if coarse:
        row["coarse_id"] = coarse["names"].index(coarse["map"][name]) if name in coarse["map"] else None
        row["coarse"] = coarse["map"].get(name)
    return row


GRAPH_TABLES = ("nodes", "edges", "node_points")


def run(cfg: Config, rebuild_vocabulary: bool = False, export_format: str | None = None,
        on_scan: Callable[[dict], None] | None = None, force: bool = False,
        on_note: Callable[[str], None] | None = None) -> tuple[Path, list[dict]]:
    """Build the graphs of every selected scan, resuming like ``project`` (the vocabulary and the
    ``graphs`` settings are part of the settings hash), and write the optional exports."""
    with locked(cfg.out):
        return _run(cfg, rebuild_vocabulary, export_format, on_scan, force, on_note)


def _run(cfg: Config, rebuild_vocabulary: bool, export_format: str | None, on_scan, force, on_note):
    splits, scans = select_scans(cfg)
    vocab = vocabulary(cfg, splits, rebuild_vocabulary)
    source = cfg.graphs.source
    settings = settings_hash({"dataset": cfg.dataset, "vocabulary": vocab, **cfg.graphs.model_dump(mode="json")})
    stage = Stage(graph_table_name("graphs", source), tuple(graph_table_name(t, source) for t in GRAPH_TABLES),
                  settings, graph_scan, lambda s: GraphJob(cfg, s, vocab), extra={"vocabulary": f"{cfg.dataset}/{VOCAB_FILE}"})
    manifest, results = run_stage(cfg, stage, splits, scans, on_scan, force, on_note)
    if export_format:
        for r in results:
            if not r["report"]["error"]:
                graph = load_graph(cfg.out, cfg.dataset, r["scan_id"], cfg.graphs.source)
                folder = graph_table_name("graphs", cfg.graphs.source)
                export(graph, Path(cfg.out) / cfg.dataset / folder / f"{r['scan_id']}.{export_format}", export_format)
    return manifest, results
