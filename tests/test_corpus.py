"""The regression corpus of bad input (docs/reliability.md): every case breaks a copy of a small
generated dataset in one way, runs the real ``sgprep`` CLI in its own processes, and asserts

* the exit code of ``check``, ``project`` and ``graphs`` (0 ok, 1 data faults, 2 run-level);
* that the file at fault is named (in ``check --json`` findings, the scan's error, or stderr);
* that no output shows a Python traceback;
* the manifest's skip reasons (frame-level faults) and failed scans (scan-level faults);
* that nothing was written outside ``--out`` (and nothing in the dataset was touched).

Each command is a new process forked from a server that imported sgprep once (tests/forkserver.py):
the same entry point as ``python -m sgprep``, without a second of imports per command.

Cases are built from a rule per kind of fault (a file missing, empty or truncated; a frame
file unreadable; an id out of range; a matrix holding NaN …), applied across both layouts.
"""

from __future__ import annotations

import importlib.util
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
from forkserver import ForkServer
from sgprep.datasets.frames import (INVALID_POSE, MISSING_COLOUR, MISSING_POSE, NO_DEPTH_QA, UNREADABLE_COLOUR,
                                    UNREADABLE_POSE)
from sgprep.datasets.scannet import EXPORT_DIRS
from sgprep.sample import write_rscan, write_scannet, write_scannetpp

