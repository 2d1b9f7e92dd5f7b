"""OUT is the one source of truth (docs/architecture.md, issue 28 §1-§2): every stage after
``project`` reads the dataset root and the upstream settings from OUT's manifest. A flag may restate
a recorded value; one that contradicts it is refused in one line naming both values (exit 2),
unless ``--force`` where the stage itself makes the value, which replaces the outputs made with the
old one. The root is recorded absolute, so ``report`` and ``viz`` work from any directory, and a
stage whose upstream never ran says so (exit 2)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import load_config, parse_sets
from sgprep.datasets import open_dataset
from sgprep.errors import DataError
from sgprep.sample import write_rscan

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "3rscan"


def sgprep(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_line(result) -> str:
    """The one error line of a refused run (a note said before it, such as train-minimal's backbone
    read from --weights, is not an error line)."""
    lines = [line for line in result.output.splitlines() if line.strip() and not line.startswith("note:")]
    assert result.exit_code == 2 and len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]


def listed(out: Path) -> set[Path]:
    """Every shard the manifest lists, of any stage."""
    return {out / s["path"] for section in manifest(out).values() if isinstance(section, dict) and "scans" in section
            for e in section["scans"].values() for s in e["shards"].values()}


@pytest.fixture(scope="module")
def projected(tmp_path_factory) -> Path:
    """``project --root MYDATA --out out``, the root given relative from the folder holding both;
    OTHER: a second dataset, of other scans."""
    top = tmp_path_factory.mktemp("truth")
    write_rscan(top / "MYDATA", rooms=2, rescans=0, frames=3, seed=11, detail=2.0)
    write_rscan(top / "OTHER", rooms=1, rescans=0, frames=2, seed=12, detail=2.0)
    here = Path.cwd()
    try:
        os.chdir(top)
        result = sgprep("project", "--dataset", "3rscan", "--root", "MYDATA", "--out", "out")
    finally:
        os.chdir(here)
    assert result.exit_code == 0, result.output
    return top


@pytest.fixture
def out(projected, tmp_path, monkeypatch) -> Path:
    """A copy of the projected OUT, the working directory elsewhere (not where the root was typed)."""
    copy = Path(shutil.copytree(projected / "out", tmp_path / "out"))
    monkeypatch.chdir(tmp_path)
    return copy


def test_the_root_is_recorded_absolute(projected, out):
    assert manifest(out)["project"]["config"]["root"] == str((projected / "MYDATA").resolve())


# -- graphs --------------------------------------------------------------------------------------

def test_graphs_reads_the_root_and_keeps_the_splits_of_out(projected, out):
    """§1: `graphs --out out` after `project --root MYDATA --out out` builds MYDATA's graphs."""
    splits = manifest(out)["splits"]
    result = sgprep("graphs", "--out", out)
    assert result.exit_code == 0, result.output
    mine = set(open_dataset("3rscan", projected / "MYDATA").scan_ids())
    assert set(manifest(out)["graphs"]["scans"]) == mine
    assert manifest(out)["splits"] == splits
    # control: the bundled sample, which graphs used to build, has other scans
    assert not mine & set(open_dataset("3rscan", SAMPLE).scan_ids())


def test_graphs_refuses_a_root_that_contradicts_out_even_with_force(projected, out):
    before = (out / "manifest.json").read_bytes()
    for force in ((), ("--force",)):
        line = one_line(sgprep("graphs", "--out", out, "--root", projected / "OTHER", *force))
        assert str((projected / "OTHER").resolve()) in line and str((projected / "MYDATA").resolve()) in line
        assert "sgprep project" in line  # the stage that made it is the one to change it
    assert (out / "manifest.json").read_bytes() == before
    # restating it, spelled another way, is accepted
    result = sgprep("graphs", "--out", out, "--root", (projected / "MYDATA" / ".." / "MYDATA"))
    assert result.exit_code == 0, result.output


def test_graphs_own_setting_is_refused_then_replaced_with_force(out):
    assert sgprep("graphs", "--out", out).exit_code == 0
    line = one_line(sgprep("graphs", "--out", out, "--set", "graphs.min_points=7"))
    assert "graphs.min_points" in line and "7" in line and "50" in line and "--force" in line
    assert sgprep("graphs", "--out", out, "--set", "graphs.min_points=50").exit_code == 0  # restated
    result = sgprep("graphs", "--out", out, "--set", "graphs.min_points=7", "--force")
    assert result.exit_code == 0, result.output
    assert manifest(out)["graphs"]["config"]["graphs"]["min_points"] == 7
    assert sgprep("graphs", "--out", out).exit_code == 0  # the new value is now OUT's
    assert manifest(out)["graphs"]["config"]["graphs"]["min_points"] == 7


# -- project -------------------------------------------------------------------------------------

