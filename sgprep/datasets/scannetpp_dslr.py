"""ScanNet++'s DSLR stills as a dataset of their own, ``scannetpp-dslr`` (docs/datasets.md, ScanNet++).

The same scenes, mesh, annotation and splits as :mod:`sgprep.datasets.scannetpp`; the frames are
the DSLR images instead of the iPhone stream. Layout::

    <root>/data/<scene>/dslr/resized_images/DSC#####.JPG     fisheye stills (Kannala–Brandt)
                             colmap/{cameras,images}.txt      one OPENCV_FISHEYE camera, world-to-camera poses
                             [resized_anon_masks/ train_test_lists.json nerfstudio/transforms.json]

**Poses** are COLMAP's ``images.txt`` (world-to-camera in the mesh frame, inverted), never
nerfstudio's ``transforms.json``, which is in another frame (scannetpp#50, #160). **Frames** are the
images COLMAP registers named ``DSC<number>.JPG`` (any folder prefix dropped); a frame's index is
that number. **Images** are
undistorted to a pinhole camera on decode, as the toolbox's ``dslr/undistort.py`` does it
(:mod:`sgprep.geometry.fisheye`), so every product refers to the undistorted image. There is no depth,
hence no pose QA. ``train_test_lists.json`` (a novel-view split of one scene's images) and the
anonymisation masks shape no product: the anonymised vertices are id 0 already.
"""

from __future__ import annotations

import re
from functools import cached_property
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from sgprep.datasets.frames import Frame, read_pose
from sgprep.datasets.scannetpp import ImageFiles, ScanNetPP, ScanNetPPScan
from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import Camera, camera_problem
from sgprep.geometry.fisheye import Fisheye, Undistortion
from sgprep.io.colmap import read_cameras, read_images

IMAGE_RE = re.compile(r"^DSC(\d+)\.JPG$")
IMAGES = "resized_images"
REDOWNLOAD = "re-download the scene's dslr/ assets with the ScanNet++ download script"


class ScanNetPPDslr(ScanNetPP):
    """A ScanNet++ root read through its DSLR images."""

    name = "scannetpp-dslr"

    def scan(self, scan_id: str) -> ScanNetPPDslrScan:
        return ScanNetPPDslrScan(self, self.scene_id(scan_id))


class DslrImages(ImageFiles):
    """``resized_images/<name>`` of each frame index, undistorted on decode (a FrameSource without depth)."""

    def __init__(self, folder: Path, names: dict[int, str], undistort: Undistortion | None):
        super().__init__(lambda i: folder / names[i], REDOWNLOAD, undistort)
        self.folder, self.names = folder, names

    def where(self, index: int, kind: str) -> str:
        if kind == "colour":
            return str(self.path(index))
        return f"{self.folder.parent / 'colmap' / 'images.txt'} image {self.names[index]}"

    def depth(self, index: int) -> np.ndarray:
        raise NotImplementedError("a DSLR still has no depth: its Frame.depth_camera is None, read nothing")


