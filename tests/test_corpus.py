"""The regression corpus of bad input (docs/reliability.md): every case breaks a copy of a small
generated dataset in one way, runs the real ``sgprep`` CLI in subprocesses, and asserts

* the exit code of ``check``, ``project`` and ``graphs`` (0 ok, 1 data faults, 2 run-level);
* that the file at fault is named (in ``check --json`` findings, the scan's error, or stderr);
* that no output shows a Python traceback;
* the manifest's skip reasons (frame-level faults) and failed scans (scan-level faults);
* that nothing was written outside ``--out`` (and nothing in the dataset was touched).

Cases are built from a rule per kind of fault (a file missing, empty or truncated; a frame
file unreadable; an id out of range; a matrix holding NaN …), applied across both layouts.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pyarrow.parquet as pq
import pytest

import faults as F
from sgprep.datasets.frames import (INVALID_POSE, MISSING_COLOUR, MISSING_POSE, NO_DEPTH_QA, UNREADABLE_COLOUR,
                                    UNREADABLE_POSE)
from sgprep.sample import write_rscan, write_scannet

SAMPLES = {"3rscan": dict(rooms=1, rescans=1, frames=6, seed=3, detail=2.0),
           "scannet": dict(rooms=1, rescans=1, frames=6, seed=3, detail=2.0)}


@dataclass
class Case:
    """One corruption and what each command must do with it.

    ``check``/``project``/``graphs``: expected exit codes (None: command not run). ``names``: a
    substring of the path (or flag) that the failing command must name. ``skipped``: reason →
    frames skipped over all scans. ``failed``: scans reported with an error by ``project``.
    """

    id: str
    dataset: str
    corrupt: Callable[[Path], object]
    check: int | None = 1
    project: int | None = 0
    graphs: int | None = None
    names: str = ""
    skipped: dict = field(default_factory=dict)
    failed: int = 0
    args: tuple = ()
    layout: str = ""  # "export": a ScanNet scan with only SensReader folders, no .sens
    change: dict = field(default_factory=dict)  # object id → its expected change class
    ignored: list | int = field(default_factory=list)  # root folders the manifest says were not read (or how many)


def _frame(kind, edit, frame=2, scan=0):
    return lambda root: F.edit_frame(root, frame, kind, edit, scan)


# nine levels of nine aliases: 9^9 values once merged over the bundled config (it used to hang there)
ALIAS_BOMB = "a: &a {" + ", ".join(f"k{j}: lol" for j in range(9)) + "}\n" + "".join(
    f"{n}: &{n} {{{', '.join(f'k{j}: *{p}' for j in range(9))}}}\n" for p, n in zip("abcdefgh", "bcdefghi")) \
    + "sample: *i\n"
NOT_A_MATRIX = lambda data: b"1 2 3\nthis is not a pose\n"  # noqa: E731
GARBAGE = lambda data: b"\x00garbage" * 64  # noqa: E731

RSCAN = [
    # scan ids become paths: never outside --root or --out
    # (graphs builds its vocabulary from every training scan: one it cannot read stops it, exit 2)
    Case("id-traversal-out", "3rscan", lambda r: F.rename_rscan_scan(r, 1, "x/../../../../evil", move_folder=False),
         project=1, graphs=2, failed=1, names="3RScan.json", ignored=1),  # (its old folder is now unlisted)
    Case("id-traversal-root", "3rscan", lambda r: F.rename_rscan_scan(r, 1, "../outside"), project=1, graphs=2,
         failed=1, names="3RScan.json"),
    # frame-level faults: that frame is skipped under its reason, every other frame is processed
    Case("pose-not-matrix-frame2", "3rscan", _frame("pose.txt", NOT_A_MATRIX), skipped={UNREADABLE_POSE: 1},
         names="frame-000002.pose.txt"),
    Case("pose-not-matrix-frame0", "3rscan", _frame("pose.txt", NOT_A_MATRIX, frame=0), skipped={UNREADABLE_POSE: 1},
         names="frame-000000.pose.txt"),
    Case("pose-missing", "3rscan", _frame("pose.txt", lambda d: None, frame=4), skipped={MISSING_POSE: 1},
         names="frame-000004.pose.txt"),
    Case("pose-nan", "3rscan", _frame("pose.txt", lambda d: b"nan " * 16), check=0, skipped={INVALID_POSE: 1},
         names="sequence.zip"),
    Case("colour-missing", "3rscan", _frame("color.jpg", lambda d: None, frame=3), skipped={MISSING_COLOUR: 1},
         names="frame-000003.color.jpg"),
    Case("colour-undecodable", "3rscan", _frame("color.jpg", GARBAGE), skipped={UNREADABLE_COLOUR: 1},
         names="frame-000002.color.jpg"),
    Case("colour-truncated", "3rscan", _frame("color.jpg", lambda d: d[: len(d) // 2]),
         skipped={UNREADABLE_COLOUR: 1}, names="frame-000002.color.jpg"),
    Case("colour-empty", "3rscan", _frame("color.jpg", lambda d: b""), skipped={UNREADABLE_COLOUR: 1},
         names="frame-000002.color.jpg"),
    Case("depth-empty", "3rscan", _frame("depth.pgm", lambda d: b""), skipped={NO_DEPTH_QA: 1},
         names="frame-000002.depth.pgm"),
    Case("depth-missing", "3rscan", _frame("depth.pgm", lambda d: None), skipped={NO_DEPTH_QA: 1},
         names="frame-000002.depth.pgm"),
    Case("colour-wrong-size", "3rscan", _frame("color.jpg", lambda d: _jpeg(480, 270)), skipped={UNREADABLE_COLOUR: 1},
         names="frame-000002.color.jpg"),
    Case("ply-vertex-nan", "3rscan", lambda r: F.set_vertex_x(r, 0, "nan"), project=1, graphs=1, failed=1,
         names="labels.instances.annotated.v2.ply"),
    Case("semseg-wrong-shape", "3rscan", lambda r: F.rscan_file(r, "semseg.v2.json").write_text("[]"), graphs=1,
         names="semseg.v2.json"),
    Case("depth-wrong-size", "3rscan", _frame("depth.pgm", lambda d: d.replace(b"224 172", b"112 172", 1)),
         skipped={NO_DEPTH_QA: 1}, names="frame-000002.depth.pgm"),
    # scan-level faults: the scan is reported with a one-line reason, the other scans go on
    Case("object-id-over-65535", "3rscan", lambda r: F.set_object_id(r, 0, F.first_object_id(r), 70000),
         project=1, graphs=1, failed=1, names="labels.instances.annotated.v2.ply"),
    Case("transform-nan", "3rscan", lambda r: F.set_rescan_field(r, "transform", F.nan_matrix()),
         project=1, graphs=2, failed=1, names="3RScan.json"),
    Case("rigid-transform-nan", "3rscan", lambda r: F.edit_json(
        r / "3RScan.json", lambda d: d[0]["scans"][0]["rigid"][0].__setitem__("transform", F.nan_matrix())),
        project=1, graphs=2, failed=1, names="3RScan.json"),
    Case("info-zero-width", "3rscan", lambda r: F.edit_zip(
        F.rscan_file(r, "sequence.zip"), "_info.txt", lambda d: d.replace(b"m_colorWidth = 960", b"m_colorWidth = 0")),
        project=1, failed=1, names="_info.txt"),
    Case("zip-and-folder-differ", "3rscan", lambda r: _unzip_beside(r, drop="frame-000001.color.jpg"),
         project=1, failed=1, names="sequence"),
    Case("object-not-in-mesh", "3rscan", lambda r: F.edit_json(r / "objects.json", lambda d: d["scans"][0][
        "objects"].append({**d["scans"][0]["objects"][0], "id": "4000", "ply_color": "#010203"})),
        check=0, names="objects.json", change={4000: "absent"}),
    # a rescan without objects.json entries: project needs only its reference's, graphs needs its own
    Case("objects-json-lacks-a-scan", "3rscan", lambda r: F.edit_json(r / "objects.json", lambda d: d["scans"].pop(1)),
         graphs=2, names="objects.json"),
    # run-level faults: one line naming the flag or path, exit 2
    Case("resolution-zero", "3rscan", lambda r: None, check=None, project=2, names="--resolution",
         args=("--resolution", "0x0")),
    Case("jobs-zero", "3rscan", lambda r: None, check=None, project=2, names="--jobs", args=("--jobs", "0")),
    Case("jobs-negative", "3rscan", lambda r: None, check=None, project=2, names="--jobs", args=("--jobs", "-3")),
    # a config document is bounded: a few hundred bytes of nested aliases would expand to 9^9 values
    Case("config-alias-bomb", "3rscan", lambda r: (r / "bomb.yaml").write_text(ALIAS_BOMB), check=None, project=2,
         names="bomb.yaml", args=("--config", "root/bomb.yaml")),
    Case("config-nested-too-deep", "3rscan", lambda r: (r / "deep.yaml").write_text("project: " + "[" * 100_000),
         check=None, project=2, names="deep.yaml", args=("--config", "root/deep.yaml")),
    Case("set-unknown-field", "3rscan", lambda r: None, check=None, project=2, names="--set project.top_kk",
         args=("--set", "project.top_kk=5")),
    Case("set-bad-value", "3rscan", lambda r: None, check=None, project=2, names="--set project.top_k",
         args=("--set", "project.top_k=-1")),
    Case("set-not-key-value", "3rscan", lambda r: None, check=None, project=2, names="--set top_k",
         args=("--set", "top_k")),
    Case("executor-unknown", "3rscan", lambda r: None, check=None, project=2, names="--executor",
         args=("--executor", "spark")),
    Case("out-is-a-file", "3rscan", lambda r: None, check=None, project=2, graphs=2, names="out",
         args=("--out-file",)),
]

SCANNET = [
    Case("misnamed-scene-folder", "scannet", lambda r: (r / "scans" / F.scannet_ids(r)[1]).rename(
        r / "scans" / "scene0000_1"), names="scene0000_1", ignored=["scans/scene0000_1"]),
    Case("unlisted-scan-folder", "3rscan", lambda r: (r / "not-a-listed-scan").mkdir(), names="not-a-listed-scan",
         ignored=["not-a-listed-scan"]),
    Case("invalid-pose", "scannet", lambda r: _sens_pose(r, 2, float("-inf")), check=0, skipped={INVALID_POSE: 1},
         names=".sens"),
    Case("aggregation-id-over-65535", "scannet", lambda r: F.edit_json(
        F.scannet_file(r, ".aggregation.json"), lambda d: d["segGroups"][0].update(id=70000, objectId=70000)),
        project=1, graphs=1, failed=1, names=".aggregation.json"),
    Case("sens-colour-corrupt", "scannet", lambda r: F.edit_sens_frame(r, 3, "color", GARBAGE),
         skipped={UNREADABLE_COLOUR: 1}, names=".sens"),
    Case("sens-colour-truncated", "scannet", lambda r: F.edit_sens_frame(r, 3, "color", lambda d: d[:len(d) // 2]),
         skipped={UNREADABLE_COLOUR: 1}, names=".sens"),
    Case("sens-depth-corrupt", "scannet", lambda r: F.edit_sens_frame(r, 3, "depth", GARBAGE),
         skipped={NO_DEPTH_QA: 1}, names=".sens"),
    Case("export-pose-missing", "scannet", lambda r: F.missing(_export(r) / "pose" / "2.txt"),
         skipped={MISSING_POSE: 1}, names="2.txt", layout="export"),
    Case("export-pose-not-matrix", "scannet", lambda r: (_export(r) / "pose" / "2.txt").write_text("nope"),
         skipped={UNREADABLE_POSE: 1}, names="2.txt", layout="export"),
    Case("export-colour-truncated", "scannet", lambda r: F.truncated(_export(r) / "color" / "3.jpg"),
         skipped={UNREADABLE_COLOUR: 1}, names="3.jpg", layout="export"),
    Case("export-depth-empty", "scannet", lambda r: F.empty(_export(r) / "depth" / "3.png"),
         skipped={NO_DEPTH_QA: 1}, names="3.png", layout="export"),
]


def _jpeg(width: int, height: int) -> bytes:
    import numpy as np

    from sgprep.io.images import encode_jpeg

    return encode_jpeg(np.full((height, width, 3), 128, np.uint8))


def _unzip_beside(root: Path, drop: str) -> None:
    """Unzip a scan's sequence.zip into sequence/ beside it, one frame file short."""
    import zipfile

    zipped = F.rscan_file(root, "sequence.zip")
    with zipfile.ZipFile(zipped) as zf:
        zf.extractall(zipped.parent / "sequence", [n for n in zf.namelist() if n != drop])


