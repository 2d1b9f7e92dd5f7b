"""Ways to break a dataset copy, one function per kind of fault, for the regression corpus.

Every function edits a dataset root in place. Files are addressed by their role in the layout
(docs/conventions.md), so a case reads as "frame 2's pose of the first scan is not a matrix".
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np


# -- kinds of fault on one file ---------------------------------------------------------------
def missing(path: Path) -> None:
    path.unlink()


def empty(path: Path) -> None:
    path.write_bytes(b"")


def truncated(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


FILE_FAULTS = {"missing": missing, "empty": empty, "truncated": truncated}


def edit_json(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=1))


def edit_text(path: Path, edit) -> None:
    path.write_text(edit(path.read_text()))


# -- 3RScan ------------------------------------------------------------------------------------
def rscan_ids(root: Path) -> list[str]:
    """Scan ids in 3RScan.json order: each reference, then its rescans."""
    return [s for scene in json.loads((root / "3RScan.json").read_text())
            for s in [scene["reference"]] + [r["reference"] for r in scene.get("scans", [])]]


def rscan_file(root: Path, name: str, scan: int = 0) -> Path:
    return root / rscan_ids(root)[scan] / name


def edit_zip(path: Path, name: str, edit) -> None:
    """Rebuild a zip with member ``name`` replaced by ``edit(bytes) -> bytes``, or dropped for None
    (each member keeps its compression)."""
    with zipfile.ZipFile(path) as zf:
        members = [(i.filename, i.compress_type, zf.read(i)) for i in zf.infolist()]
    with zipfile.ZipFile(path, "w") as zf:
        for member, method, data in members:
            new = edit(data) if member == name else data
            if new is not None:
                zf.writestr(member, new, compress_type=method)


def add_zip_member(path: Path, name: str, data: bytes) -> None:
    """Append member ``name`` to a zip (a stray file, or a second member of the same name)."""
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED) as zf, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name": that is the point
        zf.writestr(name, data)


def set_zip_method(path: Path, name: str, method: int) -> None:
    """Mark member ``name`` as stored with compression ``method`` (e.g. 9, deflate64, which Python's
    zipfile cannot decompress), in its local header and its central-directory entry."""
    with zipfile.ZipFile(path) as zf:
        member, directory = zf.getinfo(name), zf.start_dir
    data = bytearray(path.read_bytes())
    data[member.header_offset + 8:member.header_offset + 10] = method.to_bytes(2, "little")
    pos = data.find(b"PK\x01\x02", directory)
    while pos >= 0:
        n = int.from_bytes(data[pos + 28:pos + 30], "little")
        if data[pos + 46:pos + 46 + n] == name.encode():
            data[pos + 10:pos + 12] = method.to_bytes(2, "little")
        pos = data.find(b"PK\x01\x02", pos + 46)
    path.write_bytes(bytes(data))


def encrypt_zip(path: Path) -> None:
    """Mark every member of a zip as encrypted (general purpose flag bit 0, in its local header and
    its central-directory entry), as a password-protected archive is: zipfile then refuses to read it."""
    data = bytearray(path.read_bytes())
    for signature, flags in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        pos = data.find(signature)
        while pos >= 0:
            data[pos + flags] |= 1
            pos = data.find(signature, pos + 4)
    path.write_bytes(bytes(data))


def bomb(data: bytes, size: int = 16 << 20) -> bytes:
    """A JPEG with its header intact and ``size`` bytes of zeros before its end marker: a member that
    inflates far beyond what its header's width × height × channels can hold."""
    return data[:-2] + bytes(size) + b"\xff\xd9"


def unzip_sequence(root: Path, scan: int = 0) -> Path:
    """Replace a scan's sequence.zip by the unzipped sequence/ folder; returns the folder."""
    zipped = rscan_file(root, "sequence.zip", scan)
    with zipfile.ZipFile(zipped) as zf:
        zf.extractall(zipped.parent / "sequence")
    zipped.unlink()
    return zipped.parent / "sequence"


def fifo(path: Path) -> None:
    """Put a FIFO (a named pipe nobody writes to: reading it blocks forever) in place of ``path``."""
    path.unlink()
    os.mkfifo(path)


def edit_frame(root: Path, frame: int, kind: str, edit, scan: int = 0) -> None:
    """Edit frame ``frame``'s ``color.jpg`` / ``depth.pgm`` / ``pose.txt`` inside a scan's sequence.zip."""
    edit_zip(rscan_file(root, "sequence.zip", scan), f"frame-{frame:06d}.{kind}", edit)


