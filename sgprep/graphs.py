"""``sgprep graphs``: one multi-modal 3D scene graph per scan (networkx), stored as Parquet.

Per scan: nodes (objects with ≥ ``min_points`` mesh vertices), edges (every annotated or
extracted relationship, multi-label pairs kept, no ``none`` edges), and per-node point clouds at
several resolutions. The attribute vocabulary and predicate list are built once from the training
split and saved to ``OUT/<dataset>/vocabulary.json``, so feature widths never change between
splits or runs. ``load_graph`` turns the shards back into the identical ``networkx.MultiDiGraph``.
docs/graphs.md documents every field and rule.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import networkx as nx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sgprep import __version__
from sgprep.config import Config
from sgprep.errors import DataError
from sgprep.geometry import transform_points
from sgprep.relations import PREDICATES, extract
from sgprep.sampling import cascade
from sgprep.shards import write_json_atomic, write_shard

#: nyu40 ids of the ScanNet benchmark's 20 classes; ``scannet20`` = 1-based index here, 0 = other.
SCANNET20 = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
VOCAB_FILE = "vocabulary.json"


# ---------------------------------------------------------------------------------------------
# vocabulary
# ---------------------------------------------------------------------------------------------
def build_vocabulary(cfg: Config, splits: dict[str, list[str]]) -> dict:
    """Attribute words and predicates from the training split (3RScan ``objects.json``)."""
    from sgprep.pipeline import open_dataset

    ds = open_dataset(cfg)
    train = sorted(splits["train"])
    words: set[str] = set()
    predicates = list(PREDICATES)
    if cfg.dataset == "3rscan":
        predicates = ds.predicates
        for scan_id in train:
            for obj in ds.scan(scan_id).objects().values():
                words.update(w for values in obj.attributes.values() for w in values)
    coarse = None
    if cfg.graphs.predicate_map is not None:
        path = Path(cfg.graphs.predicate_map)
        if not path.is_file():
            raise DataError(path, "is missing", "pass graphs.predicate_map a JSON {predicate: coarse predicate}")
        mapping = json.loads(path.read_text())
        unknown = sorted(set(mapping) - set(predicates))
        if unknown:
            raise DataError(path, f"maps unknown predicates {unknown[:3]}", "use names of relationships.txt")
        coarse = {"map": mapping, "names": sorted(set(mapping.values()))}
    return {"attributes": sorted(words), "predicates": predicates, "coarse": coarse,
            "built_from": {"split": "train", "scans_sha256": hashlib.sha256("\n".join(train).encode()).hexdigest()}}


def vocabulary(cfg: Config, splits: dict, rebuild: bool = False) -> dict:
    """The saved vocabulary of ``OUT/<dataset>/``, built (and saved) on first use or with ``rebuild``."""
    path = Path(cfg.out) / cfg.dataset / VOCAB_FILE
    fresh = build_vocabulary(cfg, splits)
    if path.is_file() and not rebuild:
        saved = json.loads(path.read_text())
        if saved["built_from"] != fresh["built_from"]:
            raise DataError(path, "was built from another training split", "pass --rebuild-vocabulary to replace it")
        if saved.get("coarse") != fresh["coarse"]:
            raise DataError(path, "was built with another predicate_map", "pass --rebuild-vocabulary to replace it")
        return saved
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, fresh)
    return fresh


# ---------------------------------------------------------------------------------------------
# per-scan graph
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GraphJob:
    cfg: Config
    scan_id: str
    vocab: dict


def _yaw_obb(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gravity-aligned box: yaw from the PCA of x, y; returns centre (3,), axes (3, 3) rows, lengths (3,)."""
    xy = points[:, :2] - points[:, :2].mean(0)
    if len(points) >= 3 and np.linalg.matrix_rank(xy) == 2:
        _, vecs = np.linalg.eigh(xy.T @ xy)
        major = vecs[:, 1]
    else:
        major = np.array([1.0, 0.0])
    axes = np.array([[major[0], major[1], 0.0], [-major[1], major[0], 0.0], [0.0, 0.0, 1.0]])
    proj = points @ axes.T
    lo, hi = proj.min(0), proj.max(0)
    return ((lo + hi) / 2) @ axes, axes, hi - lo