def test_project_with_another_root_is_refused_then_replaced_with_force(projected, out):
    assert sgprep("graphs", "--out", out).exit_code == 0
    shards = set((out / "3rscan").rglob("*.parquet"))
    line = one_line(sgprep("project", "-d", "3rscan", "--out", out, "--root", projected / "OTHER"))
    assert str((projected / "OTHER").resolve()) in line and str((projected / "MYDATA").resolve()) in line
    assert set((out / "3rscan").rglob("*.parquet")) == shards  # nothing deleted
    assert sgprep("project", "-d", "3rscan", "--out", out).exit_code == 0  # no --root: OUT's, kept
    result = sgprep("project", "-d", "3rscan", "--out", out, "--root", projected / "OTHER", "--force")
    assert result.exit_code == 0, result.output
    assert set(manifest(out)["project"]["scans"]) == set(open_dataset("3rscan", projected / "OTHER").scan_ids())
    assert "graphs" not in manifest(out)  # made from the old root: replaced
    assert listed(out) == set((out / "3rscan").rglob("*.parquet"))


def test_project_resumes_with_its_recorded_settings(out):
    """A rerun without flags goes on with the settings OUT records, not the bundled defaults."""
    assert sgprep("project", "-d", "3rscan", "--out", out, "--set", "project.top_k=2", "--force").exit_code == 0
    result = sgprep("project", "-d", "3rscan", "--out", out)
    assert result.exit_code == 0 and "complete already and kept" in result.output, result.output
    line = one_line(sgprep("project", "-d", "3rscan", "--out", out, "--set", "project.top_k=10"))
    assert "project.top_k" in line and "10" in line and "2" in line


# -- report and viz --------------------------------------------------------------------------------

def test_report_and_viz_work_from_another_directory(out):
    """The root was typed relative, from another folder than this test's working directory."""
    result = sgprep("report", out)
    assert result.exit_code == 0, result.output
    scan = next(iter(manifest(out)["project"]["scans"]))
    result = sgprep("viz", "frame", "-d", "3rscan", "--scan", scan, "--out", out, "--to", out.parent / "viz")
    assert result.exit_code == 0, result.output


def test_viz_refuses_a_contradicting_root_and_accepts_a_restating_one(projected, out):
    scan = next(iter(manifest(out)["project"]["scans"]))
    args = ("viz", "frame", "-d", "3rscan", "--scan", scan, "--out", out, "--to", out.parent / "viz")
    line = one_line(sgprep(*args, "--root", projected / "OTHER"))
    assert str((projected / "OTHER").resolve()) in line and str((projected / "MYDATA").resolve()) in line
    assert sgprep(*args, "--root", projected / "MYDATA").exit_code == 0


# -- features ------------------------------------------------------------------------------------

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from dinov2_files import save_official  # noqa: E402
from sgprep.features import extract  # noqa: E402
from sgprep.features.images import crop_inputs  # noqa: E402

SMOKE = ["features.backbone=vits14", "features.block=1", "features.crop_size=56", "features.device=cpu"]
#: project's settings of the §2 reproduction, and the flags that restate them
PROJECT = ("--resolution", "480x270", "--set", "project.top_k=2", "--set", "project.crop_levels=2")
RESTATED = ("--set", "project.resolution=[480, 270]", "--set", "project.top_k=2", "--set", "project.crop_levels=2")


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return save_official(tmp_path_factory.mktemp("w") / "dinov2_vits14_pretrain.pth")


def features(out: Path, weights: Path, *args):
    return sgprep("features", "-d", "3rscan", "--out", out, "--weights", weights, *(a for s in SMOKE for a in ("--set", s)),
                  *args)


@pytest.fixture(scope="module")
def at_480(projected, tmp_path_factory) -> Path:
    """§2: ``project --resolution 480x270`` (top_k 2, 2 crop levels) of MYDATA."""
    out = tmp_path_factory.mktemp("at480") / "out"
    result = sgprep("project", "-d", "3rscan", "--root", projected / "MYDATA", "--out", out, *PROJECT)
    assert result.exit_code == 0, result.output
    return out


def _embeddings(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "3rscan" / "object_embeddings").glob("*.parquet"))}