def rename_rscan_scan(root: Path, scan: int, new_id: str, move_folder: bool = True) -> None:
    """Give a scan another id in 3RScan.json, objects.json and relationships.json (and its folder)."""
    old = rscan_ids(root)[scan]
    for name in ("3RScan.json", "objects.json", "relationships.json"):
        edit_text(root / name, lambda text: text.replace(old, new_id))
    if move_folder:
        target = root / new_id
        target.parent.mkdir(parents=True, exist_ok=True)
        (root / old).rename(target)


def set_object_id(root: Path, scan: int, old: int, new: int) -> None:
    """Rewrite one instance id in the labels PLY (ASCII v2: objectId is the 7th vertex column)."""
    path = rscan_file(root, "labels.instances.annotated.v2.ply", scan)
    lines = path.read_text().splitlines()
    start = lines.index("end_header") + 1
    count = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
    for i in range(start, start + count):
        cols = lines[i].split()
        if int(cols[6]) == old:
            cols[6] = str(new)
            lines[i] = " ".join(cols)
    path.write_text("\n".join(lines) + "\n")


def set_vertex_x(root: Path, scan: int, value: str) -> None:
    """Overwrite the x coordinate of the labels PLY's first vertex (ASCII v2)."""
    path = rscan_file(root, "labels.instances.annotated.v2.ply", scan)
    lines = path.read_text().splitlines()
    first = lines.index("end_header") + 1
    lines[first] = " ".join([value] + lines[first].split()[1:])
    path.write_text("\n".join(lines) + "\n")


def first_object_id(root: Path, scan: int = 0) -> int:
    entry = next(s for s in json.loads((root / "objects.json").read_text())["scans"]
                 if s["scan"] == rscan_ids(root)[scan])
    return int(entry["objects"][0]["id"])


def set_rescan_field(root: Path, key: str, value) -> None:
    """Set ``key`` of the first rescan entry in 3RScan.json."""
    edit_json(root / "3RScan.json", lambda data: data[0]["scans"][0].__setitem__(key, value))


def nan_matrix() -> list:
    m = np.eye(4).T.reshape(-1).tolist()
    m[12] = float("nan")
    return m


# -- ScanNet -----------------------------------------------------------------------------------
def scannet_ids(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "scans").iterdir())


def scannet_file(root: Path, suffix: str, scan: int = 0) -> Path:
    scan_id = scannet_ids(root)[scan]
    return root / "scans" / scan_id / f"{scan_id}{suffix}"


def edit_sens_frame(root: Path, frame: int, what: str, edit, scan: int = 0) -> None:
    """Replace frame ``frame``'s colour or depth payload in a .sens file (same length, so the index holds)."""
    from sgprep.io.sens import SensFile

    path = scannet_file(root, ".sens", scan)
    with SensFile(path) as sens:
        c_off, c_len, d_off, d_len = (int(v) for v in sens._offsets[frame])  # noqa: SLF001 - test surgery
    offset, length = (c_off, c_len) if what == "color" else (d_off, d_len)
    data = bytearray(path.read_bytes())
    data[offset:offset + length] = edit(bytes(data[offset:offset + length]))[:length].ljust(length, b"\0")
    path.write_bytes(bytes(data))


# -- the output folder (--out) ------------------------------------------------------------------
def victim(out: Path) -> Path:
    """A file beside ``out`` that no sgprep run may read, write or remove."""
    path = out.parent / "VICTIM"
    path.write_text("not sgprep's\n")
    return path


def manifest_entry(out: Path, shard_path: str) -> None:
    """Add a manifest entry, for a scan the dataset does not have, whose shard path is ``shard_path``."""
    manifest = json.loads((out / "manifest.json").read_text())
    section = next(iter(manifest["datasets"].values()))["project"]
    section["scans"]["not-a-scan"] = {"shards": {"patches": {"path": shard_path, "rows": 1, "bytes": 9,
                                                             "sha256": "0" * 64}},
                                      "report": {"error": None, "skipped": {}}, "inputs": None}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))


def symlink_out(out: Path, name: str) -> None:
    """A symbolic link at ``OUT/name`` pointing at :func:`victim`."""
    link = out / name
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(victim(out))


def shard(out: Path, table: str, scan: int = 0) -> Path:
    """The file of the ``scan``-th scan's shard of ``table`` that the manifest lists."""
    manifest = json.loads((out / "manifest.json").read_text())
    for section in manifest["datasets"].values():
        for stage in section.values():
            entries = [e for _, e in sorted(stage.get("scans", {}).items())] if isinstance(stage, dict) else []
            if entries and table in entries[scan]["shards"]:
                return out / entries[scan]["shards"][table]["path"]
    raise KeyError(table)


