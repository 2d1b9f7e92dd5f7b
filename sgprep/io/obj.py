"""Wavefront OBJ as 3RScan writes it: ``v x y z``, ``vt u v``, ``f a/ta b/tb c/tc`` triangles."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sgprep.errors import DataError
from sgprep.io.files import write_text_atomic


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int32 (0-based) of an OBJ file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "is missing", "re-download the scan")
    verts, faces = [], []
    for line in path.read_bytes().splitlines():
        if line.startswith(b"v "):
            verts.append(line[2:])
        elif line.startswith(b"f "):
            faces.append(line[2:])
    try:
        v = np.array(b" ".join(verts).split(), dtype=np.float64).reshape(-1, 3)
        # 'a/ta/na' → 'a': drop everything after each index's first slash.
        f = np.array([t.split(b"/")[0] for t in b" ".join(faces).split()], dtype=np.int64).reshape(-1, 3) - 1
    except ValueError:
        raise DataError(path, "has malformed 'v' or 'f' lines (or non-triangle faces)", "re-download the scan") from None
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise DataError(path, "has face indices outside the vertex range (truncated?)", "re-download the scan")
    return v, f.astype(np.int32)


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, mtl_name: str,
              material: str = "material_0") -> None:
    """Write an OBJ with one material and one texture coordinate per vertex (``f a/a b/b c/c``)."""
    lines = [f"mtllib {mtl_name}", f"usemtl {material}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(vertices).tolist()]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in np.asarray(uv).tolist()]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (np.asarray(faces) + 1).tolist()]
    write_text_atomic(Path(path), "\n".join(lines) + "\n")
