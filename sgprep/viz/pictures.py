"""The pictures of ``sgprep viz``, each an (H, W, 3) uint8 RGB array drawn from the shards and the raw
frames with OpenCV/numpy (so tests can read its pixels); :func:`save_png` writes one.

* :func:`frame_picture` — a frame with its per-pixel instance overlay (re-projected from the mesh),
  the patch grid with each patch's label and coverage, and a legend; upright for 3RScan.
* :func:`object_sheet` — an object's top-K views, each with its crop levels, pixels and visibility.
* :func:`floor_plan` — a top-down plan of scene graphs (nodes at centroids, edges with predicates),
  several scans side by side in the first one's frame, objects coloured by change class on request.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sgprep.datasets.base import Scan
from sgprep.geometry.camera import Camera, rotate_image_cw
from sgprep.geometry.engines import make_engine
from sgprep.geometry.transforms import transform_points
from sgprep.graphs.io import read_rows
from sgprep.io.images import decode_png16, encode_png
from sgprep.products.frame import face_labels
from sgprep.products.patches import patch_index
from sgprep.store.layout import read_scan
from sgprep.viz.colors import CHANGE_COLORS, object_color, palette

FONT = cv2.FONT_HERSHEY_SIMPLEX


def save_png(image: np.ndarray, path: Path) -> Path:
    """Write an RGB picture as PNG (parents created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(image))
    return path


def projection_camera(scan: Scan, resolution) -> Camera:
    """The colour camera ``project`` labelled at (``resolution`` (W, H) or None: native)."""
    cam = scan.cameras()[0]
    return cam if resolution is None else cam.scaled(*resolution)


