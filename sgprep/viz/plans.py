"""Top-down plans of scene graphs (``sgprep viz graph`` and ``changes``): nodes at their centroids,
edges with their predicates, several scans side by side in the first one's frame at one scale, +y
up, each panel titled with its scan and whether it is the reference or the rescan.

Labels never collide (:class:`sgprep.viz.text.Layout`): an object's label goes beside its node, or
farther out on a leader line, or is left out; structural labels (floor, wall, ceiling) are placed
after the objects' and only where they fit beside their node; an edge's predicate goes somewhere
along the edge or is left out. The panel says how many labels it left out.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sgprep.datasets.base import Scan
from sgprep.geometry.transforms import transform_points
from sgprep.graphs.io import read_rows
from sgprep.graphs.relations import STRUCTURE
from sgprep.store.layout import read_scan
from sgprep.viz import text
from sgprep.viz.colors import CHANGE_COLORS, object_color
from sgprep.viz.pictures import caption

NODE_R = 6  # node radius, pixels
RINGS = (0, 16, 30, 46)  # label offsets tried beyond the node, pixels (0: beside it)
DIRECTIONS = ((1, 0), (-1, 0), (0, -1), (0, 1), (1, -1), (-1, -1), (1, 1), (-1, 1))
ALONG = (0.5, 0.4, 0.6, 0.3, 0.7, 0.2, 0.8)  # where along an edge its predicate may go
NODE_SCALE, EDGE_SCALE = 0.36, 0.3


def plan_nodes(out: Path, dataset: str, scan: Scan, frame: np.ndarray | None) -> dict[int, dict]:
    """Node id → {xy (2,) centroid in ``frame`` (scan → target 4×4; None: the scan's own), label}."""
    nodes = read_rows(out, dataset, "nodes", scan.scan_id)
    xyz = np.array([n["centroid"] for n in nodes], float).reshape(-1, 3)
    if frame is not None:
        xyz = transform_points(frame, xyz)
    return {int(n["node_id"]): {"xy": p[:2], "label": n["label"]} for n, p in zip(nodes, xyz)}


def label_origins(centre, label: str, ring: int):
    """Baseline origins of ``label`` at distance ``ring`` beyond a node's edge, one per direction."""
    (w, h), _ = cv2.getTextSize(label, text.FONT, NODE_SCALE, 1)
    gap = NODE_R + 3 + ring
    for dx, dy in DIRECTIONS:
        x = centre[0] + dx * gap - (w if dx < 0 else w / 2 if dx == 0 else 0)
        y = centre[1] + dy * gap + (h / 2 if dy == 0 else h if dy > 0 else 0)
        yield int(x), int(y)


def place_node_label(img, layout: text.Layout, centre, label: str, structural: bool) -> bool:
    """Draw a node's label where it collides with nothing (a leader line when away from the node);
    False when it found no place (structure only tries beside the node)."""
    for ring in RINGS[:1] if structural else RINGS:
        org = layout.place(label, label_origins(centre, label, ring), NODE_SCALE)
        if org is not None:
            if ring:
                b = text.box(label, org, NODE_SCALE)
                end = (min(max(centre[0], b[0]), b[2]), min(max(centre[1], b[1]), b[3]))
                cv2.line(img, centre, end, (120, 120, 120), 1, cv2.LINE_AA)
            text.draw(img, label, org, NODE_SCALE, (20, 20, 20), (245, 245, 245))
            return True
    return False


def place_edge_label(img, layout: text.Layout, a, b, predicate: str) -> bool:
    """Draw an edge's predicate at the first free place along it; False when there is none."""
    (w, h), _ = cv2.getTextSize(predicate, text.FONT, EDGE_SCALE, 1)
    origins = [(int(a[0] + t * (b[0] - a[0]) - w / 2), int(a[1] + t * (b[1] - a[1]) + h / 2)) for t in ALONG]
    org = layout.place(predicate, origins, EDGE_SCALE)
    if org is not None:
        text.draw(img, predicate, org, EDGE_SCALE, (110, 110, 110), (245, 245, 245))
    return org is not None


def plan_scale(placed: list[dict], size: int):
    """The function from xy (m) in the common frame to (x, y) pixels of a ``size`` px panel, one scale
    fitting every node of every panel (``placed``: :func:`plan_nodes` of each), +y up."""
    xy = np.array([n["xy"] for nodes in placed for n in nodes.values()]).reshape(-1, 2)
    lo, span = xy.min(0) - 0.5, max(float((xy.max(0) - xy.min(0)).max()) + 1.0, 1e-6)

    def pix(p):
        return int((p[0] - lo[0]) / span * (size - 60)) + 30, size - 30 - int((p[1] - lo[1]) / span * (size - 60))

    return pix


def draw_panel(out: Path, dataset: str, scan: Scan, nodes: dict, change: dict | None, pix, size: int):
    """One plan panel and its :class:`~sgprep.viz.text.Layout`: edges, nodes, then the labels that
    collide with nothing (objects, structure, predicates)."""
    img = np.full((size, size, 3), 245, np.uint8)
    layout = text.Layout(img.shape)
    layout.take((0, 0, size, 26))  # the panel's title
    edges = [(e, pix(nodes[e["source"]]["xy"]), pix(nodes[e["target"]]["xy"]))
             for e in read_rows(out, dataset, "edges", scan.scan_id) if e["source"] in nodes and e["target"] in nodes]
    for _, a, b in edges:
        cv2.line(img, a, b, (190, 190, 190), 1, cv2.LINE_AA)
    for oid, n in nodes.items():
        c = pix(n["xy"])
        color = CHANGE_COLORS[change.get(oid, "unchanged")] if change is not None else object_color(scan.room_id, oid)
        cv2.circle(img, c, NODE_R, color, -1, cv2.LINE_AA)
        cv2.circle(img, c, NODE_R, (90, 90, 90), 1, cv2.LINE_AA)  # pale colours stay visible on the page
        layout.take((c[0] - NODE_R, c[1] - NODE_R, c[0] + NODE_R + 1, c[1] + NODE_R + 1))
    order = sorted(nodes, key=lambda i: (nodes[i]["label"] in STRUCTURE, i))
    hidden = sum(not place_node_label(img, layout, pix(nodes[i]["xy"]), f"{i} {nodes[i]['label']}",
                                      nodes[i]["label"] in STRUCTURE) for i in order)
    hidden_edges = sum(not place_edge_label(img, layout, a, b, e["predicate"]) for e, a, b in edges)
    if hidden or hidden_edges:
        text.draw(img, f"not labelled where they would overlap: {hidden} nodes, {hidden_edges} edges",
                  (8, size - 8), 0.33, (90, 90, 90), None)
    return img, layout


def unnoded(scan: Scan, ids, frame: np.ndarray | None) -> dict[int, dict]:
    """:func:`plan_nodes`' entries for objects ``ids`` that have no node (under ``graphs.min_points``
    vertices): each at the centroid of its mesh vertices in ``frame``; ids without a vertex are left out."""
    ids = sorted(set(map(int, ids)))
    if not ids:
        return {}
    mesh, objects = scan.mesh(), scan.objects()
    found = {}
    for oid in ids:
        points = mesh.points[mesh.instance == oid]
        if len(points):
            xyz = points.mean(0)[None]
            found[oid] = {"xy": (transform_points(frame, xyz) if frame is not None else xyz)[0, :2],
                          "label": objects[oid].label if oid in objects else "object"}
    return found


def floor_plan(out: Path, dataset: str, panels: list[tuple[Scan, np.ndarray | None, dict | None, str]],
               size: int = 640, arrows: list[tuple[np.ndarray, np.ndarray]] = (),
               extra: tuple[dict, ...] = ()) -> np.ndarray:
    """Top-down plans side by side: per panel (scan, its transform into the common frame or None,
    object id → change class to colour by or None to colour by instance, panel title), nodes with
    class names, edges with predicates; ``arrows`` (from, to) xy in the common frame go on the last
    panel; ``extra``, per panel, objects without a node to draw too (:func:`unnoded`). One scale for
    all panels, +y up."""
    placed = [plan_nodes(out, dataset, scan, frame) for scan, frame, _, _ in panels]
    for nodes, more in zip(placed, extra):
        nodes.update({k: v for k, v in more.items() if k not in nodes})
    pix = plan_scale(placed, size)
    images = [draw_panel(out, dataset, scan, nodes, change, pix, size)[0]
              for (scan, _, change, _), nodes in zip(panels, placed)]
    for a, b in arrows:
        length = max(float(np.hypot(*np.subtract(pix(b), pix(a)))), 1.0)
        cv2.arrowedLine(images[-1], pix(a), pix(b), CHANGE_COLORS["rigid"], 3, cv2.LINE_AA,
                        tipLength=min(0.5, 12 / length))
        cv2.circle(images[-1], pix(a), 4, CHANGE_COLORS["rigid"], 1, cv2.LINE_AA)  # where it was
    for img, (*_, title) in zip(images, panels):
        text.draw(img, title, (8, 17), 0.42, (0, 0, 0), None)
        img[:, -1] = 180  # a rule between panels
    return np.concatenate(images, 1)


def _pair(scan: Scan):
    """(reference, rescan) when ``scan`` is a rescan registered to its reference, else None."""
    ref = scan.reference()
    if ref is None or ref.scan_id == scan.scan_id or scan.to_reference is None:
        return None
    return ref, scan


def graph_picture(out: Path, dataset: str, scan: Scan) -> np.ndarray:
    """A scan's scene graph from above, beside its reference's (in the reference's frame) for a rescan."""
    pair = _pair(scan)
    if pair is None:
        plan = floor_plan(out, dataset, [(scan, None, None, f"scan {scan.scan_id}")])
    else:
        plan = floor_plan(out, dataset, [(pair[0], None, None, f"reference {pair[0].scan_id}"),
                                         (scan, scan.to_reference, None, f"rescan {scan.scan_id}")])
    return text.titled(plan, f"{caption(scan)}: scene graph from above" +
                       (", beside its reference's, in the reference's frame" if pair else ""))


def changes_picture(out: Path, dataset: str, scan: Scan) -> np.ndarray | None:
    """A rescan beside its reference, in the reference's frame, objects coloured by change class
    (:data:`CHANGE_COLORS`, with a legend), rigid moves as arrows from where the object was to where
    it is; None for a scan without a reference."""
    pair = _pair(scan)
    if pair is None:
        return None
    ref = pair[0]
    rows = read_scan(out, dataset, "correspondences", scan.scan_id).to_pylist()
    here = {r["object_id"]: r["change"] for r in rows if r["in_scan"]}
    there = {r["reference_object_id"]: r["change"] for r in rows if r["in_reference"] and r["reference_object_id"]}
    now = plan_nodes(out, dataset, scan, scan.to_reference)
    before = plan_nodes(out, dataset, ref, None)
    # a changed object too small for a node (a removed cup) is drawn all the same, at its mesh centroid
    extra = (unnoded(ref, [o for o, c in there.items() if c != "unchanged" and o not in before], None),
             unnoded(scan, [o for o, c in here.items() if c != "unchanged" and o not in now], scan.to_reference))
    before, now = {**extra[0], **before}, {**extra[1], **now}
    arrows = [(before[r["reference_object_id"]]["xy"], now[r["object_id"]]["xy"]) for r in rows
              if r["change"] == "rigid" and r["object_id"] in now and r["reference_object_id"] in before]
    plan = floor_plan(out, dataset, [(ref, None, there, f"reference {ref.scan_id}"),
                                     (scan, scan.to_reference, here, f"rescan {scan.scan_id}")], arrows=arrows,
                      extra=extra)
    return text.titled(np.concatenate([plan, change_legend(plan.shape[1])], 0),
                       f"{caption(scan)}: changes against its reference, in the reference's frame")


def change_legend(width: int) -> np.ndarray:
    """A band with a swatch per change class and the rigid-move arrow."""
    band = np.full((30, width, 3), 255, np.uint8)
    x = 10
    for name, color in CHANGE_COLORS.items():
        cv2.circle(band, (x + 6, 15), NODE_R, color, -1, cv2.LINE_AA)
        x = text.draw(band, name, (x + 16, 19), 0.4, (20, 20, 20), None)[2] + 14
    cv2.arrowedLine(band, (x, 15), (x + 34, 15), CHANGE_COLORS["rigid"], 3, cv2.LINE_AA, tipLength=0.35)
    text.draw(band, "rigid move: from where it was (ring) to where it is", (x + 42, 19), 0.4, (20, 20, 20), None)
    return band