class ScanNetPPDslrScan(ScanNetPPScan):
    """One ScanNet++ scene through its DSLR stills."""

    def __init__(self, dataset: ScanNetPPDslr, scan_id: str):
        super().__init__(dataset, scan_id)
        self.dslr = self.folder / "dslr"

    def __repr__(self) -> str:
        return f"ScanNetPPDslrScan({self.scan_id!r})"

    def input_files(self) -> list[Path]:
        return ScanNetPP.shared_files(self.dataset.root) + sorted(
            p for sub in (self.scans, self.dslr / IMAGES, self.dslr / "colmap") if sub.is_dir()
            for p in sub.rglob("*") if p.is_file())

    @property
    def colmap_images(self) -> Path:
        return self.dslr / "colmap" / "images.txt"

    @property
    def colmap_cameras(self) -> Path:
        return self.dslr / "colmap" / "cameras.txt"

    @cached_property
    def colmap(self) -> dict[str, tuple[np.ndarray, int]]:
        """COLMAP's registered DSLR images: file name (any folder prefix dropped) → (camera-to-world,
        camera id). DataError for none, or for one name twice."""
        if not self.colmap_images.is_file():
            raise MissingFileError(self.colmap_images, REDOWNLOAD)
        images: dict[str, tuple[np.ndarray, int]] = {}
        for name, entry in read_images(self.colmap_images).items():
            if images.setdefault(Path(name).name, entry) is not entry:
                raise DataError(self.colmap_images, f"registers {Path(name).name} twice", REDOWNLOAD)
        if not images:
            raise DataError(self.colmap_images, "registers no image", REDOWNLOAD)
        return images

    @cached_property
    def names(self) -> dict[int, str]:
        """Frame index (the number in ``DSC<number>.JPG``) → image name, of the registered images.
        DataError where none is so named (no frame at all is a fault, not an empty scene) or two
        names give one number."""
        names: dict[int, str] = {}
        for name in sorted(self.colmap):
            m = IMAGE_RE.match(name)
            if m and names.setdefault(int(m.group(1)), name) != name:
                raise DataError(self.colmap_images, f"registers {names[int(m.group(1))]} and {name}: one frame "
                                "number twice", REDOWNLOAD)
        if not names:
            raise DataError(self.colmap_images, f"registers {len(self.colmap)} image(s), none named "
                            f"DSC<number>.JPG (e.g. {next(iter(sorted(self.colmap)))})",
                            "sgprep reads the release's DSLR names, DSC<number>.JPG")
        return names

    stray_reason = "not named DSC<number>.JPG"
    stray_fix = "rename them DSC<number>.JPG to read them"

    def stray_images(self) -> list[str]:
        """Registered images not named ``DSC<number>.JPG``: no frame index, no stage reads them."""
        return sorted(n for n in self.colmap if not IMAGE_RE.match(n))

    @cached_property
    def _camera(self) -> tuple[Camera, Undistortion | None]:
        """(the pinhole camera of the frames, the undistortion that makes them) from ``cameras.txt``."""
        where = self.colmap_cameras
        cams = read_cameras(where)
        used = {cam for _, cam in self.colmap.values()}
        if len(used) > 1:
            raise DataError(self.colmap_images, f"uses {len(used)} cameras ({sorted(used)})",
                            "sgprep reads one DSLR camera a scene, as released")
        if not used <= set(cams):
            raise DataError(where, f"lacks camera {min(used)}, which images.txt uses", REDOWNLOAD)
        cam = cams[used.pop()]
        if cam.model == "OPENCV_FISHEYE":
            try:
                undistort = Fisheye(cam.K, cam.width, cam.height, cam.distortion).undistortion()
            except cv2.error as err:  # degenerate intrinsics
                raise DataError(where, f"has a fisheye camera OpenCV cannot undistort ({err})".replace("\n", " "),
                                REDOWNLOAD) from None
            camera = undistort.camera
        elif cam.model in ("PINHOLE", "SIMPLE_PINHOLE"):
            camera, undistort = Camera(cam.K, cam.width, cam.height), None
        else:
            raise DataError(where, f"has a {cam.model} camera", "sgprep reads DSLR cameras of model "
                            "OPENCV_FISHEYE (as released) or PINHOLE / SIMPLE_PINHOLE")
        problem = camera_problem(camera)
        if problem:
            raise DataError(where, problem, REDOWNLOAD)
        return camera, undistort

    def cameras(self) -> tuple[Camera, None]:
        """(the undistorted pinhole camera, None: no depth)."""
        return self._camera[0], None

    def frame_indices(self) -> list[int]:
        return sorted(self.names)

    def pose(self, index: int) -> np.ndarray:
        """(4, 4) camera-to-world of DSLR frame ``index``: COLMAP's world-to-camera, inverted."""
        return self.colmap[self.names[index]][0].copy()

    def frames(self) -> Iterator[Frame]:
        """Stream the DSLR frames, undistorted, in index order."""
        camera, undistort = self._camera
        source = DslrImages(self.dslr / IMAGES, self.names, undistort)
        for i in self.frame_indices():
            pose, fault = read_pose(i, self.pose)
            yield Frame(i, pose, camera, None, source, pose_fault=fault)
