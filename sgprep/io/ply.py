"""PLY meshes with per-vertex properties (ASCII and binary little-endian), vectorised.

Only what 3RScan and ScanNet use: one ``vertex`` element with scalar properties and one ``face``
element whose only property is a ``list uchar int`` of vertex indices, all triangles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgprep.errors import DataError, MissingFileError
from sgprep.io.files import os_problem, read_regular, replacing

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
          "f4": "float", "f8": "double"}


@dataclass
class PlyMesh:
    """Vertex properties by name (each (V,) in the file's dtype) and (F, 3) int32 triangles."""

    vertex: dict[str, np.ndarray]
    faces: np.ndarray
    properties: list[tuple[str, str]] = field(default_factory=list)  # (name, ply type) in file order
    format: str = "ascii"

    @property
    def num_vertices(self) -> int:
        return len(next(iter(self.vertex.values())))

    @property
    def points(self) -> np.ndarray:
        """(V, 3) float64 vertex positions."""
        return np.stack([self.vertex[c] for c in "xyz"], axis=1).astype(np.float64)


def read_header(path: Path) -> tuple[str, int, list[tuple[str, str]], int, int]:
    """Parse a PLY header: (format, #vertices, vertex properties, #faces, header length in bytes)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
    except OSError as err:
        raise os_problem(path, err) from None
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise DataError(path, "is not a PLY file (no 'ply' magic or no 'end_header')", "re-download it")
    nl = head.index(b"\n", end)
    fmt, n_vert, n_face, props, element = "", 0, 0, [], None
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            element = words[1]
            if element == "vertex":
                n_vert = int(words[2])
            elif element == "face":
                n_face = int(words[2])
            else:
                raise DataError(path, f"has an unsupported element '{element}'")
        elif words[0] == "property" and element == "vertex":
            if words[1] == "list" or words[1] not in _TYPES:
                raise DataError(path, f"vertex property '{line.strip()}' is not a supported scalar")
            props.append((words[2], words[1]))
        elif words[0] == "property" and element == "face":
            if words[:2] != ["property", "list"] or _TYPES.get(words[2]) != "u1" or words[3] not in ("int", "uint", "int32", "uint32"):
                raise DataError(path, f"face property '{line.strip()}' is not 'list uchar int'")
    if fmt not in ("ascii", "binary_little_endian"):
        raise DataError(path, f"has unsupported PLY format '{fmt}'")
    return fmt, n_vert, props, n_face, nl + 1


def _check_ranges(path: Path, table: np.ndarray, props: list[tuple[str, str]]) -> None:
    """ASCII values must fit their declared type: a 70000 in a ``ushort`` would otherwise wrap to 4464."""
    for i, (name, t) in enumerate(props):
        dtype = np.dtype(_TYPES[t])
        if dtype.kind not in "iu":
            continue
        col, info = table[:, i], np.iinfo(dtype)
        bad = (col < info.min) | (col > info.max) | (col != np.round(col))
        if bad.any():
            raise DataError(path, f"vertex property '{name}' holds {col[bad][0]:g}, not a {t} "
                            f"({info.min}…{info.max})", "re-download the scan; sgprep's ids are 16-bit")


def _ascii_rows(data: bytes, n_vert: int, n_props: int, n_face: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(V, props) and (F, 4) float64 rows of an ASCII body written one row per line with single
    spaces, as every scanner writes it, parsed by pyarrow's CSV reader (4–5× faster than tokenizing
    in Python); None when the body is laid out any other way, or is short, for the general path."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    newlines = np.flatnonzero(np.frombuffer(data, np.uint8) == 10)
    if n_vert == 0 or len(newlines) < n_vert or (n_face and len(newlines) < n_vert + n_face - 1):
        return None
    cut = int(newlines[n_vert - 1]) + 1
    read = pcsv.ReadOptions(autogenerate_column_names=True, block_size=1 << 22)
    parse = pcsv.ParseOptions(delimiter=" ")
    try:
        parts = [pcsv.read_csv(pa.py_buffer(chunk), read_options=read, parse_options=parse) if chunk.strip() else None
                 for chunk in (data[:cut], data[cut:])]
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return None
    shapes = [(n_vert, n_props), (n_face, 4)]
    out = []
    for table, (rows, cols) in zip(parts, shapes):
        if table is None:
            if rows:
                return None
            out.append(np.zeros((0, cols)))
            continue
        if table.num_rows != rows or table.num_columns != cols or table.num_rows and any(
                not pa.types.is_integer(c.type) and not pa.types.is_floating(c.type) for c in table.columns):
            return None
        if any(c.null_count for c in table.columns):
            return None
        out.append(np.column_stack([c.to_numpy().astype(np.float64) for c in table.columns]))
    return out[0], out[1]


def read_ply(path: str | Path) -> PlyMesh:
    """Read a triangle PLY. Raises :class:`DataError` when it is truncated or malformed."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(path, "re-download the scan")
    fmt, n_vert, props, n_face, offset = read_header(path)
    data = read_regular(path, "re-download the scan")[offset:]
    truncated = "is truncated or malformed ({})", "re-download the scan"
    if fmt == "ascii":
        parsed = _ascii_rows(data, n_vert, len(props), n_face)
        if parsed is None:  # not one row per line: read it as one whitespace-separated token stream
            tokens = np.array(data.split(), dtype=np.float64) if data.strip() else np.zeros(0)
            n_vtok = n_vert * len(props)
            if tokens.size != n_vtok + 4 * n_face:
                raise DataError(path, truncated[0].format(
                    f"{tokens.size} numbers after the header, expected {n_vtok + 4 * n_face}"), truncated[1])
            parsed = tokens[:n_vtok].reshape(n_vert, len(props)), tokens[n_vtok:].reshape(n_face, 4)
        table, face_rows = parsed
        _check_ranges(path, table, props)
        vertex = {name: table[:, i].astype(_TYPES[t]) for i, (name, t) in enumerate(props)}
        counts, faces = face_rows[:, 0], face_rows[:, 1:].astype(np.int64)
    else:
        vdtype = np.dtype([(name, "<" + _TYPES[t]) for name, t in props])
        fdtype = np.dtype([("n", "u1"), ("i", "<i4", 3)])
        need = n_vert * vdtype.itemsize + n_face * fdtype.itemsize
        if len(data) < need:
            raise DataError(path, truncated[0].format(f"{len(data)} data bytes, expected {need}"), truncated[1])
        table = np.frombuffer(data, vdtype, count=n_vert)
        vertex = {name: table[name].copy() for name, _ in props}
        face_rows = np.frombuffer(data, fdtype, count=n_face, offset=n_vert * vdtype.itemsize)
        counts, faces = face_rows["n"], face_rows["i"].astype(np.int64)
    if not all(np.isfinite(vertex[c]).all() for c in "xyz" if c in vertex):
        raise DataError(path, "has vertex coordinates that are NaN or inf", "re-download the scan")
    if n_face and not (counts == 3).all():
        raise DataError(path, "has non-triangle faces", "triangulate the mesh")
    if n_face and (faces.min() < 0 or faces.max() >= n_vert):
        raise DataError(path, "has face indices outside the vertex range", "re-download the scan")
    return PlyMesh(vertex, faces.astype(np.int32), props, fmt)


def write_ply(path: str | Path, vertex: list[tuple[str, np.ndarray]], faces: np.ndarray | None,
              binary: bool = False) -> None:
    """Write a triangle PLY (or a point cloud, with no face element, when ``faces`` is None).

    Args:
        vertex: ``(name, (V,) array)`` in file order; each array's dtype picks the PLY type.
        faces: (F, 3) vertex indices, or None.
        binary: ``binary_little_endian`` instead of ASCII.
    """
    n = len(vertex[0][1])
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"element vertex {n}"]
    header += [f"property {_NAMES[np.dtype(a.dtype).str[1:]]} {name}" for name, a in vertex]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    faces = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    with replacing(Path(path)) as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        if binary:
            table = np.empty(n, np.dtype([(name, "<" + np.dtype(a.dtype).str[1:]) for name, a in vertex]))
            for name, a in vertex:
                table[name] = a
            fh.write(table.tobytes())
            frows = np.empty(len(faces), np.dtype([("n", "u1"), ("i", "<i4", 3)]))
            frows["n"], frows["i"] = 3, faces
            fh.write(frows.tobytes())
        else:
            cols = [_format_column(a) for _, a in vertex]
            rows = [" ".join(r) for r in zip(*cols)]
            fh.write(("\n".join(rows) + "\n").encode("ascii") if rows else b"")
            fh.write("".join(f"3 {a} {b} {c}\n" for a, b, c in faces.tolist()).encode("ascii"))


def _format_column(a: np.ndarray) -> list[str]:
    if np.issubdtype(a.dtype, np.floating):
        return [f"{x:.6f}" for x in a.tolist()]
    return [str(x) for x in a.tolist()]