def linked_folder(out: Path, name: str) -> None:
    """``OUT/name`` a symbolic link to a folder beside ``out`` holding files named like sgprep's."""
    target = out.parent / "VICTIM-FOLDER"
    target.mkdir()
    for stray in ("part-x.parquet", "packed-train-00000.parquet", ".part-x.parquet.tmp"):
        (target / stray).write_text("not sgprep's\n")
    (out / name).parent.mkdir(parents=True, exist_ok=True)
    (out / name).symlink_to(target, target_is_directory=True)


def set_sens_header(root: Path, field: str, value, scan: int = 0) -> None:
    """Overwrite ``num_frames`` or ``depth_shift`` in a scan's .sens header (after the sensor name
    and the four 4×4 float32 matrices: int32 ×2, uint32 ×4, float32 depth_shift, uint64 num_frames)."""
    path = scannet_file(root, ".sens", scan)
    data = bytearray(path.read_bytes())
    start = 12 + int.from_bytes(data[4:12], "little") + 256 + 24  # → depth_shift
    if field == "depth_shift":
        data[start:start + 4] = struct.pack("<f", value)
    else:
        data[start + 4:start + 12] = struct.pack("<Q", value)
    path.write_bytes(bytes(data))


def empty_mesh(path: Path) -> None:
    """Keep a PLY's header with 0 vertices and 0 faces, and no body: valid, and empty."""
    head = path.read_bytes().split(b"end_header", 1)[0].decode("ascii")
    lines = [" ".join(line.split()[:2] + ["0"]) if line.startswith("element ") else line for line in head.splitlines()]
    path.write_text("\n".join(lines) + "\nend_header\n")


def list_rescan_twice(root: Path) -> None:
    """List the first rescan under a second reference too: a copy of its reference's folder and
    objects, as a new validation scene."""
    ids = rscan_ids(root)
    twin = "twin-" + ids[0]
    shutil.copytree(root / ids[0], root / twin)
    edit_json(root / "objects.json", lambda d: d["scans"].append({**d["scans"][0], "scan": twin}))
    edit_json(root / "3RScan.json", lambda d: d.append({**d[0], "reference": twin, "type": "validation"}))


def manifest_edit(out: Path, edit) -> None:
    """Apply ``edit(manifest)`` to OUT/manifest.json."""
    edit_json(out / "manifest.json", edit)


def manifest_rows(out: Path, table: str, delta: int = 1) -> None:
    """The first scan's ``table`` shard entry records ``delta`` rows more than its file holds."""
    def edit(manifest: dict) -> None:
        for section in manifest["datasets"].values():
            for stage in section.values():
                entries = [e for _, e in sorted(stage.get("scans", {}).items())] if isinstance(stage, dict) else []
                if entries and table in entries[0]["shards"]:
                    entries[0]["shards"][table]["rows"] += delta
                    return
        raise KeyError(table)

    manifest_edit(out, edit)


# -- ScanNet++ ---------------------------------------------------------------------------------
def spp_scene(root: Path, extracted: bool) -> Path:
    """The sample's scene with extracted frames and a DEFLATE depth.bin (``extracted``), or the one with
    rgb.mkv and LZ4 depth records."""
    return next(p for p in sorted((root / "data").iterdir()) if (p / "iphone" / "rgb").is_dir() == extracted)


def spp_file(root: Path, name: str) -> Path:
    """A file of the ScanNet++ sample by its release path: ``metadata/`` and ``splits/`` under the root,
    a scene's file under the scene that has it (``iphone/rgb.mkv``: the video's; else the extracted one's)."""
    if name.split("/")[0] in ("metadata", "splits"):
        return root / name
    return spp_scene(root, extracted=name != "iphone/rgb.mkv") / name