def _sens_pose(root: Path, frame: int, value: float) -> None:
    """Overwrite frame ``frame``'s pose in the .sens with ``value`` everywhere (real ScanNet has -inf poses)."""
    import struct

    from sgprep.io.sens import SensFile

    path = F.scannet_file(root, ".sens")
    with SensFile(path) as sens:
        colour_offset = int(sens._offsets[frame][0])  # noqa: SLF001 - test surgery
    data = bytearray(path.read_bytes())
    start = colour_offset - 96  # frame header: 16 float32 pose, 2 uint64 timestamps, 2 uint64 sizes
    data[start:start + 64] = struct.pack("<16f", *[value] * 16)
    path.write_bytes(bytes(data))


def _export(root: Path, scan: int = 0) -> Path:
    return F.scannet_file(root, ".sens", scan).parent


# Every file of both layouts, missing, empty or truncated: check names it; project and graphs fail
# the scans whose own file it is when they read it (exit 1), the whole run when it is a dataset-level
# file (exit 2: a broken root), and go on where they do not read it (exit 0).
#   file: (check exit, project exit, graphs exit, scans failed by project); a scan's own files are
#   those of its first scan, the others sit at the dataset root
RSCAN_FILES = {
    "labels.instances.annotated.v2.ply": (1, 1, 1, 1),
    "sequence.zip": (1, 1, 0, 1),
    "semseg.v2.json": (1, 0, 1, 0),
    "mesh.refined.0.010000.segs.v2.json": (1, 0, 0, 0),
    "mesh.refined.v2.obj": (1, 0, 0, 0),
    "mesh.refined.mtl": (1, 0, 0, 0),
    "mesh.refined_0.png": (1, 0, 0, 0),
    "3RScan.json": (1, 2, 2, 0),
    "objects.json": (1, 2, 2, 0),
    "relationships.json": (1, 2, 2, 0),
    "relationships.txt": (1, 2, 2, 0),
}
SCANNET_FILES = {
    ".sens": (1, 1, 0, 1),
    ".txt": (1, 0, 1, 0),
    "_vh_clean_2.ply": (1, 1, 1, 1),
    "_vh_clean_2.labels.ply": (1, 1, 1, 1),
    "_vh_clean_2.0.010000.segs.json": (1, 1, 1, 1),
    ".aggregation.json": (1, 1, 1, 1),
    "scannetv2-labels.combined.tsv": (1, 2, 2, 0),
}
ROOT_FILES = {"3RScan.json", "objects.json", "relationships.json", "relationships.txt", "scannetv2-labels.combined.tsv"}