SAMPLES = {"3rscan": dict(rooms=1, rescans=1, frames=6, seed=3, detail=2.0),
           "scannet": dict(rooms=1, rescans=1, frames=6, seed=3, detail=2.0),
           "scannetpp": dict(rooms=2, frames=4, seed=3, detail=2.0)}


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
    setup: tuple = ()  # stages run first on the intact dataset, before ``out_fault`` breaks their OUT
    out_fault: Callable[[Path, Path], object] | None = None  # (out, root): breaks OUT
    report: int | None = None  # exit code of `sgprep report OUT` (run before the stages)
    pack: int | None = None  # exit code of `sgprep pack OUT` (run after report, before the stages)
    unprivileged: bool = False  # run the commands without the capability that lets root read any file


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
    # a JPEG body that is not the blocks its header declares: project labels from the header (no
    # pixel is needed), every decode (check, features, pictures) refuses it
    Case("colour-body-corrupt", "3rscan", _frame("color.jpg", lambda d: d[:len(d) // 2] + bytes(64) + d[len(d) // 2 + 64:]),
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
    # bounded reads: a frame file is read only when it is a regular file no larger than its header
    # allows, and a member the zip library cannot decompress is unreadable: each costs its frame
    Case("zip-bomb-colour", "3rscan", _frame("color.jpg", F.bomb), skipped={UNREADABLE_COLOUR: 1},
         names="frame-000002.color.jpg"),
    Case("zip-deflate64-colour", "3rscan", lambda r: F.set_zip_method(F.rscan_file(r, "sequence.zip"),
         "frame-000002.color.jpg", 9), skipped={UNREADABLE_COLOUR: 1}, names="frame-000002.color.jpg"),
    # one encrypted sequence.zip fails its scan only: nothing reads a scan outside the scan's error handling
    Case("zip-encrypted", "3rscan", lambda r: F.encrypt_zip(F.rscan_file(r, "sequence.zip")), project=1, failed=1,
         names="sequence.zip"),
    Case("fifo-colour", "3rscan", lambda r: F.fifo(F.unzip_sequence(r) / "frame-000002.color.jpg"),
         skipped={UNREADABLE_COLOUR: 1}, names="frame-000002.color.jpg"),
    # frame counts come from the scan's metadata: a file of a frame beyond it is one finding, read by no stage
    Case("stray-frame-far-beyond-count", "3rscan", lambda r: F.add_zip_member(
        F.rscan_file(r, "sequence.zip"), "frame-999999.pose.txt", b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1"),
        names="frame-999999"),
    # scan-level faults: the scan is reported with a one-line reason, the other scans go on
    Case("scan-folder-unreadable", "3rscan", lambda r: (r / F.rscan_ids(r)[1]).chmod(0), project=1, failed=1,
         names="cannot be read (Permission denied)", unprivileged=True),
    # an OS refusal on one of a scan's files is that scan's fault wherever it is read (here by graphs only)
    Case("scan-file-unreadable", "scannet", lambda r: F.scannet_file(r, ".txt").chmod(0), graphs=1,
         names="cannot be read (Permission denied)", unprivileged=True),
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
    # an id listed twice is ambiguous (which entry is meant is unknowable): the scan fails, naming the file
    Case("reference-is-its-own-rescan", "3rscan", lambda r: F.edit_json(r / "3RScan.json", lambda d: d[0]["scans"].append(
        {**d[0]["scans"][0], "reference": d[0]["reference"]})), project=1, failed=2, names="3RScan.json"),
    Case("rescan-under-two-references", "3rscan", F.list_rescan_twice, project=1, failed=1, names="3RScan.json"),
    Case("objects-json-id-twice", "3rscan", lambda r: F.edit_json(r / "objects.json", lambda d: d["scans"][0][
        "objects"].append({**d["scans"][0]["objects"][0], "label": "other"})), project=1, failed=2, names="objects.json"),
    # … whether or not the stage reads that entry (project reads only a rescan's reference's objects)
    Case("objects-json-id-twice-in-a-rescan", "3rscan", lambda r: F.edit_json(r / "objects.json", lambda d: d["scans"][1][
        "objects"].append({**d["scans"][1]["objects"][0], "label": "other"})), project=1, graphs=2, failed=1,
        names="objects.json"),
    Case("zip-member-twice", "3rscan", lambda r: F.add_zip_member(F.rscan_file(r, "sequence.zip"),
         "frame-000002.pose.txt", b"1 0 0 5\n0 1 0 0\n0 0 1 0\n0 0 0 1"), project=1, failed=1, names="sequence.zip"),
    # a value outside its documented shape or set is a fault of its file, never reinterpreted
    Case("scene-type-capitalised", "3rscan", lambda r: F.edit_json(r / "3RScan.json", lambda d: d[0].update(
        type="Train")), project=2, names="3RScan.json"),
    Case("attributes-a-string", "3rscan", lambda r: F.edit_json(r / "objects.json", lambda d: d["scans"][0][
        "objects"][0].update(attributes={"color": "white"})), project=1, failed=2, names="objects.json"),
    Case("obb-centre-nan", "3rscan", lambda r: F.edit_json(F.rscan_file(r, "semseg.v2.json"), lambda d: d[
        "segGroups"][0]["obb"]["centroid"].__setitem__(0, float("nan"))), graphs=1, names="semseg.v2.json"),
    Case("semseg-group-lacks-id", "3rscan", lambda r: F.edit_json(F.rscan_file(r, "semseg.v2.json"), lambda d: d[
        "segGroups"][0].pop("id")), graphs=1, names="segGroups[0] has no 'id'"),
    Case("mesh-empty", "3rscan", lambda r: F.empty_mesh(F.rscan_file(r, "labels.instances.annotated.v2.ply")),
         project=1, graphs=1, failed=1, names="labels.instances.annotated.v2.ply"),
    # run-level faults: one line naming the flag or path, exit 2
    Case("resolution-zero", "3rscan", lambda r: None, check=None, project=2, names="--resolution",
         args=("--resolution", "0x0")),
    # a bound is declared once, on the config field (sgprep/config.py): beyond it, one line naming the flag
    Case("resolution-beyond-the-bound", "3rscan", lambda r: None, check=None, project=2, names="--resolution",
         args=("--resolution", "100000x100000")),
    Case("resolution-within-the-bound", "3rscan", lambda r: None, check=None, args=("--resolution", "480x270")),
    Case("set-crop-size-beyond-the-bound", "3rscan", lambda r: None, check=None, project=2,
         names="--set features.crop_size", args=("--set", "features.crop_size=20000")),
    Case("set-crop-size-at-the-bound", "3rscan", lambda r: None, check=None, args=("--set", "features.crop_size=518")),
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
    Case("aggregation-object-id-twice", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][1].update(id=d["segGroups"][0]["id"], objectId=d["segGroups"][0]["objectId"])),
         project=1, failed=1, names=".aggregation.json"),
    # a segGroup field missing or of another shape is a fault of its file: the scan fails, naming it and the group
    Case("aggregation-group-lacks-label", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][1].pop("label")), project=1, graphs=1, failed=1, names="segGroups[1] has no 'label'"),
    Case("aggregation-group-lacks-object-id", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][0].pop("objectId")), project=1, graphs=1, failed=1,
         names="segGroups[0] has no 'objectId'"),
    Case("aggregation-object-id-a-string", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][0].update(objectId="0")), project=1, graphs=1, failed=1,
         names="segGroups[0] has 'objectId' '0', not an integer"),
    Case("aggregation-label-a-number", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][0].update(label=7)), project=1, graphs=1, failed=1,
         names="segGroups[0] has 'label' '7', not a string"),
    Case("aggregation-segments-a-number", "scannet", lambda r: F.edit_json(F.scannet_file(r, ".aggregation.json"),
         lambda d: d["segGroups"][0].update(segments=5)), project=1, graphs=1, failed=1,
         names="segGroups[0] has 'segments' '5'"),
    Case("scan-folder-unreadable-scannet", "scannet", lambda r: (r / "scans" / F.scannet_ids(r)[1]).chmod(0),
         project=1, failed=1, names="cannot be read (Permission denied)", unprivileged=True),
    Case("mesh-empty-scannet", "scannet", lambda r: [F.empty_mesh(F.scannet_file(r, s)) for s in (
        "_vh_clean_2.ply", "_vh_clean_2.labels.ply")] and F.edit_json(F.scannet_file(
            r, "_vh_clean_2.0.010000.segs.json"), lambda d: d.update(segIndices=[])),
         project=1, graphs=1, failed=1, names="_vh_clean_2.ply"),
    Case("sens-colour-corrupt", "scannet", lambda r: F.edit_sens_frame(r, 3, "color", GARBAGE),
         skipped={UNREADABLE_COLOUR: 1}, names=".sens"),
    Case("sens-colour-truncated", "scannet", lambda r: F.edit_sens_frame(r, 3, "color", lambda d: d[:len(d) // 2]),
         skipped={UNREADABLE_COLOUR: 1}, names=".sens"),
    Case("sens-depth-corrupt", "scannet", lambda r: F.edit_sens_frame(r, 3, "depth", GARBAGE),
         skipped={NO_DEPTH_QA: 1}, names=".sens"),
    # counts and sizes in a header are checked against the file before anything is allocated for them
    Case("sens-header-2e40-frames", "scannet", lambda r: F.set_sens_header(r, "num_frames", 1 << 40), project=1,
         failed=1, names=".sens"),
    Case("sens-depth-shift-zero", "scannet", lambda r: F.set_sens_header(r, "depth_shift", 0.0), project=1,
         failed=1, names=".sens"),
    Case("sens-depth-shift-negative", "scannet", lambda r: F.set_sens_header(r, "depth_shift", -1000.0), project=1,
         failed=1, names=".sens"),
    Case("export-fifo-colour", "scannet", lambda r: F.fifo(_export(r) / "color" / "3.jpg"),
         skipped={UNREADABLE_COLOUR: 1}, names="3.jpg", layout="export"),
    Case("export-stray-frame", "scannet", lambda r: shutil.copy(_export(r) / "pose" / "0.txt",
         _export(r) / "pose" / "999999.txt"), names="frame 999999", layout="export"),
    Case("export-pose-missing", "scannet", lambda r: F.missing(_export(r) / "pose" / "2.txt"),
         skipped={MISSING_POSE: 1}, names="2.txt", layout="export"),
    Case("export-pose-not-matrix", "scannet", lambda r: (_export(r) / "pose" / "2.txt").write_text("nope"),
         skipped={UNREADABLE_POSE: 1}, names="2.txt", layout="export"),
    Case("export-colour-truncated", "scannet", lambda r: F.truncated(_export(r) / "color" / "3.jpg"),
         skipped={UNREADABLE_COLOUR: 1}, names="3.jpg", layout="export"),
    Case("export-depth-empty", "scannet", lambda r: F.empty(_export(r) / "depth" / "3.png"),
         skipped={NO_DEPTH_QA: 1}, names="3.png", layout="export"),
]


# the output folder: a manifest path outside OUT is a corrupt manifest (run-level, nothing removed);
# a symbolic link where sgprep creates a file is refused (the lock) or never written through (temp
# names are fresh); a damaged shard costs its scan only: its stage recomputes it, and the card,
# `report` and `pack` name it and go on (docs/reliability.md, "The output folder")
NO_FAULT = lambda root: None  # noqa: E731
OUT = [
    Case("manifest-path-absolute", "3rscan", NO_FAULT, check=None, project=2, graphs=2, setup=("project",),
         out_fault=lambda o, r: F.manifest_entry(o, str(F.victim(o))), names="not-a-scan", report=2, pack=2),
    Case("manifest-path-parent", "3rscan", NO_FAULT, check=None, project=2, setup=("project",),
         out_fault=lambda o, r: (F.victim(o), F.manifest_entry(o, "../VICTIM")), names="not-a-scan"),
    Case("manifest-path-parent-force", "3rscan", NO_FAULT, check=None, project=2, setup=("project",),
         out_fault=lambda o, r: (F.victim(o), F.manifest_entry(o, "3rscan/../../VICTIM")), names="not-a-scan",
         args=("--force", "--resolution", "480x270")),
    Case("lock-symlink", "3rscan", NO_FAULT, check=None, project=2, graphs=2, names=".sgprep.lock",
         out_fault=lambda o, r: F.symlink_out(o, ".sgprep.lock")),
    Case("table-folder-symlink", "3rscan", NO_FAULT, check=None, project=2, names="patches",
         out_fault=lambda o, r: F.linked_folder(o, "3rscan/patches")),
    Case("unknown-folder-symlink", "3rscan", NO_FAULT, check=None, setup=("project",), pack=0,
         out_fault=lambda o, r: F.linked_folder(o, "3rscan/elsewhere")),
    Case("shard-temp-symlink", "3rscan", NO_FAULT, check=None,
         out_fault=lambda o, r: F.symlink_out(o, f"3rscan/patches/.part-{F.rscan_ids(r)[0]}.parquet.tmp")),
    Case("card-temp-symlink", "3rscan", NO_FAULT, check=None, graphs=0,
         out_fault=lambda o, r: F.symlink_out(o, ".README.md.tmp")),
    Case("manifest-temp-symlink", "3rscan", NO_FAULT, check=None,
         out_fault=lambda o, r: F.symlink_out(o, ".manifest.json.tmp")),
    # every file sgprep writes goes through one helper (store.shards.replacing): a symbolic link at
    # its name is refused, run-level, naming it, and its target is untouched; a link at a name
    # sgprep does not write is none of its business (the controls, exit 0)
    Case("shard-symlink", "3rscan", NO_FAULT, check=None, project=2, names="patches/part-",
         out_fault=lambda o, r: F.symlink_out(o, f"3rscan/patches/part-{F.rscan_ids(r)[0]}.parquet")),
    Case("card-symlink", "3rscan", NO_FAULT, check=None, project=2, names="README.md",
         out_fault=lambda o, r: F.symlink_out(o, "README.md")),
    Case("report-index-symlink", "3rscan", NO_FAULT, check=None, project=None, setup=("project",), report=2,
         names="report/index.html", out_fault=lambda o, r: F.symlink_out(o, "report/index.html")),
    Case("report-stats-picture-symlink", "3rscan", NO_FAULT, check=None, project=None, setup=("project",), report=2,
         names="report/3rscan/stats.png", out_fault=lambda o, r: F.symlink_out(o, "report/3rscan/stats.png")),
    Case("report-scan-picture-symlink", "3rscan", NO_FAULT, check=None, project=None, setup=("project",), report=2,
         names="frame-0.jpg", out_fault=lambda o, r: F.symlink_out(o, f"report/3rscan/{F.rscan_ids(r)[0]}/frame-0.jpg")),
    Case("report-folder-symlink", "3rscan", NO_FAULT, check=None, project=None, setup=("project",), report=2,
         names="report", out_fault=lambda o, r: F.linked_folder(o, "report")),
    Case("report-unwritten-name-symlink", "3rscan", NO_FAULT, check=None, project=None, setup=("project",), report=0,
         out_fault=lambda o, r: F.symlink_out(o, "report/notes.txt")),
    # a manifest section or entry of another type than its layout's is a corrupt manifest (run-level)
    Case("manifest-stage-a-list", "3rscan", NO_FAULT, check=None, project=2, graphs=2, setup=("project",),
         out_fault=lambda o, r: F.manifest_edit(o, lambda m: m["datasets"]["3rscan"].__setitem__("project", [])),
         names="manifest.json", report=2, pack=2),
    Case("manifest-scan-report-a-list", "3rscan", NO_FAULT, check=None, project=2, setup=("project",),
         out_fault=lambda o, r: F.manifest_edit(o, lambda m: next(iter(m["datasets"]["3rscan"]["project"]["scans"]
                                                                    .values())).__setitem__("report", [])),
         names="manifest.json", report=2, pack=2),
    Case("manifest-splits-a-list", "3rscan", NO_FAULT, check=None, project=2, setup=("project",),
         out_fault=lambda o, r: F.manifest_edit(o, lambda m: m["datasets"]["3rscan"].__setitem__("splits", [])),
         names="manifest.json", report=2, pack=2),
    Case("table-folder-unwritable", "3rscan", NO_FAULT, check=None, project=2, names="patches", unprivileged=True,
         out_fault=lambda o, r: (o / "3rscan" / "patches").mkdir(parents=True, mode=0o500)),
]


def _shard_cases(tables: tuple[str, ...]) -> list[Case]:
    """Every kind of damage to a listed shard, for a table of each stage."""
    return [Case(f"shard-{table}-{kind}", "3rscan", NO_FAULT, check=None, graphs=0, setup=("project", "graphs"),
                 out_fault=lambda o, r, table=table, fault=fault: fault(F.shard(o, table)), names=f"{table}/part-",
                 report=1, pack=1) for table in tables for kind, fault in F.FILE_FAULTS.items()] + [
        # the manifest's row count is checked against the shard's Parquet footer, like its size and sha256
        Case(f"shard-{table}-rows-differ", "3rscan", NO_FAULT, check=None, graphs=0, setup=("project", "graphs"),
             out_fault=lambda o, r, table=table: F.manifest_rows(o, table), names=f"{table}/part-", report=1, pack=1)
        for table in tables]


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


# Every file of the three layouts, missing, empty or truncated: check names it; project and graphs fail
# the scans whose own file it is when they read it (exit 1), the whole run when it is a dataset-level
# file (exit 2: a broken root), and go on where they do not read it (exit 0). A frame-level file (a
# frame's image, or a stream of frames) costs the frames it holds under their skip reason instead.
#   file: (check exit, project exit, graphs exit, scans failed by project[, frames skipped]); a scan's
#   own files are those of its first scan (ScanNet++: of the scene that has the file), the others sit
#   at the dataset root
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
# ScanNet++ with --set project.frame_step=1: project reads frames 0, 2 and 3 of each scene (COLMAP's);
# depth only serves pose QA (a depth fault costs that, never the frame); a stream that cannot be opened
# fails its scene as a sequence.zip does, one cut short costs the frames from the cut on.
# splits/nvs_sem_train.txt is read by no stage (a scene in no list is a training scene).
SCANNETPP_FILES = {
    "scans/mesh_aligned_0.05.ply": (1, 1, 1, 1),
    "scans/mesh_aligned_0.05_mask.txt": (1, 1, 1, 1),
    "scans/segments.json": (1, 1, 1, 1),
    "scans/segments_anno.json": (1, 1, 1, 1),
    "iphone/rgb.mkv": (1, 1, 0, 1),
    "iphone/rgb/frame_000002.jpg": (1, 0, 0, 0, {UNREADABLE_COLOUR: 1}),
    "iphone/depth.bin": (1, 0, 0, 0, {NO_DEPTH_QA: 3}),
    "iphone/pose_intrinsic_imu.json": (1, 1, 0, 1),
    "iphone/colmap/cameras.txt": (1, 1, 0, 1),
    "iphone/colmap/images.txt": (1, 1, 0, 1),
    "metadata/semantic_classes.txt": (1, 2, 2, 0),
    "metadata/instance_classes.txt": (1, 2, 2, 0),
    "metadata/semantic_benchmark/top100.txt": (1, 2, 2, 0),
    "metadata/semantic_benchmark/top100_instance.txt": (1, 2, 2, 0),
    "metadata/semantic_benchmark/map_benchmark.csv": (1, 2, 2, 0),
    "splits/nvs_sem_val.txt": (1, 2, 2, 0),
    "splits/sem_test.txt": (1, 2, 2, 0),
}


def _locate(dataset: str, name: str, root: Path) -> Path:
    if dataset == "scannetpp":
        return F.spp_file(root, name)
    if name in ROOT_FILES:
        return root / name
    return F.rscan_file(root, name) if dataset == "3rscan" else F.scannet_file(root, name)


#: Where a kind of fault on a file has its own outcome (fields of its Case). Not detectable as such:
#: half of relationships.txt is still a valid predicate list that every relationship agrees with
#: (check warns that it is not 3DSSG's); an empty anonymisation mask is the release's way of masking
#: nothing, and half of one, like half of a class list, is still a valid, shorter list (nothing to
#: name: names=""); an empty split list is a split without scenes, and the sample's sem_test.txt is
#: empty already (its scenes would carry no labels). Frame-level outcomes by kind: a frame file
#: missing is a missing frame; depth.bin and rgb.mkv cut halfway cost frames 2 and 3.
UNSEEN = dict(check=0, project=0, graphs=0, failed=0, names="")
OVERRIDES = {("relationships.txt", "truncated"): dict(check=0, project=0, graphs=0, failed=0),
             ("scans/mesh_aligned_0.05_mask.txt", "empty"): UNSEEN,
             ("scans/mesh_aligned_0.05_mask.txt", "truncated"): UNSEEN,
             **{(name, "truncated"): UNSEEN for name in ("metadata/semantic_classes.txt",
                                                        "metadata/instance_classes.txt",
                                                        "metadata/semantic_benchmark/top100.txt",
                                                        "metadata/semantic_benchmark/top100_instance.txt")},
             ("splits/nvs_sem_val.txt", "empty"): UNSEEN,
             ("splits/sem_test.txt", "empty"): UNSEEN,
             ("splits/sem_test.txt", "truncated"): UNSEEN,
             ("iphone/rgb/frame_000002.jpg", "missing"): dict(skipped={MISSING_COLOUR: 1}),
             ("iphone/depth.bin", "truncated"): dict(skipped={NO_DEPTH_QA: 2}),
             ("iphone/rgb.mkv", "truncated"): dict(project=0, failed=0, skipped={UNREADABLE_COLOUR: 2})}


def _file_cases(dataset: str, files: dict, args: tuple = ()) -> list[Case]:
    cases = []
    for name, (check, project, graphs, failed, *skipped) in files.items():
        for kind, fault in F.FILE_FAULTS.items():
            expected = dict(check=check, project=project, graphs=graphs, failed=failed, names=name,
                            skipped=skipped[0] if skipped else {})
            corrupt = lambda r, name=name, fault=fault: fault(_locate(dataset, name, r))  # noqa: E731
            cases.append(Case(f"{name}-{kind}", dataset, corrupt, args=args,
                              **{**expected, **OVERRIDES.get((name, kind), {})}))
    return cases


# ScanNet++ (2 scenes, 3 COLMAP frames each, all projected): one kind of fault per case, each with a
# control that makes the same kind of edit to the same file and must stay clean
SPP = ("--set", "project.frame_step=1")
SCANNETPP = [
    Case("spp-depth-bin-truncated-deflate", "scannetpp", lambda r: F.cut_depth_bin(
        F.spp_scene(r, True) / "iphone" / "depth.bin", 2), skipped={NO_DEPTH_QA: 2}, names="depth.bin", args=SPP),
    Case("spp-depth-bin-truncated-lz4", "scannetpp", lambda r: F.cut_depth_bin(
        F.spp_scene(r, False) / "iphone" / "depth.bin", 2), skipped={NO_DEPTH_QA: 2}, names="depth.bin", args=SPP),
    Case("spp-depth-bin-reencoded-control", "scannetpp", lambda r: F.reencode_depth_bin(
        F.spp_scene(r, True) / "iphone" / "depth.bin"), check=0, args=SPP),
    Case("spp-pose-not-rigid", "scannetpp", lambda r: F.spp_json_poses(F.spp_scene(r, True), 2, 1.5), check=0,
         skipped={INVALID_POSE: 1}, names="pose_intrinsic_imu.json", args=SPP),
    Case("spp-pose-rigid-control", "scannetpp", lambda r: F.spp_json_poses(F.spp_scene(r, True), 2, 1.0), check=0,
         args=SPP),
    Case("spp-seggroup-vertex-beyond-mesh", "scannetpp", lambda r: F.spp_group_segment(F.spp_scene(r, True), 5),
         project=1, graphs=1, failed=1, names="segments_anno.json", args=SPP),
    Case("spp-seggroup-last-vertex-control", "scannetpp", lambda r: F.spp_group_segment(F.spp_scene(r, True), -1),
         check=0, graphs=0, args=SPP),
    Case("spp-video-missing", "scannetpp", lambda r: F.missing(F.spp_scene(r, False) / "iphone" / "rgb.mkv"),
         project=1, graphs=0, failed=1, names="rgb.mkv", args=SPP),
    Case("spp-video-extracted-control", "scannetpp", lambda r: F.extract_video(F.spp_scene(r, False)), check=0,
         args=SPP),
    Case("spp-colmap-image-not-in-json", "scannetpp", lambda r: F.colmap_image(F.spp_scene(r, True), 99), check=0,
         names="images.txt", args=SPP),
    Case("spp-colmap-image-in-json-control", "scannetpp", lambda r: F.colmap_image(F.spp_scene(r, True), 1), check=0,
         args=SPP),
]

# ScanNet++'s DSLR stills (2 scenes, 2 stills each), the same root read as scannetpp-dslr: a still's fault
# skips it, a camera or pose list no frame can use fails its scene, graphs never read either
DSLR = "scannetpp-dslr"
SCANNETPP_DSLR = [
    Case("dslr-still-missing", DSLR, lambda r: F.missing(F.dslr_file(r, "still")), skipped={MISSING_COLOUR: 1},
         names="resized_images/DSC", graphs=0),
    Case("dslr-still-empty", DSLR, lambda r: F.empty(F.dslr_file(r, "still")), skipped={UNREADABLE_COLOUR: 1},
         names="resized_images/DSC", graphs=0),
    Case("dslr-still-truncated", DSLR, lambda r: F.truncated(F.dslr_file(r, "still")),
         skipped={UNREADABLE_COLOUR: 1}, names="resized_images/DSC", graphs=0),
    *[Case(f"dslr-{name.replace('/', '-')}-{kind}", DSLR, lambda r, name=name, fault=fault: fault(F.dslr_file(r, name)),
           project=1, failed=1, names=name, graphs=0)
      for name in ("colmap/cameras.txt", "colmap/images.txt") for kind, fault in F.FILE_FAULTS.items()],
    Case("dslr-camera-radial", DSLR, lambda r: F.dslr_camera(r, "RADIAL", "780 875.5 583.5 0.01 0.001"), project=1,
         failed=1, names="cameras.txt", graphs=0),
    Case("dslr-camera-pinhole-control", DSLR, lambda r: F.dslr_camera(r, "PINHOLE", "780 780 876 584"), check=0),
    Case("dslr-still-not-dsc-named", DSLR, lambda r: F.dslr_rename(r, lambda k, n: "IMG_0001.JPG" if k == 0 else None),
         check=0, names="images.txt"),
    Case("dslr-still-renamed-control", DSLR, lambda r: F.dslr_rename(r, lambda k, n: "DSC99999.JPG" if k == 0 else None),
         check=0),
    Case("dslr-no-still-dsc-named", DSLR, lambda r: F.dslr_rename(r, lambda k, n: n.lower()), project=1, failed=1,
         names="images.txt", graphs=0),
    Case("dslr-stills-in-a-folder-control", DSLR, lambda r: F.dslr_rename(r, lambda k, n: f"images/{n}", files=False),
         check=0),
    Case("dslr-one-frame-number-twice", DSLR, lambda r: F.dslr_rename(
        r, lambda k, n: f"DSC{int(n[3:-4]) + 1}.JPG" if k == 0 else None), project=1, failed=1, names="images.txt",
        graphs=0),
    Case("dslr-pose-zero-quaternion", DSLR, lambda r: F.dslr_quaternion(r, "0 0 0 0"), check=0,
         skipped={INVALID_POSE: 1}, names="images.txt"),
    Case("dslr-pose-unnormalised-control", DSLR, lambda r: F.dslr_quaternion(r, "2 0 0 0"), check=0),
]

CASES = (RSCAN + SCANNET + SCANNETPP + SCANNETPP_DSLR + _file_cases("3rscan", RSCAN_FILES)
         + _file_cases("scannet", SCANNET_FILES) + _file_cases("scannetpp", SCANNETPP_FILES, SPP) + OUT
         + _shard_cases(("patches", "nodes")))


# -- running a case --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("corpus-samples")
    write_rscan(base / "3rscan", **SAMPLES["3rscan"])
    write_scannet(base / "scannet-export", **SAMPLES["scannet"], export=True)
    # the export only adds SensReader's folders (tests/test_sample.py): one rendering serves both layouts
    shutil.copytree(base / "scannet-export", base / "scannet", ignore=lambda folder, names: [
        n for n in names if Path(folder).parent.name == "scans" and n in EXPORT_DIRS])
    for sens in (base / "scannet-export").rglob("*.sens"):
        sens.unlink()
    if all(importlib.util.find_spec(m) for m in ("av", "lz4")):  # the `scannetpp` extra
        write_scannetpp(base / "scannetpp", **SAMPLES["scannetpp"])
        (base / DSLR).symlink_to(base / "scannetpp")  # one release holds both cameras
    return base


def _tree(top: Path, skip: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(top)): (p.stat().st_size, p.stat().st_mtime_ns) for p in top.rglob("*")
            if p.is_file() and skip not in p.parents}