def cut_depth_bin(path: Path, frame: int) -> None:
    """Truncate a depth.bin halfway into frame ``frame``: the frames before it stay whole."""
    import zlib

    from sgprep.io.iphone import DEPTH_HEIGHT, DEPTH_WIDTH, DepthBin

    data, depth = path.read_bytes(), DepthBin(path)
    if depth.encoding == 2:
        offset, size = depth.records[frame]
        path.write_bytes(data[: offset + size // 2])
        return
    target, lo, hi = int((frame + 0.5) * 4 * DEPTH_WIDTH * DEPTH_HEIGHT), 0, len(data)
    while lo < hi:  # the shortest prefix that inflates past half of the frame
        mid = (lo + hi) // 2
        if len(zlib.decompressobj(wbits=-15).decompress(data[:mid])) >= target:
            hi = mid
        else:
            lo = mid + 1
    path.write_bytes(data[:lo])


def reencode_depth_bin(path: Path) -> None:
    """Rewrite a depth.bin holding the same frames in its other encoding."""
    from sgprep.io.iphone import DepthBin, write_depth_bin

    depth = DepthBin(path)
    frames = [depth.frame(i) for i in range(depth.count())]
    write_depth_bin(path, frames, 3 - depth.encoding)


def spp_json_poses(scene: Path, frame: int | None = None, scale: float = 1.0) -> None:
    """Drop the scene's colmap/ (the JSON becomes the pose source), and scale frame ``frame``'s
    ``aligned_pose`` rotation by ``scale`` (1.0: still rigid)."""
    shutil.rmtree(scene / "iphone" / "colmap")
    if frame is not None:
        def edit(d):
            pose = np.array(d[f"frame_{frame:06d}"]["aligned_pose"])
            pose[:3, :3] *= scale
            d[f"frame_{frame:06d}"]["aligned_pose"] = pose.tolist()
        edit_json(scene / "iphone" / "pose_intrinsic_imu.json", edit)


def spp_group_segment(scene: Path, beyond: int) -> None:
    """Add segment ``V + beyond`` (V = the mesh's vertex count) to the first segGroup."""
    from sgprep.io.ply import read_header

    vertices = read_header(scene / "scans" / "mesh_aligned_0.05.ply")[1]
    edit_json(scene / "scans" / "segments_anno.json", lambda d: d["segGroups"][0]["segments"].append(vertices + beyond))


def extract_video(scene: Path) -> None:
    """Replace rgb.mkv by its frames extracted into rgb/frame_%06d.jpg, as the toolbox's ffmpeg call does."""
    from sgprep.io.images import encode_jpeg
    from sgprep.io.iphone import Video

    video = Video(scene / "iphone" / "rgb.mkv")
    (scene / "iphone" / "rgb").mkdir()
    for i in range(video.count()):
        (scene / "iphone" / "rgb" / f"frame_{i:06d}.jpg").write_bytes(encode_jpeg(video.frame(i)))
    video.close()
    (scene / "iphone" / "rgb.mkv").unlink()


def colmap_image(scene: Path, frame: int) -> None:
    """Register frame ``frame`` in colmap/images.txt, posed as the JSON's ``aligned_pose`` says."""
    from sgprep.io.colmap import matrix_quaternion

    listing = json.loads((scene / "iphone" / "pose_intrinsic_imu.json").read_text())
    entry = listing.get(f"frame_{frame:06d}", next(iter(listing.values())))
    w2c = np.linalg.inv(np.array(entry["aligned_pose"]))
    values = " ".join(f"{v:.9f}" for v in (*matrix_quaternion(w2c[:3, :3]), *w2c[:3, 3]))
    with open(scene / "iphone" / "colmap" / "images.txt", "a") as fh:
        fh.write(f"900 {values} 1 frame_{frame:06d}.jpg\n\n")


# -- ScanNet++'s DSLR ------------------------------------------------------------------------------
def dslr_file(root: Path, name: str) -> Path:
    """``name`` under the first scene's ``dslr/``; ``still`` is its first registered image."""
    dslr = sorted((root / "data").iterdir())[0] / "dslr"
    return sorted((dslr / "resized_images").iterdir())[0] if name == "still" else dslr / name


def dslr_camera(root: Path, model: str, params: str) -> None:
    """Make the first scene's DSLR camera a ``model`` camera of ``params`` (its size kept)."""
    path = dslr_file(root, "colmap/cameras.txt")
    lines = path.read_text().splitlines()
    cam, _, width, height, *_ = lines[-1].split()
    path.write_text("\n".join(lines[:-1] + [f"{cam} {model} {width} {height} {params}"]) + "\n")


def dslr_rename(root: Path, rename, files: bool = True) -> None:
    """Rename the first scene's stills ``rename(k, name)`` (k: 0, 1, … in name order; None keeps the
    name) in images.txt, and in resized_images/ with ``files``."""
    stills = sorted((dslr_file(root, "still").parent).iterdir())
    for k, still in enumerate(stills):
        name = rename(k, still.name)
        if name is None:
            continue
        edit_text(dslr_file(root, "colmap/images.txt"), lambda t: t.replace(f" {still.name}\n", f" {name}\n"))
        if files:
            still.rename(still.with_name(Path(name).name))


def dslr_quaternion(root: Path, value: str) -> None:
    """Set the first registered still's quaternion in images.txt to ``value`` (4 numbers)."""
    path = dslr_file(root, "colmap/images.txt")
    lines = path.read_text().splitlines()
    n = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    parts = lines[n].split()
    lines[n] = " ".join([parts[0], *value.split(), *parts[5:]])
    path.write_text("\n".join(lines) + "\n")