def _locate(dataset: str, name: str, root: Path) -> Path:
    if name in ROOT_FILES:
        return root / name
    return F.rscan_file(root, name) if dataset == "3rscan" else F.scannet_file(root, name)


#: Where a kind of fault on a file is not detectable as such: half of relationships.txt is still a
#: valid predicate list that every relationship agrees with; check warns that it is not 3DSSG's.
OVERRIDES = {("relationships.txt", "truncated"): (0, 0, 0, 0)}


def _file_cases(dataset: str, files: dict) -> list[Case]:
    cases = []
    for name, expected in files.items():
        for kind, fault in F.FILE_FAULTS.items():
            check, project, graphs, failed = OVERRIDES.get((name, kind), expected)
            corrupt = lambda r, name=name, fault=fault: fault(_locate(dataset, name, r))  # noqa: E731
            cases.append(Case(f"{name}-{kind}", dataset, corrupt, check=check, project=project, graphs=graphs,
                              failed=failed, names=name))
    return cases


CASES = RSCAN + SCANNET + _file_cases("3rscan", RSCAN_FILES) + _file_cases("scannet", SCANNET_FILES)


# -- running a case --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("corpus-samples")
    write_rscan(base / "3rscan", **SAMPLES["3rscan"])
    write_scannet(base / "scannet", **SAMPLES["scannet"])
    write_scannet(base / "scannet-export", **SAMPLES["scannet"], export=True)
    for sens in (base / "scannet-export").rglob("*.sens"):
        sens.unlink()
    return base