#: As root, file permissions bind only a process without CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH.
UNPRIVILEGED = ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"] if os.geteuid() == 0 else []


ENV = {**os.environ, "COLUMNS": "400", "NO_COLOR": "1"}
SERVER = ForkServer(ENV)


def _sgprep(*args, cwd: Path, unprivileged: bool = False) -> subprocess.CompletedProcess:
    """``python -m sgprep ARGS`` in a new process: a child of the fork server (tests/forkserver.py),
    or, to drop a capability, a subprocess of its own."""
    if not (unprivileged and UNPRIVILEGED):
        return SERVER.run(list(map(str, args)), cwd)
    if not shutil.which(UNPRIVILEGED[0]):
        pytest.skip("running as root without setpriv: permissions cannot be tested")
    return subprocess.run([*UNPRIVILEGED, sys.executable, "-m", "sgprep", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=ENV, timeout=300)


def _no_traceback(result: subprocess.CompletedProcess) -> None:
    text = result.stdout + result.stderr
    assert "Traceback" not in text and "internal error" not in text, text[-3000:]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, samples: Path, tmp_path: Path):
    if not (samples / case.dataset).is_dir():
        pytest.skip(f"the {case.dataset} sample needs the `scannetpp` extra (PyAV, lz4)")
    work = tmp_path / "a" / "b" / "c" / "d"  # deep: an id climbing out of --root or --out stays under tmp_path
    root = Path(shutil.copytree(samples / (case.dataset + ("-export" if case.layout else "")), work / "root"))
    case.corrupt(root)
    out = work / "out"
    args = [a for a in case.args if a != "--out-file"]
    if "--out-file" in case.args:
        out.write_text("not a folder")
    for stage in case.setup:
        assert _sgprep(stage, "--dataset", case.dataset, "--root", root, "--out", out, cwd=work).returncode == 0
    if case.out_fault:
        case.out_fault(out, root)
    before = _tree(tmp_path, out)
    common = ["--dataset", case.dataset, "--root", root]
    if case.check is not None:
        result = _sgprep("check", *common, "--json", cwd=work, unprivileged=case.unprivileged)
        _no_traceback(result)
        assert result.returncode == case.check, result.stdout[-3000:] + result.stderr[-2000:]
        if case.names:  # an error names the file (exit 1), or a warning does (exit 0)
            severity = "error" if case.check == 1 else "warning"
            found = [f for f in json.loads(result.stdout)["findings"] if f["severity"] == severity]
            assert any(case.names in f["path"] + f["problem"] for f in found), found
    for command, expected in (("report", case.report), ("pack", case.pack)):
        if expected is not None:
            result = _sgprep(command, out, cwd=work)
            _no_traceback(result)
            assert result.returncode == expected, result.stdout[-2000:] + result.stderr[-3000:]
            assert expected == 0 or case.names in result.stdout + result.stderr, result.stdout + result.stderr
    for stage, expected in (("project", case.project), ("graphs", case.graphs)):
        if expected is None:
            continue
        result = _sgprep(stage, *common, "--out", out, *(args if stage == "project" else ()), cwd=work,
                         unprivileged=case.unprivileged)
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


