"""Config ergonomics: partial --config files merge over the defaults, --set reaches every field,
`sgprep config` prints the effective YAML, and a bad value names where it came from."""

from __future__ import annotations

import yaml
from typer.testing import CliRunner

from sgprep.cli import app
from sgprep.config import Config, load_config, parse_sets


def _run(*args):
    return CliRunner().invoke(app, list(args))


def test_a_partial_config_overrides_only_what_it_names(tmp_path):
    (tmp_path / "mine.yaml").write_text("project:\n  top_k: 3\n  crop_levels: 2\n")
    cfg = load_config("3rscan", tmp_path / "mine.yaml")
    default = load_config("3rscan")
    assert (cfg.project.top_k, cfg.project.crop_levels) == (3, 2)
    assert cfg.model_dump(exclude={"project"}) == default.model_dump(exclude={"project"})
    assert cfg.project.patch_grid == default.project.patch_grid  # untouched fields of the section stay


def test_set_reaches_any_field_and_flags_win(tmp_path):
    cfg = load_config("3rscan", sets=parse_sets(["project.top_k=5", "project.resolution=[480, 270]",
                                                  "graphs.predicate_map=null", "jobs=2"]), jobs=3)
    assert cfg.project.top_k == 5 and cfg.project.resolution == (480, 270) and cfg.jobs == 3


def test_sgprep_config_prints_the_effective_yaml(tmp_path):
    (tmp_path / "mine.yaml").write_text("split: val\n")
    result = _run("config", "--dataset", "scannet", "--config", str(tmp_path / "mine.yaml"), "--set", "project.top_k=7")
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(result.stdout)
    assert data["split"] == "val" and data["project"]["top_k"] == 7 and data["dataset"] == "scannet"
    (tmp_path / "full.yaml").write_text(result.stdout)  # what it prints is a config that loads back the same
    assert load_config("scannet", tmp_path / "full.yaml") == Config.model_validate(data)


def test_a_bad_value_names_its_source_never_the_bundled_yaml(tmp_path):
    (tmp_path / "mine.yaml").write_text("project:\n  top_k: 0\n")
    from_file = _run("config", "--dataset", "3rscan", "--config", str(tmp_path / "mine.yaml"))
    assert from_file.exit_code == 2 and "mine.yaml" in from_file.output and "project.top_k" in from_file.output
    from_set = _run("config", "--dataset", "3rscan", "--set", "project.top_k=0")
    assert from_set.exit_code == 2 and "--set project.top_k=0" in from_set.output
    from_flag = _run("project", "--dataset", "3rscan", "--jobs", "0", "--out", str(tmp_path / "o"))
    assert from_flag.exit_code == 2 and "--jobs" in from_flag.output
    for result in (from_file, from_set, from_flag):
        assert "configs/3rscan.yaml" not in result.output
    other = _run("config", "--dataset", "3rscan", "--config", str(tmp_path / "x.yaml"))
    assert other.exit_code == 2 and "x.yaml" in other.output  # a missing file is named too
    (tmp_path / "wrong.yaml").write_text("dataset: scannet\n")
    wrong = _run("config", "--dataset", "3rscan", "--config", str(tmp_path / "wrong.yaml"))
    assert wrong.exit_code == 2 and "is a 'scannet' config" in wrong.output


def test_the_bundled_sample_is_found_from_any_directory(tmp_path, monkeypatch):
    import sgprep
    from conftest import SAMPLE
    from test_sample import assert_regenerates

    monkeypatch.chdir(tmp_path)  # no sample_data/ here
    result = _run("project", "--dataset", "scannet", "--out", str(tmp_path / "a"))
    assert result.exit_code == 0, result.output  # an editable install: the checkout's sample_data/
    # an installed package has no sample_data/ beside it: the sample is generated once into the cache
    # (3RScan's: the quicker of the two to render, and the same code path for both)
    monkeypatch.setattr(sgprep, "__file__", str(tmp_path / "site" / "sgprep" / "__init__.py"))
    monkeypatch.setenv("SGPREP_CACHE", str(tmp_path / "cache"))
    result = _run("project", "--dataset", "3rscan", "--out", str(tmp_path / "b"))
    assert result.exit_code == 0, result.output
    assert "generating the bundled sample" in result.output
    assert_regenerates(next((tmp_path / "cache").glob("sample-3rscan-*")), SAMPLE / "3rscan", "3rscan")
    again = _run("project", "--dataset", "3rscan", "--out", str(tmp_path / "b"))
    assert again.exit_code == 0 and "generating" not in again.output


def test_progress_totals_are_known_up_front_with_any_jobs(tmp_path):
    from sgprep.cli.common import frame_counts
    from sgprep.datasets import select_scans

    from sgprep.cli.common import run_config

    cfg = run_config("3rscan", None, ["project.frame_step=2"], out=str(tmp_path / "o"))
    counts = frame_counts(cfg, select_scans(cfg)[1])
    assert len(counts) == 6 and all(n == 6 for n in counts.values())  # 12 frames, every second one
    for jobs in ("1", "2"):
        result = _run("project", "--dataset", "3rscan", "--out", str(tmp_path / jobs), "--jobs", jobs,
                      "--set", "project.frame_step=2")
        assert result.exit_code == 0, result.output
        assert "projecting 3rscan, this run: 6 scans computed (0 failed), 36 frames in" in result.output


def test_frame_counting_runs_inside_each_scans_error_handling(tmp_path, monkeypatch):
    """A scan whose frame listing raises anything (a RuntimeError, as zipfile does for an encrypted
    member) counts 0 frames, and fails in the run with its reason; the run goes on (issue 28 §3)."""
    from sgprep.cli.common import frame_counts, run_config
    from sgprep.datasets import select_scans
    from sgprep.datasets.rscan import RScanScan

    cfg = run_config("3rscan", None, [], out=str(tmp_path / "o"))
    scans, real = select_scans(cfg)[1], RScanScan.frame_indices

    def listing(scan):
        if scan.scan_id == scans[0]:
            raise RuntimeError("File is encrypted, password required for extraction")
        return real(scan)

    monkeypatch.setattr(RScanScan, "frame_indices", listing)
    counts = frame_counts(cfg, scans)
    assert counts[scans[0]] == 0 and all(counts[s] == 12 for s in scans[1:])
