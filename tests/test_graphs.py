"""``sgprep graphs``: FPS, BoW alignment, rescan alignment, geometric relations, round trip."""

import json

import networkx as nx
import numpy as np
import pyarrow.parquet as pq
import pytest

from sgprep.config import load_config
from sgprep.graphs import graph_from_rows, load_graph, load_points, structure_edges
from sgprep.graphs.build import GraphJob, run, scan_tables
from sgprep.graphs.relations import extract
from sgprep.datasets.rscan import RScan
from sgprep.graphs.sampling import cascade, farthest_points


def _cfg(dataset, root, out, **settings):
    return load_config(dataset, root=str(root), out=str(out), **settings)


@pytest.fixture(scope="module")
def built(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("graphs")
    cfg = _cfg("3rscan", rscan_root, out)
    manifest, results = run(cfg, export_format="json")
    return cfg, out, results


def test_fps_covers_better_than_random_and_is_deterministic():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(0, 0.05, (3000, 3)), rng.normal(3, 0.05, (30, 3))])  # a tiny far cluster
    idx = farthest_points(pts, 64, 0)
    assert len(set(idx.tolist())) == 64
    assert np.array_equal(idx, farthest_points(pts, 64, 0))

    def radius(sel):
        d = np.linalg.norm(pts[:, None] - pts[sel][None], axis=2).min(1)
        return d.max()

    assert radius(idx) < radius(rng.choice(len(pts), 64, replace=False))
    assert (np.linalg.norm(pts[idx] - 3, axis=1) < 1).any()  # the far cluster is never missed


def test_cascade_subsets_padding_and_seed():
    pts = np.random.default_rng(1).normal(size=(300, 3))
    a = cascade(pts, [512, 256, 128, 64], np.random.default_rng(5))
    b = cascade(pts, [512, 256, 128, 64], np.random.default_rng(5))
    assert all(np.array_equal(a[r][0], b[r][0]) for r in a)
    assert a[512][1] and len(a[512][0]) == 512 and len(np.unique(a[512][0])) == 300
    assert not a[256][1] and len(np.unique(a[256][0])) == 256
    for big, small in ((512, 256), (256, 128), (128, 64)):
        assert set(a[small][0]) <= set(a[big][0])
    tiny = cascade(pts[:2], [64], np.random.default_rng(0))  # degenerate objects do not crash
    assert tiny[64][1] and set(tiny[64][0]) == {0, 1}


def test_cascade_samples_distinct_positions_and_flags_padding():
    # 40 positions, each stored 5 times (a mesh's duplicated vertices along seams), shuffled
    rng = np.random.default_rng(2)
    pts = np.repeat(rng.normal(size=(40, 3)), 5, axis=0)[rng.permutation(200)]
    out = cascade(pts, [64, 32], np.random.default_rng(0))
    idx, padded = out[64]
    assert padded  # 200 vertices but only 40 positions: 64 needs padding
    assert len(np.unique(pts[idx[:40]], axis=0)) == 40  # every distinct position first, each once
    idx, padded = out[32]
    assert not padded and len(np.unique(pts[idx], axis=0)) == 32  # no position repeats unflagged
    # the control: FPS over indices alone would repeat a position here without flagging it
    by_index = farthest_points(pts, 64, 0)
    assert len(np.unique(pts[by_index], axis=0)) < 64


def test_rel_bow_counts_each_edge_including_multi_label_pairs(built, rscan_root):
    cfg, out, results = built
    ds = RScan(rscan_root)
    multi = 0
    for scan_id in ds.scan_ids():
        graph = load_graph(out, "3rscan", scan_id)
        preds = json.loads((out / "3rscan" / "vocabulary.json").read_text())["predicates"]
        pairs = [(a, b) for a, b in graph.edges()]
        multi += len(pairs) - len(set(pairs))
        for node, data in graph.nodes(data=True):
            want = np.zeros(len(preds))
            for _, _, e in graph.out_edges(node, data=True):
                want[e["predicate_id"]] += 1
            assert data["rel_bow"] == want.tolist()
        kept = {(r.subject, r.object, r.predicate) for r in ds.scan(scan_id).relationships()
                if r.subject in graph and r.object in graph and r.subject != r.object}
        assert {(a, b, e["predicate_id"]) for a, b, e in graph.edges(data=True)} == kept
        assert "none" not in {e["predicate"] for _, _, e in graph.edges(data=True)}
    assert multi > 0