def render(scan: Scan, frame, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) int64 instance ids and (H, W) float32 depth (m, 0 = none) of a frame on ``cam``,
    re-projected from the mesh with the z-buffer (stored orientation)."""
    mesh = scan.mesh()
    face, depth = make_engine("zbuffer", mesh.points, mesh.faces).render(cam, frame.pose)
    labels = face_labels(mesh.instance.astype(np.int64), mesh.faces)
    return np.where(face >= 0, labels[np.maximum(face, 0)], 0), depth


def id_map(out: Path, dataset: str, scan: Scan, frame, cam: Camera) -> np.ndarray:
    """(H, W) int64 instance ids of a frame: from the saved ``id_maps`` when ``project`` stored them
    (``--save-id-maps``), else re-projected from the mesh (:func:`render`)."""
    saved = read_scan(out, dataset, "id_maps", scan.scan_id)
    rows = [] if saved is None else [r for r in saved.to_pylist() if r["frame_idx"] == frame.index]
    if rows and (rows[0]["height"], rows[0]["width"]) == (cam.height, cam.width):
        return decode_png16(rows[0]["png16"]).astype(np.int64)
    return render(scan, frame, cam)[0]


def _text(img: np.ndarray, text: str, xy, scale: float = 0.4, color=(255, 255, 255)) -> None:
    x, y = int(xy[0]), int(xy[1])
    cv2.putText(img, text, (x, y), FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (x, y), FONT, scale, color, 1, cv2.LINE_AA)


def frame_picture(out: Path, dataset: str, scan: Scan, frame_idx: int, resolution, grid) -> np.ndarray:
    """The frame with its instance overlay, patch grid, patch labels (id, coverage) and a legend."""
    frame = next(f for f in scan.frames() if f.index == frame_idx)
    cam = projection_camera(scan, resolution)
    rgb = cv2.resize(frame.color(), (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    ids = id_map(out, dataset, scan, frame, cam)
    room = scan.room_id
    lut = palette(room, np.unique(ids))
    img = np.where(ids[..., None] > 0, (0.45 * rgb + 0.55 * lut[ids]).astype(np.uint8), rgb)
    rows, cols = grid
    cells = patch_index(cam.height, cam.width, rows, cols)
    img[np.diff(cells, axis=0, prepend=cells[:1]) != 0] = 255  # row boundaries
    img[np.diff(cells, axis=1, prepend=cells[:, :1]) != 0] = 255  # column boundaries
    turned = scan.dataset.sideways
    if turned:
        img = rotate_image_cw(img)
    row = next(r for r in read_scan(out, dataset, "patches", scan.scan_id).to_pylist() if r["frame_idx"] == frame_idx)
    for k, (label, cover) in enumerate(zip(row["labels"], row["coverage"])):
        ys, xs = np.nonzero(cells == k)
        x, y = xs.mean(), ys.mean()
        if turned:  # raw (u, v) lands on (H − 1 − v, u)
            x, y = cam.height - 1 - y, x
        _text(img, str(label), (x - 8, y), 0.35)
        _text(img, f"{cover:.2f}", (x - 12, y + 11), 0.28, (220, 220, 220))
    return _legend(img, room, [int(i) for i in np.unique(ids) if i], scan.objects())


def _legend(img: np.ndarray, room: str, ids: list[int], objects: dict) -> np.ndarray:
    """``img`` with a side panel: a swatch and ``id label`` per object."""
    panel = np.full((img.shape[0], 190, 3), 30, np.uint8)
    for n, i in enumerate(ids[: img.shape[0] // 16]):
        y = 14 + 16 * n
        cv2.rectangle(panel, (6, y - 10), (18, y + 2), object_color(room, i), -1)
        name = objects[i].label if i in objects else "?"
        _text(panel, f"{i} {name}"[:24], (24, y), 0.38)
    return np.concatenate([img, panel], 1)


def most_seen(out: Path, dataset: str, scan_id: str) -> int | None:
    """The object with the most top-K views in a scan (ties: the lowest id); None when none is seen."""
    rows = read_scan(out, dataset, "object_views", scan_id)
    rows = [] if rows is None else rows.to_pylist()
    return max(rows, key=lambda r: (len(r["views"]), -r["object_id"]))["object_id"] if rows else None


def object_sheet(out: Path, dataset: str, scan: Scan, object_id: int, resolution, tile: int = 320) -> np.ndarray:
    """An object's top-K views as a contact sheet: each tile the frame with the object's crop levels
    (thin to thick = tight to wide), its frame index, visible pixels and visibility."""
    rows = {r["object_id"]: r["views"] for r in read_scan(out, dataset, "object_views", scan.scan_id).to_pylist()}
    views = rows.get(object_id, [])
    cam = projection_camera(scan, resolution)
    frames = {f.index: f for f in scan.frames()}
    color = object_color(scan.room_id, object_id)
    tiles = []
    for view in views:
        rgb = cv2.resize(frames[view["frame_idx"]].color(), (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        for level, (x0, y0, x1, y1) in enumerate(view["crops"]):
            cv2.rectangle(rgb, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), color, 1 + 2 * level)
        if scan.dataset.sideways:
            rgb = rotate_image_cw(rgb)
        scale = tile / max(rgb.shape[:2])
        rgb = cv2.resize(rgb, (int(rgb.shape[1] * scale), int(rgb.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        canvas = np.zeros((tile, tile, 3), np.uint8)
        canvas[: rgb.shape[0], : rgb.shape[1]] = rgb
        _text(canvas, f"frame {view['frame_idx']}  {view['pixels']} px  vis {view['visibility']:.2f}", (6, tile - 8))
        tiles.append(canvas)
    if not tiles:
        tiles = [np.zeros((tile, tile, 3), np.uint8)]
        _text(tiles[0], f"object {object_id}: never seen", (10, tile // 2))
    per_row = 5
    while len(tiles) % per_row and len(tiles) > per_row:
        tiles.append(np.zeros_like(tiles[0]))
    lines = [np.concatenate(tiles[i:i + per_row], 1) for i in range(0, len(tiles), per_row)]
    return np.concatenate(lines, 0)


def plan_nodes(out: Path, dataset: str, scan: Scan, frame: np.ndarray | None) -> dict[int, dict]:
    """Node id → {xy (2,) centroid in ``frame`` (scan → target 4×4; None: the scan's own), label}."""
    nodes = read_rows(out, dataset, "nodes", scan.scan_id)
    xyz = np.array([n["centroid"] for n in nodes], float).reshape(-1, 3)
    if frame is not None:
        xyz = transform_points(frame, xyz)
    return {int(n["node_id"]): {"xy": p[:2], "label": n["label"]} for n, p in zip(nodes, xyz)}


def floor_plan(out: Path, dataset: str, panels: list[tuple[Scan, np.ndarray | None, dict | None]],
               size: int = 520, arrows: list[tuple[np.ndarray, np.ndarray]] = ()) -> np.ndarray:
    """Top-down plans side by side: per panel (scan, its transform into the common frame or None,
    and object id → change class to colour by, or None to colour by instance), nodes with class
    names, edges with predicates; ``arrows`` (from, to) xy in the common frame go on the last panel.
    One scale for all panels, +y up."""
    placed = [plan_nodes(out, dataset, scan, frame) for scan, frame, _ in panels]
    xy = np.array([n["xy"] for nodes in placed for n in nodes.values()]).reshape(-1, 2)
    lo, span = xy.min(0) - 0.5, max(float((xy.max(0) - xy.min(0)).max()) + 1.0, 1e-6)

    def pix(p):
        return int((p[0] - lo[0]) / span * (size - 40)) + 20, size - 20 - int((p[1] - lo[1]) / span * (size - 40))

    images = []
    for (scan, _, change), nodes in zip(panels, placed):
        img = np.full((size, size, 3), 245, np.uint8)
        for e in read_rows(out, dataset, "edges", scan.scan_id):
            if e["source"] in nodes and e["target"] in nodes:
                a, b = pix(nodes[e["source"]]["xy"]), pix(nodes[e["target"]]["xy"])
                cv2.line(img, a, b, (170, 170, 170), 1, cv2.LINE_AA)
                cv2.putText(img, e["predicate"], ((a[0] + b[0]) // 2, (a[1] + b[1]) // 2), FONT, 0.28,
                            (120, 120, 120), 1, cv2.LINE_AA)
        for oid, n in nodes.items():
            color = CHANGE_COLORS[change.get(oid, "unchanged")] if change is not None else object_color(scan.room_id, oid)
            cv2.circle(img, pix(n["xy"]), 6, color, -1, cv2.LINE_AA)
            cv2.putText(img, f"{oid} {n['label']}", (pix(n["xy"])[0] + 8, pix(n["xy"])[1] + 4), FONT, 0.33,
                        (20, 20, 20), 1, cv2.LINE_AA)
        cv2.putText(img, scan.scan_id[:36], (8, 16), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        images.append(img)
    for a, b in arrows:
        cv2.arrowedLine(images[-1], pix(a), pix(b), CHANGE_COLORS["rigid"], 2, cv2.LINE_AA, tipLength=0.2)
    return np.concatenate(images, 1)


def graph_picture(out: Path, dataset: str, scan: Scan) -> np.ndarray:
    """A scan's scene graph from above, beside its reference's (in the reference's frame) for a rescan."""
    ref = scan.reference()
    if ref is None or ref.scan_id == scan.scan_id or scan.to_reference is None:
        return floor_plan(out, dataset, [(scan, None, None)])
    return floor_plan(out, dataset, [(ref, None, None), (scan, scan.to_reference, None)])


def changes_picture(out: Path, dataset: str, scan: Scan) -> np.ndarray | None:
    """A rescan beside its reference, in the reference's frame, objects coloured by change class
    (:data:`CHANGE_COLORS`), rigid moves as arrows from where the object was to where it is; None
    for a scan without a reference."""
    ref = scan.reference()
    if ref is None or ref.scan_id == scan.scan_id or scan.to_reference is None:
        return None
    rows = read_scan(out, dataset, "correspondences", scan.scan_id).to_pylist()
    here = {r["object_id"]: r["change"] for r in rows if r["in_scan"]}
    there = {r["reference_object_id"]: r["change"] for r in rows if r["in_reference"] and r["reference_object_id"]}
    now = plan_nodes(out, dataset, scan, scan.to_reference)
    before = plan_nodes(out, dataset, ref, None)
    arrows = [(before[r["reference_object_id"]]["xy"], now[r["object_id"]]["xy"]) for r in rows
              if r["change"] == "rigid" and r["object_id"] in now and r["reference_object_id"] in before]
    return floor_plan(out, dataset, [(ref, None, there), (scan, scan.to_reference, here)], arrows=arrows)


def _colour_depth(depth: np.ndarray, top: float) -> np.ndarray:
    """Depth (m) as a TURBO colour map over [0, top] m; no measurement (0) in black."""
    scaled = np.clip(depth / max(top, 1e-6) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth <= 0] = 0
    return rgb


def depth_picture(scan: Scan, frame_idx: int, resolution, tolerance: float) -> np.ndarray:
    """Rendered depth | sensor depth | |difference| (white where within ``tolerance`` m, red where not)
    of one frame, on the depth image's grid (nearest colour pixel, as pose QA samples it); upright."""
    frame = next(f for f in scan.frames() if f.index == frame_idx)
    cam = projection_camera(scan, resolution)
    _, rendered = render(scan, frame, cam)
    sensor = frame.depth_m()
    rendered = cv2.resize(rendered, (sensor.shape[1], sensor.shape[0]), interpolation=cv2.INTER_NEAREST)
    both = (rendered > 0) & (sensor > 0)
    top = float(np.percentile(np.concatenate([rendered[rendered > 0], sensor[sensor > 0]]), 98)) if both.any() else 1
    error = np.zeros(sensor.shape + (3,), np.uint8)
    error[both] = np.where((np.abs(rendered - sensor)[both] < tolerance)[:, None], 255, [[220, 30, 30]])
    panels = [_colour_depth(rendered, top), _colour_depth(sensor, top), error]
    if scan.dataset.sideways:
        panels = [rotate_image_cw(p) for p in panels]
    scale = 240 / panels[0].shape[0]
    panels = [cv2.resize(p, (int(p.shape[1] * scale), 240), interpolation=cv2.INTER_NEAREST) for p in panels]
    for p, title in zip(panels, ("rendered", "sensor", f"|error| < {tolerance} m")):
        _text(p, title, (6, 16))
    return np.concatenate(panels, 1)


def stack(images: list[np.ndarray]) -> np.ndarray:
    """Pictures one above the other, padded white to the widest."""
    width = max(i.shape[1] for i in images)
    return np.concatenate([np.pad(i, ((0, 0), (0, width - i.shape[1]), (0, 0)), constant_values=255) for i in images])
