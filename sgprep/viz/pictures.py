"""The pictures of ``sgprep viz``, each an (H, W, 3) uint8 RGB array drawn from the shards and the raw
frames with OpenCV/numpy (so tests can read its pixels), under a title band naming the dataset, the
scan (reference or rescan of which), and the frame or object; :func:`save_picture` writes one.

* :func:`frame_picture` — a frame with its per-pixel instance overlay (re-projected from the mesh),
  the patch grid with each patch's label and coverage, and a legend; upright for 3RScan, enlarged
  until a patch holds its two lines of text (ScanNet's 14-px patches: 3×).
* :func:`object_sheet` — an object's top-K views, each with its crop levels, pixels and visibility.
* :func:`patch_tint` — a frame with its patch labels as colours (the report's frame strip).

The top-down plans of scene graphs and changes are in :mod:`sgprep.viz.plans`.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from sgprep.datasets.base import Scan
from sgprep.geometry.camera import Camera, rotate_image_cw
from sgprep.geometry.engines import make_engine
from sgprep.graphs.relations import STRUCTURE
from sgprep.io.images import decode_png16, encode_png
from sgprep.products.frame import face_labels
from sgprep.products.patches import patch_edges, patch_index
from sgprep.store.layout import read_scan
from sgprep.store.shards import write_bytes_atomic
from sgprep.viz import text
from sgprep.viz.colors import ink, object_color, palette

MIN_CELL = 40  # pixels a patch needs to hold its two lines of text; smaller grids are enlarged
LEGEND_W = 190


def save_picture(image: np.ndarray, path: Path, quality: int = 88) -> Path:
    """Write an RGB picture as PNG (lossless) or, for a ``.jpg`` path, JPEG; parents created, a
    symbolic link at ``path`` refused (:func:`sgprep.store.shards.replacing`)."""
    if path.suffix == ".jpg":
        data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])[1]
        write_bytes_atomic(path, data.tobytes())
    else:
        write_bytes_atomic(path, encode_png(image))
    return path


def caption(scan: Scan) -> str:
    """``<dataset> scan <id>`` and, where the dataset has reference scans, ``(reference)`` or
    ``(rescan of <reference id>)``."""
    ref = scan.reference()
    role = "" if ref is None else " (reference)" if ref.scan_id == scan.scan_id else f" (rescan of {ref.scan_id})"
    return f"{scan.dataset.name} scan {scan.scan_id}{role}"


def projection_camera(scan: Scan, resolution) -> Camera:
    """The colour camera ``project`` labelled at (``resolution`` (W, H) or None: native)."""
    cam = scan.cameras()[0]
    return cam if resolution is None else cam.scaled(*resolution)


def find_frame(scan: Scan, frame_idx: int):
    """The frame of index ``frame_idx`` (ValueError when the scan has none)."""
    for frame in scan.frames():
        if frame.index == frame_idx:
            return frame
    raise ValueError(f"{scan.scan_id} has no frame {frame_idx}")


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


def patch_row(out: Path, dataset: str, scan_id: str, frame_idx: int) -> dict:
    """The ``patches`` row of one frame (ValueError when the frame was not projected)."""
    table = read_scan(out, dataset, "patches", scan_id)
    for row in [] if table is None else table.to_pylist():
        if row["frame_idx"] == frame_idx:
            return row
    raise ValueError(f"{scan_id} has no projected frame {frame_idx}")


def enlargement(cam: Camera, grid) -> int:
    """The integer factor that makes the smaller side of a patch at least :data:`MIN_CELL` pixels."""
    return max(1, math.ceil(MIN_CELL / min(cam.height / grid[0], cam.width / grid[1])))


def frame_picture(out: Path, dataset: str, scan: Scan, frame_idx: int, resolution, grid) -> np.ndarray:
    """The frame with its instance overlay, patch grid, patch labels (id, coverage) and a legend."""
    frame, cam, room = find_frame(scan, frame_idx), projection_camera(scan, resolution), scan.room_id
    row, k = patch_row(out, dataset, scan.scan_id, frame_idx), enlargement(cam, grid)
    native = id_map(out, dataset, scan, frame, cam)
    ids = np.repeat(np.repeat(native, k, 0), k, 1)
    rgb = cv2.resize(frame.color(), (cam.width * k, cam.height * k), interpolation=cv2.INTER_AREA)
    lut = palette(room, np.unique(ids))
    img = np.where(ids[..., None] > 0, (0.45 * rgb + 0.55 * lut[ids]).astype(np.uint8), rgb)
    cells = np.repeat(np.repeat(patch_index(cam.height, cam.width, *grid), k, 0), k, 1)
    img[np.diff(cells, axis=0, prepend=cells[:1]) != 0] = 255  # row boundaries
    img[np.diff(cells, axis=1, prepend=cells[:, :1]) != 0] = 255  # column boundaries
    if scan.dataset.sideways:
        img = rotate_image_cw(img)
    _patch_labels(img, row, cam, grid, k, scan.dataset.sideways)
    img = _legend(img, room, [int(i) for i in np.unique(native) if i], scan.objects())
    zoom = f", shown {k}x" if k > 1 else ""
    return text.titled(img, f"{caption(scan)}, frame {frame_idx}: objects per pixel; per patch its label (top) "
                            f"and coverage{zoom}")


def _patch_labels(img: np.ndarray, row: dict, cam: Camera, grid, k: int, turned: bool) -> None:
    """Each patch's label and coverage, centred in its cell, in black or white by the cell's colour."""
    rows, cols = grid
    ys, xs = patch_edges(cam.height, rows) * k, patch_edges(cam.width, cols) * k
    for n, (label, cover) in enumerate(zip(row["labels"], row["coverage"])):
        r, c = divmod(n, cols)
        x, y = (xs[c] + xs[c + 1]) / 2, (ys[r] + ys[r + 1]) / 2
        if turned:  # raw (u, v) lands on (H − 1 − v, u)
            x, y = cam.height * k - 1 - y, x
        color = ink(img[int(y), int(x)])
        text.centred(img, str(label), (x, y - 6), 0.35, color)
        text.centred(img, f"{cover:.2f}", (x, y + 7), 0.3, color)


def _legend(img: np.ndarray, room: str, ids: list[int], objects: dict) -> np.ndarray:
    """``img`` with a side panel: a swatch and ``id class`` per object."""
    panel = np.full((img.shape[0], LEGEND_W, 3), 30, np.uint8)
    text.draw(panel, "objects (id class)", (8, 16), 0.4, (200, 200, 200), None)
    for n, i in enumerate(ids[: (img.shape[0] - 30) // 16]):
        y = 36 + 16 * n
        cv2.rectangle(panel, (8, y - 10), (20, y + 2), object_color(room, i), -1)
        name = objects[i].label if i in objects else "?"
        text.draw(panel, f"{i} {name}"[:24], (26, y), 0.38, (255, 255, 255), None)
    return np.concatenate([img, panel], 1)


def seen_objects(out: Path, dataset: str, scan: Scan, structure: bool = False) -> list[int]:
    """Object ids by number of top-K views, most first (ties: lowest id); without structure (floor,
    wall, ceiling) unless ``structure``."""
    rows = read_scan(out, dataset, "object_views", scan.scan_id)
    labels = {i: o.label for i, o in scan.objects().items()}
    rows = [r for r in ([] if rows is None else rows.to_pylist())
            if r["views"] and (structure or labels.get(r["object_id"]) not in STRUCTURE)]
    return [r["object_id"] for r in sorted(rows, key=lambda r: (-len(r["views"]), r["object_id"]))]


def most_seen(out: Path, dataset: str, scan: Scan) -> int | None:
    """The non-structural object with the most top-K views (else any object); None when none is seen."""
    found = seen_objects(out, dataset, scan) or seen_objects(out, dataset, scan, structure=True)
    return found[0] if found else None


def upright(scan: Scan, image: np.ndarray) -> np.ndarray:
    """A stored-orientation image of ``scan`` turned upright (3RScan), else as it is."""
    return rotate_image_cw(image) if scan.dataset.sideways else image


def fit_height(image: np.ndarray, height: int) -> np.ndarray:
    """``image`` resized to ``height`` pixels, aspect kept."""
    width = max(1, round(image.shape[1] * height / image.shape[0]))
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def shrink(scan: Scan, image: np.ndarray, height: int) -> tuple[np.ndarray, float]:
    """A stored-orientation image resized so that it is ``height`` px high once upright, and the
    scale applied (to draw at before turning it, so strokes keep their width)."""
    scale = height / image.shape[1 if scan.dataset.sideways else 0]
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


def object_tiles(out: Path, dataset: str, scan: Scan, object_id: int, resolution, height: int = 320) -> list:
    """One tile per top-K view of an object: the upright frame (``height`` px high, its own aspect)
    with the crop levels in the object's colour (thin to thick = tight to wide) above a caption of
    the frame index, visible pixels and visibility."""
    rows = {r["object_id"]: r["views"] for r in read_scan(out, dataset, "object_views", scan.scan_id).to_pylist()}
    cam, color = projection_camera(scan, resolution), object_color(scan.room_id, object_id)
    frames = {f.index: f for f in scan.frames()}
    tiles = []
    for view in rows.get(object_id, []):
        rgb, _ = shrink(scan, frames[view["frame_idx"]].color(), height)
        scale = rgb.shape[1] / cam.width  # crops are in the projection camera's pixels
        for level, box in enumerate(view["crops"]):
            x0, y0, x1, y1 = (int(round(v * scale)) for v in box)
            cv2.rectangle(rgb, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), color, 1 + level, cv2.LINE_AA)
        tile = upright(scan, rgb)
        band = np.full((20, tile.shape[1], 3), 30, np.uint8)
        vis = "?" if view["visibility"] is None else f"{view['visibility']:.2f}"  # None: too small to rate
        label = f"frame {view['frame_idx']}  {view['pixels']} px  vis {vis}"
        text.draw(band, label, (4, 14), min(0.4, 0.4 * (tile.shape[1] - 8) / text.box(label, (0, 0), 0.4)[2]),
                  (255, 255, 255), None)
        tiles.append(np.concatenate([tile, band], 0))
    return tiles


def object_sheet(out: Path, dataset: str, scan: Scan, object_id: int, resolution, height: int = 320,
                 per_row: int = 5) -> np.ndarray:
    """An object's top-K views (:func:`object_tiles`) as a contact sheet of ``per_row`` tiles a row."""
    tiles = object_tiles(out, dataset, scan, object_id, resolution, height)
    name = scan.objects()[object_id].label if object_id in scan.objects() else "?"
    if not tiles:
        tiles = [np.zeros((height, height, 3), np.uint8)]
        text.draw(tiles[0], "never seen", (10, height // 2), 0.5)
    while len(tiles) % per_row and len(tiles) > per_row:
        tiles.append(np.zeros_like(tiles[0]))
    lines = [np.concatenate(tiles[i:i + per_row], 1) for i in range(0, len(tiles), per_row)]
    return text.titled(np.concatenate(lines, 0), f"{caption(scan)}, object {object_id} {name}: top {len(tiles)} "
                                                 "views by visible pixels, crops tight to wide (thin to thick)")


def patch_tint(out: Path, dataset: str, scan: Scan, frame, grid, height: int) -> np.ndarray:
    """The upright frame, ``height`` px high, each patch tinted by its label's colour (0: untinted)."""
    labels = np.asarray(patch_row(out, dataset, scan.scan_id, frame.index)["labels"], np.int64).reshape(grid)
    rgb, _ = shrink(scan, frame.color(), height)
    ids = cv2.resize(labels.astype(np.uint16), rgb.shape[1::-1], interpolation=cv2.INTER_NEAREST).astype(np.int64)
    tint = palette(scan.room_id, np.unique(labels))[ids]
    return upright(scan, np.where(ids[..., None] > 0, (0.5 * rgb + 0.5 * tint).astype(np.uint8), rgb))


def _colour_depth(depth: np.ndarray, top: float) -> np.ndarray:
    """Depth (m) as a TURBO colour map over [0, top] m; no measurement (0) in black."""
    scaled = np.clip(depth / max(top, 1e-6) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth <= 0] = 0
    return rgb


def depth_picture(scan: Scan, frame_idx: int, resolution, tolerance: float) -> np.ndarray:
    """Rendered depth | sensor depth | |difference| (white where within ``tolerance`` m, red where not)
    of one frame, on the depth image's grid (nearest colour pixel, as pose QA samples it); upright."""
    frame = find_frame(scan, frame_idx)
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
        text.draw(p, title, (6, 16), 0.4)
    return np.concatenate(panels, 1)


def stack(images: list[np.ndarray]) -> np.ndarray:
    """Pictures one above the other, padded white to the widest."""
    width = max(i.shape[1] for i in images)
    return np.concatenate([np.pad(i, ((0, 0), (0, width - i.shape[1]), (0, 0)), constant_values=255) for i in images])
