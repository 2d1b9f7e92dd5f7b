"""A scan as one ``.glb`` (glTF binary, written with trimesh): the instance-coloured mesh and a camera
frustum per frame, in the scan's own frame (metres, +z up). Any glTF viewer opens it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgprep.datasets.base import Scan
from sgprep.geometry.transforms import transform_points
from sgprep.store.shards import write_bytes_atomic
from sgprep.viz.colors import palette

FRUSTUM_M = 0.25  # depth of a drawn frustum


def frustum(camera, pose: np.ndarray, depth: float = FRUSTUM_M) -> tuple[np.ndarray, np.ndarray]:
    """(5, 3) world points (apex, 4 image corners at ``depth``) and (4, 3) faces of a camera's pyramid."""
    corners = np.array([[0, 0], [camera.width, 0], [camera.width, camera.height], [0, camera.height]], float) - 0.5
    rays = np.c_[(corners[:, 0] - camera.cx) / camera.fx, (corners[:, 1] - camera.cy) / camera.fy, np.ones(4)]
    points = transform_points(pose, np.vstack([np.zeros(3), rays * depth]))
    return points, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])


def scan_glb(scan: Scan, path: Path, every: int = 1) -> Path:
    """Write ``path``: node ``mesh`` coloured by instance (stable colours), nodes ``frame-<i>`` frustums
    of every ``every``-th frame with a usable pose."""
    import trimesh  # a missing one is the CLI's one-line 'pip install sgprep[viz]' (errors.missing_extra)

    mesh = scan.mesh()
    colors = palette(scan.room_id, np.unique(mesh.instance))[mesh.instance.astype(np.int64)]
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.Trimesh(mesh.points, mesh.faces, vertex_colors=colors, process=False), node_name="mesh",
                       geom_name="mesh")
    camera = scan.cameras()[0]
    for frame in scan.frames():
        if frame.index % every or frame.pose_problem:
            continue
        points, faces = frustum(camera, frame.pose)
        shape = trimesh.Trimesh(points, faces, vertex_colors=np.tile([40, 40, 40, 255], (5, 1)), process=False)
        scene.add_geometry(shape, node_name=f"frame-{frame.index}", geom_name=f"frame-{frame.index}")
    write_bytes_atomic(path, scene.export(file_type="glb"))
    return path