def test_vocabulary_is_fixed_across_splits_and_runs(built, rscan_root):
    cfg, out, _ = built
    vocab = json.loads((out / "3rscan" / "vocabulary.json").read_text())
    widths = {pq.read_schema(p).field("attr_bow").type.list_size for p in (out / "3rscan" / "nodes").glob("*.parquet")}
    assert widths == {len(vocab["attributes"])}
    run(_cfg("3rscan", rscan_root, out, split="val"))  # reuses the saved vocabulary
    assert json.loads((out / "3rscan" / "vocabulary.json").read_text()) == vocab


def test_reference_frame_points_coincide_with_the_reference_object(built, rscan_root):
    cfg, out, _ = built
    ds = RScan(rscan_root)
    for scene in ds.meta:
        ref_mesh = ds.scan(scene["reference"]).mesh()
        for rescan in scene["scans"]:
            scan = ds.scan(rescan["reference"])
            changed = scan.nonrigid | scan.removed | {r.instance_reference for r in scan.rigid}
            pts = load_points(out, "3rscan", scan.scan_id, 256, reference_frame=True)
            own = load_points(out, "3rscan", scan.scan_id, 256)
            checked = 0
            for oid in set(pts) - changed:
                if oid not in ref_mesh.instance:
                    continue
                ref_pts = ref_mesh.points[ref_mesh.instance == oid]
                d = np.linalg.norm(pts[oid][:, None] - ref_pts[None], axis=2).min(1)
                assert d.max() < 1e-3
                assert not np.allclose(pts[oid], own[oid], atol=0.05)  # the rescan frame really differs
                checked += 1
            assert checked > 3


def test_round_trip_and_exports(built):
    cfg, out, results = built
    for r in results:
        sid = r["scan_id"]
        tables = scan_tables(GraphJob(cfg, sid, json.loads((out / "3rscan" / "vocabulary.json").read_text())),
                         {"dropped_edges": {}, "too_few_points": [], "missing_from_objects_json": [],
                          "padded_nodes": 0})
        built_graph = graph_from_rows(sid, tables["nodes"].to_pylist(), tables["edges"].to_pylist())
        loaded = load_graph(out, "3rscan", sid)
        assert nx.utils.graphs_equal(built_graph, loaded)
        assert dict(built_graph.nodes(data=True)) == dict(loaded.nodes(data=True))
        assert list(built_graph.edges(keys=True, data=True)) == list(loaded.edges(keys=True, data=True))
        exported = json.loads((out / "3rscan" / "graphs" / f"{sid}.json").read_text())
        assert len(exported["nodes"]) == loaded.number_of_nodes() and len(exported["edges"]) == loaded.number_of_edges()
        roots = [n for n, d in loaded.nodes(data=True) if d["is_root"]]
        assert roots == [loaded.graph["root"]]
        s = structure_edges(loaded)
        assert len(s) == len({tuple(sorted(e)) for e in loaded.edges()})


@pytest.mark.parametrize("file_format", ["json", "graphml"])
def test_an_export_never_writes_through_a_symbolic_link(built, tmp_path, file_format):
    from sgprep.errors import OutputError
    from sgprep.graphs.io import export

    _, out, results = built
    graph = load_graph(out, "3rscan", results[0]["scan_id"])
    victim, link, plain = tmp_path / "VICTIM", tmp_path / f"linked.{file_format}", tmp_path / f"plain.{file_format}"
    victim.write_text("not sgprep's")
    link.symlink_to(victim)
    with pytest.raises(OutputError, match="is a symbolic link"):
        export(graph, link, file_format)
    assert victim.read_text() == "not sgprep's" and link.is_symlink()
    export(graph, plain, file_format)  # the control: a plain name is written
    assert plain.stat().st_size > 1000 and not plain.is_symlink()


def _scenegraphloc_root(edges) -> int:
    """The original's rule, as written there: ``argmax(bincount(pairs.flatten()))`` over the
    de-duplicated (subject, object) pairs of instance ids."""
    pairs = []
    for s, o in edges:
        if [s, o] not in pairs:
            pairs.append([s, o])
    return int(np.argmax(np.bincount(np.array(pairs).flatten())))


