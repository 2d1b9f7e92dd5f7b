"""Posed RGB-D frames, read lazily from whatever container a dataset stores them in, and the
reasons a frame is skipped (the keys of a scan report's ``skipped``)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import RAW_TO_UPRIGHT, Camera, rotate_image_cw
from sgprep.geometry.transforms import rigid_problem


#: Frame-level faults: the frame is skipped under this reason, the rest of the scan goes on.
MISSING_POSE = "missing pose"
UNREADABLE_POSE = "unreadable pose"
INVALID_POSE = "invalid pose"  # parsed, but NaN/inf or not rigid (real ScanNet has such frames)
MISSING_COLOUR = "missing colour"
UNREADABLE_COLOUR = "unreadable colour"  # undecodable, truncated or of the wrong size
#: A depth fault only drops the frame's pose QA; its labels do not need depth.
NO_DEPTH_QA = "unreadable depth (no pose QA)"


class FrameSource(Protocol):
    """Where a scan's frame images live (a zip, a folder, a ``.sens`` file). Reads one frame at a time."""

    def color(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``index`` in the stored orientation."""

    def color_size(self, index: int) -> tuple[int, int]:
        """(H, W) of frame ``index``'s colour image from its header; raises as :meth:`color` does."""

    def depth(self, index: int) -> np.ndarray:
        """(h, w) uint16 depth of frame ``index`` in millimetres (0 = invalid)."""

    def where(self, index: int, kind: str) -> str:
        """The file (or place in a file) of frame ``index``'s ``colour``, ``depth`` or ``pose``, for messages."""


@dataclass(frozen=True)
class Frame:
    """One posed RGB-D frame; its images are decoded only when asked for.

    Attributes:
        index: frame number in the sequence (0-based, as in the file names).
        pose: (4, 4) camera-to-world in metres, OpenCV axes, the scan's own frame. May be invalid
            (NaN/inf/non-rigid) in real data, or NaN where the reader could not read it
            (:attr:`pose_fault`): check :attr:`pose_problem` before use.
        color_camera: intrinsics and size of :meth:`color`.
        depth_camera: intrinsics and size of :meth:`depth`; None for images without a depth sensor.
        sideways: the images are stored rotated (3RScan's raw orientation); :meth:`upright` fixes it.
    """

    index: int
    pose: np.ndarray
    color_camera: Camera
    depth_camera: Camera | None
    source: FrameSource
    depth_shift: float = 1000.0  # depth units per metre (``m_depthShift`` / the .sens header)
    sideways: bool = False
    turned: bool = False  # images rotated 90° clockwise on decode (set by upright())
    pose_fault: str | None = None  # MISSING_POSE or UNREADABLE_POSE: the reader found no usable pose file

    @property
    def pose_problem(self) -> str | None:
        """Why the pose is unusable: :data:`MISSING_POSE`, :data:`UNREADABLE_POSE`, or
        :data:`INVALID_POSE` (NaN/inf, not rigid); ``None`` when it is usable."""
        return self.pose_fault or (INVALID_POSE if rigid_problem(self.pose) else None)

    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        img = self.source.color(self.index)
        return rotate_image_cw(img) if self.turned else img

    def color_shape(self) -> tuple[int, int]:
        """(H, W) of :meth:`color`, read from the image's header (nothing decoded)."""
        h, w = self.source.color_size(self.index)
        return (w, h) if self.turned else (h, w)

    def depth(self) -> np.ndarray:
        """(h, w) uint16 depth in 1/``depth_shift`` metres (millimetres in both datasets), registered
        to colour; 0 = no measurement."""
        img = self.source.depth(self.index)
        return rotate_image_cw(img) if self.turned else img

    def depth_m(self) -> np.ndarray:
        """(h, w) float32 depth in metres; 0 = no measurement."""
        return self.depth().astype(np.float32) / np.float32(self.depth_shift)

    def upright(self) -> Frame:
        """This frame seen upright: 3RScan frames rotated 90° clockwise with matching intrinsics and
        pose (``pose @ RAW_TO_UPRIGHT``); frames that are already upright are returned unchanged."""
        if not self.sideways:
            return self
        return replace(self, pose=self.pose @ RAW_TO_UPRIGHT, color_camera=self.color_camera.rotated_cw(),
                       depth_camera=self.depth_camera and self.depth_camera.rotated_cw(), sideways=False, turned=True)


def read_pose(index: int, read) -> tuple[np.ndarray, str | None]:
    """(pose, fault) of frame ``index`` from ``read()``: a NaN pose and :data:`MISSING_POSE` or
    :data:`UNREADABLE_POSE` when the file is absent or not a 4×4 matrix. One bad pose never ends
    the frame stream."""
    try:
        return read(index), None
    except MissingFileError:
        return np.full((4, 4), np.nan), MISSING_POSE
    except DataError:
        return np.full((4, 4), np.nan), UNREADABLE_POSE