# -- `sgprep sample`: its --out is an output folder like any other (docs/reliability.md) ----------
# The rule: every file is written by the one safe writer (io.files.replacing) and every folder made by
# io.files.output_folder: a symbolic link at a file it writes, a file or a dangling link where a folder
# is due, a folder linked out of --out: one line naming it, exit 2, no byte outside --out; a bad
# flag value: one line naming the flag. The controls (exit 0): a link at a name sample does not
# write, a scan folder linked to a folder inside --out, validation rooms within the rooms.
def _link_to_victim(name: str) -> Callable[[Path], None]:
    return lambda out: F.symlink_out(out, name)


def _linked_inside(out: Path) -> None:
    (out / "elsewhere").mkdir(parents=True)
    (out / "scans").mkdir()
    (out / "scans" / "scene0000_00").symlink_to(out / "elsewhere", target_is_directory=True)


SAMPLE_CASES = {  # case → (dataset, fault of the fresh --out, extra args, exit code, what the error names)
    "fresh": ("3rscan", lambda out: None, (), 0, ""),
    "3rscan-json-symlink": ("3rscan", _link_to_victim("3RScan.json"), (), 2, "3RScan.json: is a symbolic link"),
    "objects-json-symlink": ("3rscan", _link_to_victim("objects.json"), (), 2, "objects.json: is a symbolic link"),
    "sens-symlink": ("scannet", _link_to_victim("scans/scene0000_00/scene0000_00.sens"), (), 2,
                     "scene0000_00.sens: is a symbolic link"),
    "scan-folder-linked-out": ("scannet", lambda out: F.linked_folder(out, "scans/scene0000_00"), (), 2,
                               "scene0000_00: is a symbolic link out of --out"),
    "scan-folder-linked-inside": ("scannet", _linked_inside, (), 0, ""),
    "unwritten-name-symlink": ("3rscan", _link_to_victim("notes.txt"), (), 0, ""),
    "out-is-a-file": ("3rscan", lambda out: out.write_text("not a folder"), (), 2, "out: is a file"),
    "out-dangling-link": ("3rscan", lambda out: out.symlink_to(out.parent / "nowhere"), (), 2,
                          "out: is a symbolic link to nothing"),
    "validation-beyond-rooms": ("3rscan", lambda out: None, ("--validation", "5"), 2, "--validation"),
    "validation-within-rooms": ("3rscan", lambda out: None, ("--validation", "1"), 0, ""),
}