@pytest.mark.parametrize("levels", [False, True])
def test_features_crops_at_the_recorded_resolution(projected, at_480, weights, tmp_path, levels):
    """§2: `features --root B --out O --weights W` (as docs/features.md shows it) after `project
    --resolution 480x270` cuts the crops that repeating project's flags cuts; with the crop levels
    kept, as many levels as project made."""
    plain, restated = (Path(shutil.copytree(at_480, tmp_path / name)) for name in ("plain", "restated"))
    keep = ("--set", f"features.keep_levels={str(levels).lower()}")
    done = features(plain, weights, "--root", projected / "MYDATA", *keep)
    assert done.exit_code == 0 and "(0 failed)" in done.output, done.output
    again = features(restated, weights, *keep, *RESTATED)
    assert again.exit_code == 0, again.output
    assert _embeddings(plain) and _embeddings(plain) == _embeddings(restated)
    assert manifest(plain)["dinov2"]["config"]["project"] == manifest(plain)["project"]["config"]["project"]
    if levels:
        kept = pq.read_table(next((plain / "3rscan" / "object_embeddings").glob("*.parquet"))).column("levels")
        assert len(kept[0][0]) == 2 * 384  # 2 crop levels of ViT-S/14's CLS
    # control: the crop boxes scaled by the colour's own size (what features did) cut another region
    row = pq.read_table(next((plain / "3rscan" / "object_views").glob("*.parquet"))).to_pylist()[0]
    view = row["views"][0]
    scan = open_dataset("3rscan", manifest(plain)["project"]["config"]["root"]).scan(row["scan_id"])
    rgb = next(f for f in scan.frames() if f.index == view["frame_idx"]).color()
    h, w = rgb.shape[:2]
    right = crop_inputs(rgb, view["crops"], (w / 480, h / 270), True, 56, (0.5,) * 3, (0.5,) * 3)
    wrong = crop_inputs(rgb, view["crops"], (1.0, 1.0), True, 56, (0.5,) * 3, (0.5,) * 3)
    assert not np.array_equal(right, wrong)


def test_features_refuses_project_settings_that_contradict_out_even_with_force(at_480, weights, tmp_path):
    out = Path(shutil.copytree(at_480, tmp_path / "o"))
    for force in ((), ("--force",)):
        line = one_line(features(out, weights, "--set", "project.resolution=[640, 360]", *force))
        assert "project.resolution" in line and "[640, 360]" in line and "[480, 270]" in line
    assert "dinov2" not in manifest(out)
    # the Python API meets the same rule: a config of other project settings is refused
    cfg = load_config("3rscan", out=str(out), root=manifest(out)["project"]["config"]["root"],
                      sets={**parse_sets(SMOKE), "features.weights": str(weights)})
    with pytest.raises(DataError, match="project.resolution"):
        extract.run(cfg)


def test_features_own_setting_is_refused_then_replaced_with_force(at_480, weights, tmp_path):
    out = Path(shutil.copytree(at_480, tmp_path / "o"))
    assert features(out, weights).exit_code == 0
    line = one_line(features(out, weights, "--set", "features.crop_size=28"))
    assert "features.crop_size" in line and "28" in line and "56" in line
    result = features(out, weights, "--set", "features.crop_size=28", "--force")
    assert result.exit_code == 0, result.output
    assert manifest(out)["dinov2"]["config"]["features"]["crop_size"] == 28
    assert listed(out) == set((out / "3rscan").rglob("*.parquet"))


def test_features_without_project_says_so_and_exits_2(weights, tmp_path):
    line = one_line(features(tmp_path / "new", weights))
    assert "records no `project` run of 3rscan" in line and "sgprep project" in line


def test_features_with_no_projected_scan_of_the_split_says_so(at_480, weights, tmp_path):
    out = Path(shutil.copytree(at_480, tmp_path / "o"))
    data = json.loads((out / "manifest.json").read_text())
    for entry in data["datasets"]["3rscan"]["project"]["scans"].values():
        entry["report"]["error"] = "failed"
    (out / "manifest.json").write_text(json.dumps(data))
    assert "that `project` wrote without error" in one_line(features(out, weights))


def test_the_readme_journey_gives_root_once(projected, weights, tmp_path):
    """project --root X --out O; graphs --out O; features --out O --weights W; train-minimal resumes."""
    out = tmp_path / "o"
    assert sgprep("project", "-d", "3rscan", "--root", projected / "MYDATA", "--out", out, *PROJECT).exit_code == 0
    assert sgprep("graphs", "--out", out).exit_code == 0
    result = features(out, weights)
    assert result.exit_code == 0 and "2 scans computed (0 failed)" in result.output, result.output
    # train-minimal resumes it without project's --set flags: every stage keeps what is complete
    result = sgprep("train-minimal", "--features", "dinov2", "--out", out, "--weights", weights, "--epochs", "1",
                    *(a for s in SMOKE for a in ("--set", s)))
    assert result.exit_code == 0, result.output
    assert result.output.count("0 scans computed (0 failed)") == 3, result.output  # project, graphs, features


def test_train_minimal_refuses_a_contradicting_project_setting(at_480, weights, tmp_path):
    out = Path(shutil.copytree(at_480, tmp_path / "o"))
    line = one_line(sgprep("train-minimal", "--features", "dinov2", "--out", out, "--weights", weights, "--epochs", "1",
                           "--set", "project.top_k=10"))
    assert "project.top_k" in line and "10" in line and "2" in line and "--force" in line
    assert set(manifest(out)) == {"splits", "project"}  # nothing ran
