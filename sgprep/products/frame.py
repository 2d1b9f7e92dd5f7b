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
from sgprep.products.depth_qa import depth_qa
from sgprep.products.patches import FrameStats, frame_stats, patch_index

MAX_ID = 65535  # ids are uint16 in the shards, as in the 3RScan PLY


def face_labels(instance: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) instance of each triangle: the majority of its three vertices, else its first vertex.

    (SceneGraphLoc takes the first vertex always; the two differ only on triangles straddling objects.)
    """
    a, b, c = instance[faces[:, 0]], instance[faces[:, 1]], instance[faces[:, 2]]
    return np.where(b == c, b, a)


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
        depth_qa: (valid fraction, agreement, median error m) or None when the depth is unreadable.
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

    Each frame is projected once by the z-buffer's projection step, which also feeds the visibility
    pass; ``engine: embree`` only changes who renders the full-resolution id and depth maps.
    """

    def __init__(self, scan: Scan, p: ProjectConfig, threads: int):
        self.p = p
        mesh = scan.mesh()
        instance = mesh.instance.astype(np.int64)
        if instance.max(initial=0) > MAX_ID:
            raise DataError(scan.folder, f"has instance ids above {MAX_ID}", "such ids do not fit the uint16 shards")
        # Triangles grouped by object (stable), so the visibility pass counts each object's pixels once.
        labels = face_labels(instance, mesh.faces)
        order = np.argsort(labels, kind="stable")
        self.points, self.faces, self.tri_label = mesh.points, np.ascontiguousarray(mesh.faces[order]), labels[order]
        self.lut = np.append(self.tri_label, 0).astype(np.uint16)  # face −1 (a miss) reads 0
        self.n_ids = int(instance.max(initial=0)) + 1
        self.mesh_ids = set(np.unique(mesh.instance).tolist()) - {0}
        self.stored_cam, self.depth_cam = scan.cameras()
        self.color_cam = self.stored_cam if p.resolution is None else self.stored_cam.scaled(*p.resolution)
        self.vis_cam = self.color_cam.scaled(max(1, round(self.color_cam.width * p.visibility_scale)),
                                             max(1, round(self.color_cam.height * p.visibility_scale)))
        self.embree = make_engine("embree", self.points, self.faces) if p.engine == "embree" else None
        rows, cols = p.patch_grid
        self.patch = patch_index(self.color_cam.height, self.color_cam.width, rows, cols)
        self.area = np.bincount(self.patch.ravel(), minlength=rows * cols)
        self.parallel_kernels = threads == 1  # frames in threads: each frame single-threaded

    def __call__(self, frame: Frame) -> FrameProducts | str:
        """The frame's products, or the reason it is skipped (:mod:`sgprep.datasets.frames`): a frame
        without a usable pose or colour image can neither be labelled nor trained on."""
        p, cam = self.p, self.color_cam
        fault = frame.pose_problem or colour_fault(frame, self.stored_cam)
        if fault:
            return fault
        tris = raster.screen_triangles(self.points, self.faces, cam.K, frame.pose, cam.width, cam.height)
        face, depth = self.embree.render(cam, frame.pose) if self.embree else \
            raster.zbuffer(tris, cam.width, cam.height, parallel=self.parallel_kernels)
        ids = self.lut[face]
        stats = frame_stats(ids, self.patch, len(self.area), p.patch_rule, p.patch_threshold, self.area)
        seen, cover = raster.visibility(tris, self.tri_label[tris[:, 9].astype(np.int64)], self.n_ids, cam,
                                        self.vis_cam)
        oid = stats.object_ids.astype(np.int64)
        with np.errstate(invalid="ignore", divide="ignore"):
            visibility = np.where(cover[oid] > 0, seen[oid] / cover[oid], np.nan).astype(np.float32)
        return FrameProducts(stats, visibility, depth_qa(frame, depth, cam, self.depth_cam, p.depth_tolerance_m),
                             float(np.count_nonzero(ids)) / ids.size, encode_png(ids) if p.save_id_maps else None)
