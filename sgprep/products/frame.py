"""One frame's products: the instance mesh projected into a posed frame, and everything computed
from that one projection (patch labels, per-object pixels/boxes/visibility, pose QA, the id map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgprep.config import ProjectConfig
from sgprep.datasets.base import Scan
from sgprep.datasets.frames import MISSING_COLOUR, UNREADABLE_COLOUR, Frame
from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import Camera
from sgprep.geometry import raster
from sgprep.geometry.engines import make_engine
from sgprep.io.images import encode_png
from sgprep.products.depth_qa import depth_at, depth_pixels, depth_qa
from sgprep.products.patches import FrameStats, frame_stats

MAX_ID = 65535  # ids are uint16 in the shards, as in the 3RScan PLY


def face_labels(instance: np.ndarray, faces: np.ndarray, rule: str = "majority") -> np.ndarray:
    """(F,) instance of each triangle (``instance`` (V,), ``faces`` (F, 3)): the majority of its three
    vertices, else its first vertex; with ``rule="first"`` its first vertex always, as SceneGraphLoc and
    the ScanNet++ toolbox do (the two differ only on triangles straddling objects)."""
    a, b, c = instance[faces[:, 0]], instance[faces[:, 1]], instance[faces[:, 2]]
    return a if rule == "first" else np.where(b == c, b, a)


def colour_fault(frame: Frame, camera: Camera) -> str | None:
    """Why the frame's colour image is unusable (absent, not a JPEG/PNG, truncated, not ``camera``'s
    size), or None; from its header (``sgprep check`` decodes every pixel)."""
    try:
        shape = frame.color_shape()
    except MissingFileError:
        return MISSING_COLOUR
    except DataError:
        return UNREADABLE_COLOUR
    return None if shape == (camera.height, camera.width) else UNREADABLE_COLOUR


@dataclass(frozen=True)
class FrameProducts:
    """What one frame yields.

    Attributes:
        stats: patch labels and per-object pixels/boxes (:class:`~sgprep.products.patches.FrameStats`).
        visibility: (N,) float32 occlusion-aware visibility of ``stats.object_ids`` (NaN = unknown).
        depth_qa: (valid fraction, agreement, median error m) or None when the depth is unreadable or
            the camera has no depth sensor.
        labelled: fraction of pixels with a non-zero id.
        png16: the lossless id map as 16-bit PNG bytes, when asked for.
    """

    stats: FrameStats
    visibility: np.ndarray
    depth_qa: tuple | None
    labelled: float
    png16: bytes | None


class FrameProjector:
    """One scan's mesh and cameras, ready to turn a frame into its :class:`FrameProducts`; thread-safe.

    Each frame's triangles are projected once, then rasterized writing labels, not face ids (a face's
    label is all any product needs), and drawn again on the reduced camera for occlusion-aware visibility;
    ``engine: embree`` only changes who renders the full-resolution map and depth.
    """

    def __init__(self, scan: Scan, p: ProjectConfig):
        self.p = p
        mesh = scan.mesh()
        instance = mesh.instance.astype(np.int64)
        if instance.max(initial=0) > MAX_ID:
            raise DataError(scan.folder, f"has instance ids above {MAX_ID}", "such ids do not fit the uint16 shards")
        # Triangles grouped by label (stable), so the visibility pass counts each object's pixels once.
        # Labels are compact: label k is instance id ids[k], and ids[0] = 0 (unannotated, or no surface).
        ids, label = np.unique(np.append(0, face_labels(instance, mesh.faces, p.face_rule)),
                                return_inverse=True)
        self.ids, label = ids.astype(np.uint16), label[1:].astype(np.int32)
        order = np.argsort(label, kind="stable")
        self.points, self.faces, self.labels = mesh.points, np.ascontiguousarray(mesh.faces[order]), label[order]
        self.mesh_ids = set(np.unique(mesh.instance).tolist()) - {0}
        self.stored_cam, self.depth_cam = scan.cameras()
        self.color_cam = self.stored_cam if p.resolution is None else self.stored_cam.scaled(*p.resolution)
        self.vis_cam = self.color_cam.scaled(max(1, round(self.color_cam.width * p.visibility_scale)),
                                             max(1, round(self.color_cam.height * p.visibility_scale)))
        # no depth sensor (a DSLR): no pose QA
        self.depth_pixels = None if self.depth_cam is None else depth_pixels(self.color_cam, self.depth_cam)
        if p.engine == "embree":
            self.embree = make_engine("embree", self.points, self.faces)
            self.face_label = np.append(self.labels, 0)  # face −1 (a miss) reads label 0
        else:
            self.embree = None

    def __call__(self, frame: Frame) -> FrameProducts | str:
        """The frame's products, or the reason it is skipped (:mod:`sgprep.datasets.frames`): a frame
        without a usable pose or colour image can neither be labelled nor trained on."""
        p, cam = self.p, self.color_cam
        fault = frame.pose_problem or colour_fault(frame, self.stored_cam)
        if fault:
            return fault
        label, iz, seen, cover = raster.render(self.points, self.faces, self.labels, cam, frame.pose,
                                               visibility=self.vis_cam, miss=0, full=self.embree is None)
        rendered = {"iz": iz}
        if self.embree:
            face, depth = self.embree.render(cam, frame.pose)
            label, rendered = self.face_label[face], {"depth": depth}
        qa = None if self.depth_pixels is None else \
            depth_qa(frame, depth_at(self.depth_pixels, **rendered), self.depth_cam, p.depth_tolerance_m)
        stats = frame_stats(label, *p.patch_grid, p.patch_rule, p.patch_threshold, values=self.ids)
        oid = np.searchsorted(self.ids, stats.object_ids)
        with np.errstate(invalid="ignore", divide="ignore"):
            visibility = np.where(cover[oid] > 0, seen[oid] / cover[oid], np.nan).astype(np.float32)
        labelled = float(stats.pixels.sum()) / label.size
        return FrameProducts(stats, visibility, qa, labelled, encode_png(self.ids[label]) if p.save_id_maps else None)