@pytest.mark.parametrize("case", sorted(SAMPLE_CASES))
def test_bad_sample_runs(case: str, tmp_path: Path):
    dataset, fault, args, expected, names = SAMPLE_CASES[case]
    out = tmp_path / "out"
    fault(out)
    before = _tree(tmp_path, out)
    result = _sgprep("sample", "--dataset", dataset, "--out", out, "--rooms", "1", "--rescans", "0", "--frames", "2",
                     "--detail", "1", *args, cwd=tmp_path)
    _no_traceback(result)
    assert result.returncode == expected, result.stderr[-3000:]
    if expected:
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and names in lines[0], lines
    assert _tree(tmp_path, out) == before, "files written or changed outside --out"


# -- `sgprep report` of a dataset whose every scan failed: the report says so (exit 0) -------------
def test_report_of_a_dataset_whose_every_scan_failed(samples: Path, tmp_path: Path):
    root = Path(shutil.copytree(samples / "3rscan", tmp_path / "root"))
    for scan in range(len(F.rscan_ids(root))):
        F.missing(F.rscan_file(root, "labels.instances.annotated.v2.ply", scan))
    out = tmp_path / "out"
    assert _sgprep("project", "--dataset", "3rscan", "--root", root, "--out", out, cwd=tmp_path).returncode == 1
    result = _sgprep("report", out, cwd=tmp_path)
    _no_traceback(result)
    assert result.returncode == 0, result.stderr[-3000:]
    page = (out / "report" / "index.html").read_text()
    assert "every one of its 2 scan(s) failed" in page
    assert page.count("labels.instances.annotated.v2.ply") >= 2  # each scan's error in its row