def _root(node_ids: list[int], edges: list[tuple], num_points: dict[int, int]) -> int:
    """Most connected node over distinct annotated pairs (ties: smallest id); no edges: most points."""
    degree = Counter()
    for a, b in {tuple(sorted((s, o))) for s, o, *_ in edges}:
        degree[a] += 1
        degree[b] += 1
    if degree:
        return min(node_ids, key=lambda n: (-degree[n], n))
    return min(node_ids, key=lambda n: (-num_points[n], n))


def graph_scan(job: GraphJob, threads: int = 1) -> dict:
    """Build and write one scan's graph; returns its manifest entry. Bad data is reported, not raised."""
    report = {"nodes": 0, "edges": 0, "too_few_points": [], "missing_from_objects_json": [], "dropped_edges": {},
              "padded_nodes": 0, "oov_attributes": [], "no_relationships": False, "error": None}
    try:
        tables = _tables(job, report)
    except DataError as err:
        report["error"] = str(err)
        return {"scan_id": job.scan_id, "shards": {}, "report": report}
    cfg = job.cfg
    meta = {"sgprep_version": __version__, "dataset": cfg.dataset, "resolutions": list(cfg.graphs.resolutions),
            "min_points": cfg.graphs.min_points, "seed": cfg.graphs.seed,
            "attribute_vocabulary": len(job.vocab["attributes"]), "predicates": len(job.vocab["predicates"]),
            "frames": "points in the scan's own frame; *_reference: in its reference scan's frame (3RScan)"}
    shards = {}
    for name, table in tables.items():
        path = Path(cfg.out) / cfg.dataset / table_name(name, cfg.graphs.source) / f"part-{job.scan_id}.parquet"
        shards[name] = {"path": str(path.relative_to(Path(cfg.out))), **write_shard(table, path, {**meta, "table": name})}
    return {"scan_id": job.scan_id, "shards": shards, "report": report}


@dataclass
class _Scene:
    """What a graph is built from, whatever the source: labelled points, object records, edges."""

    points: np.ndarray  # (V, 3) scan frame
    instance: np.ndarray  # (V,) object / segment id, 0 = none
    records: dict  # id → record with .label, .nyu40 (and 3RScan's other classes, attributes)
    edges: list | None  # [(subject, object, predicate id, name)], None = extract geometrically
    obbs: dict  # id → annotated semseg obb
    to_ref: np.ndarray | None  # scan → reference frame (3RScan)
    align: np.ndarray  # scan → room-axis-aligned frame


@dataclass(frozen=True)
class _Predicted:
    label: str
    nyu40: int


SGF_FOLDER = "scene_graph_fusion"  # <scan folder>/scene_graph_fusion/{inseg.ply, predictions.json}


def _annotated(scan, cfg: Config, report: dict) -> _Scene:
    mesh = scan.mesh()
    if cfg.dataset == "3rscan":
        raw = [(r.subject, r.object, r.predicate, r.name) for r in scan.relationships()]
        report["no_relationships"] = not raw
        obbs = {int(gr["id"]): gr["obb"] for gr in scan.seg_groups() if "obb" in gr}
        return _Scene(mesh.points, mesh.instance, scan.objects(), raw, obbs, scan.to_reference, np.eye(4))
    return _Scene(mesh.points, mesh.instance, scan.objects(), None, {}, None, scan.axis_alignment())


