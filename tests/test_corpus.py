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
    Case("table-folder-unwritable", "3rscan", NO_FAULT, check=None, project=2, names="patches", unprivileged=True,
         out_fault=lambda o, r: (o / "3rscan" / "patches").mkdir(parents=True, mode=0o500)),
]


def _shard_cases(tables: tuple[str, ...]) -> list[Case]:
    """Every kind of damage to a listed shard, for a table of each stage."""
    return [Case(f"shard-{table}-{kind}", "3rscan", NO_FAULT, check=None, graphs=0, setup=("project", "graphs"),
                 out_fault=lambda o, r, table=table, fault=fault: fault(F.shard(o, table)), names=f"{table}/part-",
                 report=1, pack=1) for table in tables for kind, fault in F.FILE_FAULTS.items()]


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


CASES = (RSCAN + SCANNET + _file_cases("3rscan", RSCAN_FILES) + _file_cases("scannet", SCANNET_FILES) + OUT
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


WEIGHT_CASES = {  # case → (fault applied to a good vits14 checkpoint, extra args, text stderr must hold)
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

    fault, args, text = WEIGHT_CASES[case]
    weights = save_official(tmp_path / "w" / "dinov2_vits14_pretrain.pth")
    fault(weights)
    given = () if "--no-weights" in args else ("--weights", weights)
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


BASELINE_CASES = {  # case → (OUT, fault of a copy of it (returns the file to name), args, text, modules not installed)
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