def test_root_is_scenegraphlocs(built, rscan_copy):
    cfg, out, _ = built
    for scan_id in RScan(rscan_copy).scan_ids():
        graph = load_graph(out, "3rscan", scan_id)
        assert graph.graph["root"] == _scenegraphloc_root(list(graph.edges()))
    # a pair annotated both ways counts twice: b (pairs b→c, c→b, b→d, d→b) outranks a (a→c, a→d,
    # a→e), which has more distinct neighbours; multi-label pairs count once; ties to the smallest id
    sid = RScan(rscan_copy).scan_ids()[0]
    vocab = json.loads((out / "3rscan" / "vocabulary.json").read_text())
    a, b, c, d, e = sorted(load_graph(out, "3rscan", sid).nodes)[:5]
    p0, p1 = vocab["predicates"][14:16]
    cases = {b: [(b, c, 14), (b, c, 15), (c, b, 14), (b, d, 14), (d, b, 15), (a, c, 14), (a, d, 14), (a, e, 14)],
             a: [(c, b, 14), (b, c, 14), (d, a, 14), (a, d, 14)]}  # a tie: a, b, c, d in 2 pairs each
    for want, rels in cases.items():
        rel_path = rscan_copy / "relationships.json"
        data = json.loads(rel_path.read_text())
        next(x for x in data["scans"] if x["scan"] == sid)["relationships"] = \
            [[s, o, pid, p0 if pid == 14 else p1] for s, o, pid in rels]
        rel_path.write_text(json.dumps(data))
        report = {"dropped_edges": {}, "too_few_points": [], "missing_from_objects_json": [], "padded_nodes": 0}
        nodes = scan_tables(GraphJob(_cfg("3rscan", rscan_copy, out), sid, vocab), report)["nodes"].to_pylist()
        assert report["edges"] == len(rels)
        assert [n["node_id"] for n in nodes if n["is_root"]] == [want] == [_scenegraphloc_root([r[:2] for r in rels])]


def test_reruns_are_byte_identical(built, rscan_root, tmp_path):
    _, out, _ = built
    run(_cfg("3rscan", rscan_root, tmp_path, jobs=2))
    for path in sorted((out / "3rscan").glob("*/part-*.parquet")):
        assert (tmp_path / path.relative_to(out)).read_bytes() == path.read_bytes(), path


def test_bad_input_is_reported(rscan_copy, tmp_path):
    ds = RScan(rscan_copy)
    sid = ds.scan_ids()[0]
    rel_path = rscan_copy / "relationships.json"
    rels = json.loads(rel_path.read_text())
    for s in rels["scans"]:
        if s["scan"] == sid:
            s["relationships"] = []
        elif s["scan"] == ds.scan_ids()[1]:
            s["relationships"].append([999, 1, 15, "standing on"])
    rel_path.write_text(json.dumps(rels))
    obj_path = rscan_copy / "objects.json"
    objs = json.loads(obj_path.read_text())
    dropped = next(s for s in objs["scans"] if s["scan"] == ds.scan_ids()[2])["objects"].pop()
    obj_path.write_text(json.dumps(objs))
    _, results = run(_cfg("3rscan", rscan_copy, tmp_path, **{"graphs.min_points": 1}))
    by = {r["scan_id"]: r["report"] for r in results}
    assert by[sid]["no_relationships"] and by[sid]["nodes"] > 0 and by[sid]["edges"] == 0
    assert by[ds.scan_ids()[1]]["dropped_edges"] == {"unknown object": 1}
    assert by[ds.scan_ids()[2]]["missing_from_objects_json"] == [int(dropped["id"])]
    assert all(r["error"] is None for r in by.values())


def _box(lo, hi):
    return np.array(lo, float), np.array(hi, float)


def test_geometric_relations_on_a_known_layout():
    boxes = {1: _box([0, 0, -0.02], [5, 4, 0]), 2: _box([-0.1, 0, 0], [0, 4, 2.5]),  # floor, wall x = 0
             3: _box([2, 2, 0], [3, 3, 0.75]),  # table
             4: _box([2.4, 2.4, 0.75], [2.6, 2.6, 1.2]),  # lamp on the table
             5: _box([3.2, 2.2, 0], [3.6, 2.6, 0.9]),  # chair next to the table
             6: _box([0.0, 1.0, 1.2], [0.03, 1.6, 1.7]),  # picture on the wall
             7: _box([0.01, 3.0, 0], [0.45, 3.8, 1.8]),  # shelf standing against the wall
             8: _box([4.5, 0.2, 0], [4.8, 0.5, 0.3])}  # box far away
    labels = {1: "floor", 2: "wall", 3: "table", 4: "lamp", 5: "chair", 6: "picture", 7: "shelf", 8: "box"}
    got = {(s, o, name) for s, o, _, name in extract(boxes, labels)}
    want = {(3, 1, "standing on"), (4, 3, "standing on"), (4, 3, "higher than"), (3, 4, "lower than"),
            (5, 1, "standing on"), (7, 1, "standing on"), (8, 1, "standing on"), (6, 2, "attached to"),
            (3, 5, "close by")}  # the lamp is 0.6 m from the chair: not close by
    assert got == want