def _sgfusion(scan, cfg: Config, vocab: dict, report: dict) -> _Scene:
    """SceneGraphFusion output: surfels labelled by segment, predicted node labels and edge predicates.

    SceneGraphFusion writes 3RScan rescans in their reference scan's frame (it applies the
    ``3RScan.json`` transform); sgprep moves them back so that every table keeps its frame convention.
    """
    from sgprep.ply import read_ply
    from sgprep.text import load_json

    folder = scan.folder / SGF_FOLDER
    ply = read_ply(folder / "inseg.ply")
    if "label" not in ply.vertex:
        raise DataError(folder / "inseg.ply", "has no 'label' (segment id) property", "use SceneGraphFusion's inseg.ply")
    pred = load_json(folder / "predictions.json")
    entry = pred.get(scan.scan_id) or (next(iter(pred.values())) if len(pred) == 1 else None)
    if entry is None:
        raise DataError(folder / "predictions.json", f"has no entry for scan {scan.scan_id}", "rerun SceneGraphFusion")
    argmax = lambda v: max(v, key=v.get) if isinstance(v, dict) else v  # noqa: E731  (full_prop: log-probs)
    nyu = _label_to_nyu40(scan, cfg)
    records = {int(k): _Predicted(argmax(v), nyu.get(argmax(v), 0)) for k, v in entry["nodes"].items()}
    index = {name: i for i, name in enumerate(vocab["predicates"])}
    edges = []
    for key, value in entry["edges"].items():
        s, o = (int(x) for x in key.split("_"))
        names = [n for n, lp in value.items() if lp >= np.log(0.5)] if isinstance(value, dict) else list(value)
        edges += [(s, o, index.get(n, len(index)), n) for n in names if n != "none"]
    points = ply.points
    to_ref = scan.to_reference if cfg.dataset == "3rscan" else None
    if to_ref is not None:
        points = transform_points(np.linalg.inv(to_ref), points)
    align = np.eye(4) if cfg.dataset == "3rscan" else scan.axis_alignment()
    return _Scene(points, ply.vertex["label"].astype(np.int64), records, sorted(edges), {}, to_ref, align)


def _label_to_nyu40(scan, cfg: Config) -> dict[str, int]:
    if cfg.dataset == "scannet":
        return {k: int(r["nyu40id"] or 0) for k, r in scan.dataset.label_map.items()}
    mapping = scan.dataset.class_mapping or {}
    return {label: nyu for label, nyu, _, _ in mapping.values()}


def _tables(job: GraphJob, report: dict) -> dict[str, pa.Table]:
    from sgprep.pipeline import open_dataset

    cfg, g, vocab = job.cfg, job.cfg.graphs, job.vocab
    scan = open_dataset(cfg).scan(job.scan_id)
    scene = _sgfusion(scan, cfg, vocab, report) if g.source == "sgfusion" else _annotated(scan, cfg, report)
    order = np.argsort(scene.instance, kind="stable")
    present, starts = np.unique(scene.instance[order], return_index=True)
    bounds = dict(zip(present.tolist(), zip(starts, np.r_[starts[1:], len(order)])))
    objects, to_ref, align, rscan = scene.records, scene.to_ref, scene.align, cfg.dataset == "3rscan"
    nodes = []
    for oid in sorted(set(present.tolist()) - {0}):
        a, b = bounds[oid]
        if oid not in objects:
            report["missing_from_objects_json"].append(oid)
            continue
        if b - a < g.min_points:
            report["too_few_points"].append(oid)
            continue
        nodes.append((oid, scene.points[order[a:b]]))
    if not nodes:
        raise DataError(scan.folder, f"has no object with ≥ {g.min_points} points", "lower graphs.min_points")
    node_ids = [n for n, _ in nodes]
    num_points = {n: len(p) for n, p in nodes}
    raw = scene.edges
    if raw is None:  # no annotated relations (ScanNet): derive them from the geometry
        aligned = {n: transform_points(align, p) for n, p in nodes}
        boxes = {n: (q.min(0), q.max(0)) for n, q in aligned.items()}
        raw = extract(boxes, {n: objects[n].label for n in node_ids}, g.close_by_m, g.contact_m)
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
    root = _root(node_ids, keep, num_points)
    centroid = {n: p.mean(0) for n, p in nodes}
    word_index = {w: i for i, w in enumerate(vocab["attributes"])}
    oov = set()
    rel_bow = {n: np.zeros(len(vocab["predicates"]), np.float32) for n in node_ids}
    for s, _, pid, _ in keep:  # each edge counted once, for its own predicate: no misalignment
        rel_bow[s][pid] += 1
    rows, point_rows = [], []
    for oid, pts in nodes:
        obj = objects[oid]
        attrs = dict(sorted(getattr(obj, "attributes", {}).items()))
        bow = np.zeros(len(word_index), np.float32)
        for values in attrs.values():
            for w in values:
                if w in word_index:
                    bow[word_index[w]] += 1
                else:
                    oov.add(w)
        if oid in scene.obbs:
            box = scene.obbs[oid]
            obb = (np.asarray(box["centroid"], float), np.asarray(box["normalizedAxes"], float).reshape(3, 3),
                   np.asarray(box["axesLengths"], float))
        else:  # no annotated box: a gravity-aligned one, found in the room-aligned frame
            c, axes, lengths = _yaw_obb(transform_points(align, pts))
            inv = np.linalg.inv(align)
            obb = (transform_points(inv, c[None])[0], axes @ inv[:3, :3].T, lengths)
        rng = np.random.default_rng([g.seed, zlib.crc32(job.scan_id.encode()), oid])
        samples = cascade(pts, g.resolutions, rng)
        report["padded_nodes"] += any(padded for _, padded in samples.values())
        nyu = int(obj.nyu40)
        row = {"node_id": oid, "label": obj.label, "nyu40": nyu,
               "global_id": int(getattr(obj, "global_id", 0)), "eigen13": int(getattr(obj, "eigen13", 0)),
               "rio27": int(getattr(obj, "rio27", 0)),
               "scannet20": SCANNET20.index(nyu) + 1 if nyu in SCANNET20 else 0,
               "attributes": [{"category": k, "words": list(v)} for k, v in attrs.items()],
               "num_points": len(pts), "centroid": centroid[oid].tolist(), "obb_centroid": obb[0].tolist(),
               "obb_axes": obb[1].reshape(-1).tolist(), "obb_lengths": obb[2].tolist(), "is_root": oid == root,
               "rel_translation": (centroid[root] - centroid[oid]).tolist(), "rel_bow": rel_bow[oid].tolist(),
               "padded": [r for r in sorted(samples, reverse=True) if samples[r][1]]}
        if word_index:
            row["attr_bow"] = bow.tolist()
        rows.append(row)
        prow = {"node_id": oid}
        for r, (idx, _) in samples.items():
            prow[f"points_{r}"] = pts[idx].astype(np.float32).reshape(-1)
            if rscan:
                prow[f"points_{r}_reference"] = None if to_ref is None else \
                    transform_points(to_ref, pts[idx]).astype(np.float32).reshape(-1)
        point_rows.append(prow)
    report["oov_attributes"] = sorted(oov)
    report["nodes"], report["edges"] = len(rows), len(keep)
    coarse = vocab.get("coarse")
    edge_rows = [{"source": s, "target": o, "predicate_id": pid, "predicate": name,
                  **({"coarse_id": coarse["names"].index(coarse["map"][name]) if name in coarse["map"] else None,
                      "coarse": coarse["map"].get(name)} if coarse else {})} for s, o, pid, name in keep]
    sch = graph_schemas(cfg, vocab)
    sid = job.scan_id
    return {"nodes": pa.Table.from_pylist([{"scan_id": sid, **r} for r in rows], sch["nodes"]),
            "edges": pa.Table.from_pylist([{"scan_id": sid, **e} for e in edge_rows], sch["edges"]),
            "node_points": pa.Table.from_pylist([{"scan_id": sid, **p} for p in point_rows], sch["node_points"])}