# -- bad embedding files for `sgprep evaluate` -----------------------------------------------
# The rule (docs/reliability.md, "embedding files"): a wrong row (a repeated key, an id or scan OUT
# lacks, a width that differs, NaN or inf) is one line naming the file and the rows, exit 2; missing
# rows (val/test scans or frames without embeddings) too, unless --partial, which scores what is
# there and warns with each split's coverage (exit 0).
@dataclass
class EmbeddingCase:
    """One corruption of valid embedding files: ``edit(patches, nodes, held_out)`` edits the row
    lists in place; ``names``: the file the one-line error must name ("patches" or "nodes") and
    ``says``: a phrase of it; ``partial``: the exit code with --partial (None: not run)."""

    id: str
    edit: Callable[[list, list, dict], object]
    names: str
    says: str
    partial: int | None = None


def _poison(rows: list, key: str, value: float) -> None:
    rows[len(rows) // 2][key][0] = value


EMBEDDING_CASES = [
    EmbeddingCase("nodes-missing-half-the-test-scans", lambda p, n, h: n.__setitem__(
        slice(None), [r for r in n if r["scan_id"] not in h["test"][::2]]), "nodes", "scans have node embeddings",
        partial=0),
    EmbeddingCase("no-test-frames", lambda p, n, h: p.__setitem__(
        slice(None), [r for r in p if r["scan_id"] not in h["test"]]), "patches", "frames patch embeddings", partial=0),
    EmbeddingCase("repeated-frame-rows", lambda p, n, h: p.append(dict(p[0])), "patches", "repeated"),
    EmbeddingCase("repeated-node-rows", lambda p, n, h: n.append(dict(n[0])), "nodes", "repeated"),
    EmbeddingCase("unknown-node-id", lambda p, n, h: n[0].update(node_id=4321), "nodes", "4321"),
    EmbeddingCase("patch-width-differs", lambda p, n, h: [r.update(embeddings=r["embeddings"] * 2) for r in p],
                  "patches", "width 4"),
    EmbeddingCase("scan-out-lacks", lambda p, n, h: n.append({**n[0], "scan_id": "not-a-scan"}), "nodes",
                  "not-a-scan"),
    EmbeddingCase("inf-in-a-patch", lambda p, n, h: _poison(p, "embeddings", float("inf")), "patches", "NaN or inf"),
    EmbeddingCase("nan-in-a-node", lambda p, n, h: _poison(n, "embedding", float("nan")), "nodes", "NaN or inf"),
]


@pytest.fixture(scope="module")
def embedded(tmp_path_factory) -> tuple[Path, list, list, dict]:
    """A projected, graphed 3RScan set of 6 rooms (4 held out), with valid random embeddings."""
    import numpy as np

    from sgprep.config import load_config
    from sgprep.graphs.build import run as build_graphs
    from sgprep.products.project import run as project
    from sgprep.train.index import ShardIndex

    base = tmp_path_factory.mktemp("corpus-embeddings")
    write_rscan(base / "root", rooms=6, rescans=1, frames=2, seed=3, detail=2.0, validation=4)
    cfg = load_config("3rscan", root=str(base / "root"), out=str(base / "out"))
    project(cfg)
    build_graphs(cfg)
    rng = np.random.default_rng(0)
    nodes = [{"scan_id": r["scan_id"], "node_id": r["node_id"], "embedding": rng.normal(size=4).tolist()}
             for r in pq.read_table(base / "out" / "3rscan" / "nodes", columns=["scan_id", "node_id"]).to_pylist()]
    patches = [{"scan_id": r["scan_id"], "frame_idx": r["frame_idx"],
                "embeddings": rng.normal(size=4 * len(r["labels"])).tolist()}
               for r in pq.read_table(base / "out" / "3rscan" / "patches",
                                      columns=["scan_id", "frame_idx", "labels"]).to_pylist()]
    index = ShardIndex(base / "out", "3rscan")
    return base / "out", patches, nodes, {s: index.split_scans(s) for s in ("val", "test")}


@pytest.mark.parametrize("case", EMBEDDING_CASES, ids=[c.id for c in EMBEDDING_CASES])
def test_bad_embeddings(case: EmbeddingCase, embedded, tmp_path: Path):
    import copy

    import pyarrow as pa

    from sgprep.store.schemas import node_embedding_schema, patch_embedding_schema

    out, patches, nodes, held_out = embedded
    patches, nodes = copy.deepcopy(patches), copy.deepcopy(nodes)
    case.edit(patches, nodes, held_out)
    files = {"patches": tmp_path / "patch-emb.parquet", "nodes": tmp_path / "node-emb.parquet"}
    pq.write_table(pa.Table.from_pylist(patches, patch_embedding_schema()), files["patches"])
    pq.write_table(pa.Table.from_pylist(nodes, node_embedding_schema()), files["nodes"])
    args = ["evaluate", "--dataset", "3rscan", "--out", out, "--patches", files["patches"], "--nodes", files["nodes"]]
    result = _sgprep(*args, cwd=tmp_path)
    _no_traceback(result)
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and str(files[case.names]) in lines[0] and case.says in lines[0], lines
    if case.partial is not None:
        result = _sgprep(*args, "--partial", cwd=tmp_path)
        _no_traceback(result)
        assert result.returncode == case.partial, result.stdout[-2000:] + result.stderr[-2000:]
        text = result.stdout + result.stderr
        assert "warning: partial evaluation" in text and "scans have node embeddings" in text, text


# -- `sgprep features` weights: a run-level fault (docs/reliability.md), one line, exit 2 ------------
def _pickled_list(path: Path) -> None:
    import torch

    torch.save([1, 2, 3], path)


def _edit_weights(edit) -> Callable[[Path], None]:
    """A fault: the checkpoint saved again with ``edit(state)`` applied to its tensors."""
    def fault(path: Path) -> None:
        import torch

        state = torch.load(path, weights_only=True)
        edit(state)
        torch.save(state, path)

    return fault


def _poison_weight(value: float):
    return _edit_weights(lambda state: state["blocks.0.attn.qkv.weight"].view(-1).__setitem__(7, value))


def _replace_with(kind: str) -> Callable[[Path], None]:
    def fault(path: Path) -> None:
        path.unlink()
        path.mkdir() if kind == "directory" else os.mkfifo(path)

    return fault


WEIGHT_CASES = {  # case → (fault applied to a good vits14 checkpoint, extra args, text stderr must hold)
    "nan-in-a-weight": (_poison_weight(float("nan")), (), "has NaN or inf values in blocks.0.attn.qkv.weight"),
    "inf-in-a-weight": (_poison_weight(float("inf")), (), "has NaN or inf values in blocks.0.attn.qkv.weight"),
    "int8-weights": (_edit_weights(lambda state: state.update({k: v.to(__import__("torch").int8)
                                                               for k, v in state.items()})), (), "as int8, not floating"),
    "a-directory": (_replace_with("directory"), (), "is a directory, not a checkpoint file"),
    "a-fifo": (_replace_with("fifo"), (), "is a named pipe (FIFO)"),
    "empty-string": (lambda p: None, ("--weights=",), "is a directory, not a checkpoint file"),
    **{kind: (fault, (), "dinov2_vits14_pretrain.pth") for kind, fault in F.FILE_FAULTS.items()},
    "garbage": (lambda p: p.write_bytes(GARBAGE(b"")), (), "not a readable checkpoint"),
    "not-a-state-dict": (_pickled_list, (), "holds no state dict"),
    "wrong-backbone": (lambda p: None, ("--backbone", "vitb14"), "holds DINOv2 vits14 weights"),
    "block-beyond-file": (lambda p: None, ("--set", "features.block=5"), "has 2 blocks"),
    "none-found": (lambda p: None, ("--no-weights",), "hub/checkpoints/dinov2_vits14_pretrain.pth"),
}


@pytest.mark.parametrize("case", sorted(WEIGHT_CASES))
def test_bad_weights(case: str, samples: Path, tmp_path: Path):
    pytest.importorskip("transformers")
    from dinov2_files import save_official

    from sgprep.features.backbone import Spec, check_weights

    fault, args, text = WEIGHT_CASES[case]
    weights = save_official(tmp_path / "w" / "dinov2_vits14_pretrain.pth")
    assert check_weights(Spec("vits14", str(weights), "", 1, "value", "cpu")) == 2  # control: good before the fault
    fault(weights)
    given = () if "--no-weights" in args or "--weights=" in args else ("--weights", weights)
    env_cache = {"TORCH_HOME": str(tmp_path / "torch"), "HF_HUB_CACHE": str(tmp_path / "hf")}
    result = subprocess.run([sys.executable, "-m", "sgprep", "features", "--dataset", "3rscan", "--root",
                             str(samples / "3rscan"), "--out", str(tmp_path / "out"), "--backbone", "vits14",
                             "--device", "cpu", *map(str, given), *(a for a in args if a != "--no-weights")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, **env_cache, "COLUMNS": "400", "NO_COLOR": "1"})
    _no_traceback(result)
    assert result.returncode == 2, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and text in lines[0], result.stderr


# -- bad runs of `sgprep baseline`: run-level faults (docs/reliability.md, "baseline runs") -------------
# The rule: features missing or of more than one network (table vs table, scan vs scan), a listed
# shard gone, a vocabulary split that is held out (leakage) or has no features, K beyond its tokens,
# a flag value it does not know, faiss not installed: one line naming the folder, shard or flag and
# the fix, exit 2, and OUT is left as it was (no methods report).
@pytest.fixture(scope="module")
def baseline_outs(tmp_path_factory) -> dict[str, Path]:
    """OUTs of one generated 3RScan set (4 rooms × 2 scans × 2 frames, 3 rooms held out): "projected"
    (no features), "featured" (a random 2-block ViT-S/14 on every split), "held-out-only" (features
    of val and test only: no training tokens for a vocabulary) and "none" (an empty folder)."""
    for extra in ("torch", "transformers", "faiss"):
        pytest.importorskip(extra)
    from dinov2_files import save_official
    from sgprep.config import load_config
    from sgprep.features import extract
    from sgprep.products import project

    base = tmp_path_factory.mktemp("corpus-baselines")
    write_rscan(base / "root", rooms=4, rescans=1, frames=2, seed=5, detail=2.0, validation=3)
    weights = save_official(base / "w" / "dinov2_vits14_pretrain.pth")
    features = {"features.backbone": "vits14", "features.block": 1, "features.crop_size": 28,
                "features.device": "cpu", "features.weights": str(weights)}
    project.run(load_config("3rscan", root=str(base / "root"), out=str(base / "projected")))
    for name, splits in (("featured", ("all",)), ("held-out-only", ("val", "test"))):
        shutil.copytree(base / "projected", base / name)
        for split in splits:
            extract.run(load_config("3rscan", root=str(base / "root"), out=str(base / name), split=split, **features))
    (base / "none").mkdir()
    return {name: base / name for name in ("projected", "featured", "held-out-only", "none")}


def _first_shard(out: Path, table: str, split: str) -> Path:
    from sgprep.train.index import ShardIndex

    return out / "3rscan" / table / f"part-{ShardIndex(out, '3rscan').split_scans(split)[0]}.parquet"


def _other_network(table: str, split: str, **origin) -> Callable[[Path], Path]:
    """A fault: the first ``split`` scan's ``table`` shard rewritten as another network's features
    (``origin`` over its metadata; ``dims`` also widens every vector, each twice over); returns it."""
    import pyarrow as pa

    def fault(out: Path) -> Path:
        path = _first_shard(out, table, split)
        t = pq.read_table(path)
        meta = json.loads(t.schema.metadata[b"sgprep"])
        if "dims" in origin:  # object_embeddings: list (views) of vectors, each repeated to the new width
            rows = [[v + v for v in views] for views in t.column("embeddings").to_pylist()]
            vector = t.schema.field("embeddings").type.value_type
            t = t.set_column(t.schema.get_field_index("embeddings"), "embeddings",
                             pa.array(rows, pa.list_(pa.list_(vector.value_type, 2 * vector.list_size))))
        pq.write_table(t.replace_schema_metadata({"sgprep": json.dumps({**meta, **origin})}), path)
        return path

    return fault


def _drop(table: str, split: str) -> Callable[[Path], Path]:
    def fault(out: Path) -> Path:
        path = _first_shard(out, table, split)
        path.unlink()
        return path

    return fault


def _emptied(table: str, split: str) -> Callable[[Path], None]:
    """A fault: the first ``split`` scan's ``table`` shard holds no row (its manifest entry updated
    to match: a consistent OUT where that scan has no features)."""
    def fault(out: Path) -> None:
        from sgprep.store.shards import sha256

        path = _first_shard(out, table, split)
        t = pq.read_table(path)
        pq.write_table(t.slice(0, 0), path)
        entry = {"rows": 0, "bytes": path.stat().st_size, "sha256": sha256(path)}
        F.manifest_edit(out, lambda m: next(e["shards"][table] for sec in m["datasets"]["3rscan"].values()
                                            if isinstance(sec, dict) for e in sec.get("scans", {}).values()
                                            if table in e.get("shards", {}) and out / e["shards"][table]["path"]
                                            == path).update(entry))

    return fault


def _non_finite(table: str, split: str, column: str) -> Callable[[Path], Path]:
    """A fault: one value of the middle row of the first ``split`` scan's ``table`` shard made NaN."""
    import numpy as np
    import pyarrow as pa

    def fault(out: Path) -> Path:
        path = _first_shard(out, table, split)
        t = pq.read_table(path)
        rows = t.column(column).to_pylist()
        row = rows[len(rows) // 2]
        (row[0] if isinstance(row[0], list) else row)[0] = float("nan")
        values = pa.array(rows, t.schema.field(column).type)
        pq.write_table(t.set_column(t.schema.get_field_index(column), column, values), path)
        assert np.isnan(np.asarray(pq.read_table(path).column(column).combine_chunks().flatten().flatten()
                                   if column == "embeddings" else pq.read_table(path).column(column)
                                   .combine_chunks().flatten(), np.float32)).any()
        return path

    return fault


def _folder_at(name: str) -> Callable[[Path], None]:
    return lambda out: (out.parent / name).mkdir()


BASELINE_CASES = {  # case → (OUT, fault of a copy of it (returns the file to name), args, text, modules not installed)
    "nan-in-object-embeddings": ("featured", _non_finite("object_embeddings", "test", "embeddings"),
                                 ("object-retrieval",), "holds NaN or inf", ()),
    "nan-in-patch-tokens": ("featured", _non_finite("patch_tokens", "val", "tokens"), ("image-db",),
                            "holds NaN or inf", ()),
    "no-out": ("none", None, ("image-db",), "manifest.json: is missing", ()),
    "no-features": ("projected", None, ("image-db",), "patch_tokens: is missing or empty", ()),
    "object-embeddings-of-another-backbone": ("featured", _other_network("object_embeddings", "test", backbone="vitb14",
                                                                         dims=768),
                                              ("object-retrieval",), "backbone vitb14, dims 768", ()),
    "patch-tokens-of-other-weights": ("featured", _other_network("patch_tokens", "val", weights_sha256="0" * 64),
                                      ("image-db",), "weights_sha256 " + "0" * 64, ()),
    "listed-shard-missing": ("featured", _drop("patch_tokens", "train"), ("image-db",),
                             "is listed in manifest.json but missing", ()),
    "vocabulary-on-val": ("featured", None, ("image-db", "--vocabulary-split", "val"), "leaks", ()),
    "vocabulary-on-test": ("featured", None, ("image-db", "--vocabulary-split", "test"), "leaks", ()),
    "empty-training-split": ("held-out-only", None, ("image-db",), "vocabulary split 'train': has no scan with "
                             "patch_tokens", ()),
    "k-beyond-the-training-tokens": ("featured", None, ("image-db", "--k", "100000"), "training tokens", ()),
    # bounds declared once, on BaselineSettings' fields: one line naming the flag
    "k-zero": ("featured", None, ("image-db", "--k", "0"), "--k: is 0", ()),
    "k-negative": ("featured", None, ("image-db", "--k", "-3"), "--k: is -3", ()),
    # a folder where the report file is due: refused before the work (nothing kept in OUT)
    "report-a-folder": ("featured", _folder_at("report-dir"), ("image-db", "--report", "report-dir"),
                        "report-dir: is a folder", ()),
    # a map missing a held-out scan: refused as `sgprep evaluate` refuses it, unless --partial
    "object-embeddings-of-a-test-scan-empty": ("featured", _emptied("object_embeddings", "test"),
                                               ("object-retrieval",), "covers part of the held-out data", ()),
    "unknown-method": ("featured", None, ("nearest-neighbour",), "is not a method", ()),
    "unknown-temporal": ("featured", None, ("image-db", "--temporal", "later"), "--temporal", ()),
    "faiss-missing": ("featured", None, ("image-db",), "faiss: is not installed. pip install 'sgprep[baselines]'",
                      ("faiss",)),
}


@pytest.mark.parametrize("case", sorted(BASELINE_CASES))
def test_bad_baseline_runs(case: str, baseline_outs: dict[str, Path], tmp_path: Path):
    source, fault, args, text, missing = BASELINE_CASES[case]
    out = tmp_path / "out"
    shutil.copytree(baseline_outs[source], out)
    named = fault(out) if fault else None
    # the CLI in a subprocess; a module set to None in sys.modules cannot be imported, as if not installed
    start = f"import sys; sys.modules.update(dict.fromkeys({list(missing)!r})); from sgprep.cli import app; app()"
    result = subprocess.run([sys.executable, "-c", start, "baseline", *args, "--dataset", "3rscan", "--out", str(out)],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "COLUMNS": "400", "NO_COLOR": "1"})
    _no_traceback(result)
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and text in lines[0], lines
    assert named is None or str(named) in lines[0], lines
    assert not (out / "3rscan" / "evaluation").exists()  # nothing kept of a failed run


@pytest.mark.parametrize("fault", ["none", "object-embeddings-of-a-test-scan-empty"])
def test_baseline_partial_scores_what_is_there(fault: str, baseline_outs: dict[str, Path], tmp_path: Path):
    """--partial (as `sgprep evaluate --partial`): the map missing a test scan is scored and warned
    about with its coverage; the control, every held-out scan there, runs without a warning either way."""
    out = tmp_path / "out"
    shutil.copytree(baseline_outs["featured"], out)
    if fault != "none":
        _emptied("object_embeddings", "test")(out)
    for args in ((), ("--partial",)) if fault == "none" else (("--partial",),):
        result = _sgprep("baseline", "object-retrieval", "image-db", "--dataset", "3rscan", "--out", out, *args,
                         cwd=tmp_path)
        _no_traceback(result)
        assert result.returncode == 0, result.stderr[-3000:]
        warned = [line for line in result.stderr.splitlines() if line.startswith("warning: partial evaluation")]
        assert len(warned) == (fault != "none"), result.stderr
        assert fault == "none" or "scans have object_embeddings" in warned[0], warned


# -- `sgprep features` and what it reads: its inputs are `project`'s shards; its extra is `features` ------
def test_features_without_torch_names_the_features_extra(samples: Path, tmp_path: Path):
    start = "import sys; sys.modules['torch'] = None; from sgprep.cli import app; app()"
    result = subprocess.run([sys.executable, "-c", start, "features", "--dataset", "3rscan", "--root",
                             str(samples / "3rscan"), "--out", str(tmp_path / "out")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "COLUMNS": "400", "NO_COLOR": "1"})
    _no_traceback(result)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert "torch: is not installed." in lines[0] and "pip install 'sgprep[features]'" in lines[0], lines


@pytest.mark.parametrize("table,fault", [("patches", "truncated"), ("object_views", "missing"),
                                         ("patches", None)])
def test_features_on_a_damaged_project_shard_say_rerun_project(table: str, fault, baseline_outs, tmp_path: Path):
    """A damaged or missing ``patches``/``object_views`` shard fails its scan saying to rerun
    ``project``, never "a bug in sgprep"; control (None): the same run on intact shards succeeds."""
    from dinov2_files import save_official
    from sgprep.config import load_config
    from sgprep.features import extract

    out = tmp_path / "out"
    shutil.copytree(baseline_outs["projected"], out)
    scan = _first_shard(out, table, "val").stem.removeprefix("part-")
    if fault:
        F.FILE_FAULTS[fault](_first_shard(out, table, "val"))
    weights = save_official(tmp_path / "w" / "dinov2_vits14_pretrain.pth")
    cfg = load_config("3rscan", root=str(baseline_outs["projected"].parent / "root"), out=str(out), split="val", **{"features.backbone": "vits14", "features.block": 1, "features.crop_size": 28,
                                                                   "features.device": "cpu",
                                                                   "features.weights": str(weights)})
    _, results = extract.run(cfg)
    errors = {r["scan_id"]: r["report"]["error"] for r in results}
    if fault is None:
        assert not any(errors.values()), errors
        return
    assert f"{table}/part-{scan}.parquet" in errors[scan] and "rerun `sgprep project" in errors[scan], errors[scan]
    assert "bug" not in errors[scan]
    assert not any(e for s, e in errors.items() if s != scan), errors  # the other scans are unharmed