def test_geometric_relations_recover_the_generators_support_and_walls():
    from sgprep.sample.room import build_mesh, make_room, relationships

    rng = np.random.default_rng(3)
    for _ in range(3):
        room = make_room(rng)
        mesh = build_mesh(room, 2.0, rng)
        labels = {o.id: o.label for o in room.objects if o.id}
        boxes = {i: (mesh.vertices[mesh.instance == i].min(0), mesh.vertices[mesh.instance == i].max(0)) for i in labels}
        got = {(s, o, name) for s, o, _, name in extract(boxes, labels)}
        truth = relationships(room)
        support = {(s, o) for s, o, _, name in truth if name in ("standing on", "lying on")}
        walls = {(s, o) for s, o, _, name in truth if name in ("attached to", "hanging on")}
        assert support <= {(s, o) for s, o, name in got if name == "standing on"}
        assert walls <= {(s, o) for s, o, name in got if name == "attached to"}


def test_scannet_graphs(scannet_root, tmp_path):
    _, results = run(_cfg("scannet", scannet_root, tmp_path), export_format="graphml")
    assert all(r["report"]["error"] is None and r["report"]["edges"] > 0 for r in results)
    graph = load_graph(tmp_path, "scannet", "scene0000_00")
    assert {d["predicate"] for _, _, d in graph.edges(data=True)} >= {"standing on", "attached to", "close by"}
    assert all(d["scannet20"] in range(21) for _, d in graph.nodes(data=True))
    assert nx.read_graphml(tmp_path / "scannet" / "graphs" / "scene0000_00.graphml").number_of_nodes() == \
        graph.number_of_nodes()


@pytest.mark.parametrize("full_prop", [False, True])
def test_sgfusion_predictions_are_imported(rscan_copy, tmp_path, full_prop):
    from sgprep.geometry.transforms import transform_points
    from sgprep.sample.sgfusion import write_sgfusion

    ds = RScan(rscan_copy)
    scan = ds.scan(ds.meta[0]["scans"][0]["reference"])  # a rescan: SceneGraphFusion writes it in the reference frame
    mesh, objects = scan.mesh(), scan.objects()
    edges = [(r.subject, r.object, r.name) for r in scan.relationships()]
    write_sgfusion(scan.folder / "scene_graph_fusion", scan.scan_id, transform_points(scan.to_reference, mesh.points),
                   mesh.instance, {i: o.label for i, o in objects.items()}, edges, full_prop)
    cfg = _cfg("3rscan", rscan_copy, tmp_path, **{"graphs.source": "sgfusion"})
    run(_cfg("3rscan", rscan_copy, tmp_path))  # the annotated graphs, for comparison
    _, results = run(cfg)
    by = {r["scan_id"]: r for r in results}
    assert by[scan.scan_id]["report"]["error"] is None
    assert "scene_graph_fusion" in by[ds.scan_ids()[0]]["report"]["error"]  # absent elsewhere: reported
    predicted = load_graph(tmp_path, "3rscan", scan.scan_id, "sgfusion")
    truth = load_graph(tmp_path, "3rscan", scan.scan_id)
    assert set(predicted) == set(truth)
    assert sorted((a, b, d["predicate_id"]) for a, b, d in predicted.edges(data=True)) == \
        sorted((a, b, d["predicate_id"]) for a, b, d in truth.edges(data=True))
    assert all(predicted.nodes[n]["label"] == truth.nodes[n]["label"] for n in truth)
    p_pts = load_points(tmp_path, "3rscan", scan.scan_id, 64, source="sgfusion")
    for n in truth:  # back in the rescan's own frame: on the object's own vertices
        d = np.linalg.norm(p_pts[n][:, None] - mesh.points[mesh.instance == n][None], axis=2).min(1)
        assert d.max() < 1e-4