def _tree(top: Path, skip: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(top)): (p.stat().st_size, p.stat().st_mtime_ns) for p in top.rglob("*")
            if p.is_file() and skip not in p.parents}


def _sgprep(*args, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "400", "NO_COLOR": "1"}
    return subprocess.run([sys.executable, "-m", "sgprep", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=300)


def _no_traceback(result: subprocess.CompletedProcess) -> None:
    text = result.stdout + result.stderr
    assert "Traceback" not in text and "internal error" not in text, text[-3000:]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, samples: Path, tmp_path: Path):
    work = tmp_path / "a" / "b" / "c" / "d"  # deep: an id climbing out of --root or --out stays under tmp_path
    root = Path(shutil.copytree(samples / (case.dataset + ("-export" if case.layout else "")), work / "root"))
    case.corrupt(root)
    out = work / "out"
    args = [a for a in case.args if a != "--out-file"]
    if "--out-file" in case.args:
        out.write_text("not a folder")
    before = _tree(tmp_path, out)
    common = ["--dataset", case.dataset, "--root", root]
    if case.check is not None:
        result = _sgprep("check", *common, "--json", cwd=work)
        _no_traceback(result)
        assert result.returncode == case.check, result.stdout[-3000:] + result.stderr[-2000:]
        if case.names:  # an error names the file (exit 1), or a warning does (exit 0)
            severity = "error" if case.check == 1 else "warning"
            found = [f for f in json.loads(result.stdout)["findings"] if f["severity"] == severity]
            assert any(case.names in f["path"] + f["problem"] for f in found), found
    for stage, expected in (("project", case.project), ("graphs", case.graphs)):
        if expected is None:
            continue
        result = _sgprep(stage, *common, "--out", out, *(args if stage == "project" else ()), cwd=work)
        _no_traceback(result)
        assert result.returncode == expected, result.stdout[-2000:] + result.stderr[-3000:]
        if expected == 2:
            assert case.names in result.stderr, result.stderr
            continue
        manifest = json.loads((out / "manifest.json").read_text())
        section = manifest["datasets"][case.dataset]["project" if stage == "project" else "graphs"]
        errors = [s["report"]["error"] for s in section["scans"].values() if s["report"]["error"]]
        if stage == "project":
            assert len(errors) == case.failed, errors
            skipped: dict[str, int] = {}
            for entry in section["scans"].values():
                for reason, frames in entry["report"]["skipped"].items():
                    skipped[reason] = skipped.get(reason, 0) + len(frames)
            assert skipped == case.skipped
        assert all(case.names in e for e in errors), errors
        assert (expected == 1) == bool(errors)
        ignored = section.get("ignored", [])
        assert len(ignored) == case.ignored if isinstance(case.ignored, int) else ignored == case.ignored
        if expected == 0 and isinstance(case.ignored, list) and case.ignored:
            assert case.ignored[0] in result.stderr  # and the run says so
        if case.change and stage == "project":
            rows = pq.read_table(out / case.dataset / "correspondences").to_pylist()
            assert {r["object_id"]: r["change"] for r in rows}.items() >= case.change.items()
    assert _tree(tmp_path, out) == before, "files written or changed outside --out"