def graph_schemas(cfg: Config, vocab: dict) -> dict[str, pa.Schema]:
    vec3 = pa.list_(pa.float64(), 3)
    nodes = pa.schema([
        ("scan_id", pa.string()), ("node_id", pa.uint16()), ("label", pa.string()), ("nyu40", pa.int16()),
        ("global_id", pa.int32()), ("eigen13", pa.int16()), ("rio27", pa.int16()), ("scannet20", pa.int16()),
        ("attributes", pa.list_(pa.struct([("category", pa.string()), ("words", pa.list_(pa.string()))]))),
        ("num_points", pa.int32()), ("centroid", vec3), ("obb_centroid", vec3), ("obb_axes", pa.list_(pa.float64(), 9)),
        ("obb_lengths", vec3), ("is_root", pa.bool_()), ("rel_translation", vec3),
        ("rel_bow", pa.list_(pa.float32(), len(vocab["predicates"]))), ("padded", pa.list_(pa.int32()))])
    if vocab["attributes"]:  # ScanNet has no attributes: no zero-width column (Arrow cannot read one back)
        nodes = nodes.insert(nodes.get_field_index("rel_bow"), pa.field("attr_bow", pa.list_(pa.float32(),
                                                                                       len(vocab["attributes"]))))
    edge_fields = [("scan_id", pa.string()), ("source", pa.uint16()), ("target", pa.uint16()),
                   ("predicate_id", pa.int16()), ("predicate", pa.string())]
    if vocab.get("coarse"):
        edge_fields += [("coarse_id", pa.int16()), ("coarse", pa.string())]
    point_fields = [("scan_id", pa.string()), ("node_id", pa.uint16())]
    for r in sorted(cfg.graphs.resolutions, reverse=True):
        point_fields.append((f"points_{r}", pa.list_(pa.float32(), 3 * r)))
        if cfg.dataset == "3rscan":
            point_fields.append((f"points_{r}_reference", pa.list_(pa.float32(), 3 * r)))
    return {"nodes": pa.schema(nodes), "edges": pa.schema(edge_fields), "node_points": pa.schema(point_fields)}


def table_name(table: str, source: str) -> str:
    """``nodes`` for annotated graphs, ``nodes_sgfusion`` for SceneGraphFusion predictions, etc."""
    return table if source == "annotations" else f"{table}_{source}"


# ---------------------------------------------------------------------------------------------
# reading back
# ---------------------------------------------------------------------------------------------
def _read(out: Path, dataset: str, table: str, scan_id: str, source: str = "annotations") -> list[dict]:
    path = Path(out) / dataset / table_name(table, source) / f"part-{scan_id}.parquet"
    if not path.is_file():
        raise DataError(path, "is missing", f"run `sgprep graphs --dataset {dataset}` first")
    return pq.read_table(path).to_pylist()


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
    return graph_from_rows(scan_id, _read(out, dataset, "nodes", scan_id, source),
                           _read(out, dataset, "edges", scan_id, source))


def load_points(out: str | Path, dataset: str, scan_id: str, resolution: int = 512,
                reference_frame: bool = False, source: str = "annotations") -> dict[int, np.ndarray]:
    """Node id → (resolution, 3) float32 points (scan frame, or the reference scan's frame)."""
    column = f"points_{resolution}" + ("_reference" if reference_frame else "")
    rows = _read(out, dataset, "node_points", scan_id, source)
    if rows and column not in rows[0]:
        raise DataError(Path(out) / dataset / "node_points", f"has no column {column}", "check the resolution")
    return {r["node_id"]: np.asarray(r[column], np.float32).reshape(-1, 3) for r in rows if r[column] is not None}


def structure_edges(graph: nx.MultiDiGraph) -> np.ndarray:
    """(E, 2) node ids of the structure graph (S): every annotated pair once, undirected, sorted."""
    pairs = sorted({tuple(sorted((a, b))) for a, b in graph.edges()})
    return np.array(pairs, np.int64).reshape(-1, 2)


def export(graph: nx.MultiDiGraph, path: Path, fmt: str) -> None:
    """Write node-link JSON or GraphML (lists and dicts become JSON strings in GraphML)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "json":
        path.write_text(json.dumps(nx.node_link_data(graph, edges="edges"), sort_keys=True) + "\n")
        return
    flat = nx.MultiDiGraph(**graph.graph)
    enc = lambda d: {k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in d.items()}  # noqa: E731
    flat.add_nodes_from((n, enc(d)) for n, d in graph.nodes(data=True))
    flat.add_edges_from((a, b, k, enc(d)) for a, b, k, d in graph.edges(keys=True, data=True))
    nx.write_graphml(flat, path)


def run(cfg: Config, rebuild_vocabulary: bool = False, export_format: str | None = None,
        on_scan: Callable[[dict], None] | None = None) -> tuple[Path, list[dict]]:
    """Build the graphs of every selected scan and write the manifest (and optional exports)."""
    from sgprep.pipeline import run_scans, select_scans, write_manifest

    splits, scans = select_scans(cfg)
    vocab = vocabulary(cfg, splits, rebuild_vocabulary)
    results = run_scans(graph_scan, [GraphJob(cfg, s, vocab) for s in scans], cfg.jobs, on_scan)
    if export_format:
        for r in results:
            if not r["report"]["error"]:
                graph = load_graph(cfg.out, cfg.dataset, r["scan_id"], cfg.graphs.source)
                folder = table_name("graphs", cfg.graphs.source)
                export(graph, Path(cfg.out) / cfg.dataset / folder / f"{r['scan_id']}.{export_format}", export_format)
    extra = {"vocabulary": f"{cfg.dataset}/{VOCAB_FILE}"}
    return write_manifest(cfg, table_name("graphs", cfg.graphs.source), splits, results, extra), results
