"""End to end: `sgprep train-minimal` with no dataset generates its 12-room set, projects it, builds
graphs and trains; the numbers it must reach, each beside a control that must fail."""

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402
from sgprep.train.settings import TrainSettings  # noqa: E402
from sgprep.train.trainer import train  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    env = {"SGPREP_CACHE": str(tmp / "cache")}
    result = CliRunner().invoke(app, ["train-minimal", "--out", str(tmp / "out")], env=env)
    assert result.exit_code == 0, result.output
    assert "synthetic 3rscan set of 12 rooms" in result.output
    return tmp, env, json.loads((tmp / "out" / "3rscan" / "train" / "report.json").read_text())


#: How far the trained model's test R@1 at N = 10 must beat the better untrained reference row.
MARGIN = 0.10


def test_first_run_learns_beyond_the_untrained_references(trained):
    _, _, report = trained
    # the default maps use images (I): static rows would see their own query frames, so none
    assert "static_omitted" in report and report["scenarios"] == ["temporal"]
    rows = report["retrieval"]["test"]["temporal"]
    assert "N10" in rows and rows["N10"]["queries"] >= 80, rows  # 5 test rooms × 3 scans × 6 frames
    for name, row in rows.items():
        tie = report["reference"]["tie_rule_control"]["test"]["temporal"][name]
        assert all(tie[f"R@{k}"] <= tie[f"chance_R@{k}"] for k in (1, 3, 5))  # the control fails
    row, oracle = rows["N10"], report["reference"]["semantic_oracle"]["test"]["temporal"]["N10"]
    untrained = {name: report["reference"][name]["test"]["temporal"]["N10"]["R@1"]
                 for name in ("untrained_model", "raw_descriptor_matcher")}
    assert row["R@1"] >= round(max(untrained.values()) + MARGIN, 6), (row, untrained)
    assert oracle["chance_R@1"] < oracle["R@1"] < 1.0, oracle
    assert report["loss"][-1] < report["loss"][0]


def test_a_second_run_reuses_the_generated_set(trained):
    tmp, env, _ = trained
    result = CliRunner().invoke(app, ["train-minimal", "--out", str(tmp / "out"), "--epochs", "1",
                                      "--report", str(tmp / "again.json")], env=env)
    assert result.exit_code == 0, result.output
    # OUT records the generated set as its root: the rerun reads it from there, generates nothing and
    # keeps every stage's outputs
    assert "first use" not in result.output and "generating" not in result.output, result.output
    assert "projecting, this run: 0 scans computed" in result.output, result.output


def test_a_symbolic_link_at_the_report_or_checkpoint_is_refused_before_training(tmp_path):
    from sgprep.errors import DataError, OutputError

    victim, report = tmp_path / "VICTIM", tmp_path / "train" / "report.json"
    victim.write_text("not sgprep's")
    report.parent.mkdir()
    for link in (report, report.with_suffix(".pt")):
        link.symlink_to(victim)
        with pytest.raises(OutputError, match=f"{link}: is a symbolic link"):
            train(tmp_path / "out", "3rscan", TrainSettings(epochs=1), report)
        link.unlink()
    assert victim.read_text() == "not sgprep's"
    with pytest.raises(DataError, match="manifest.json: is missing"):  # the control: without a link it
        train(tmp_path / "out", "3rscan", TrainSettings(epochs=1), report)  # gets to reading OUT (empty here)


def test_seeded_runs_reproduce_on_any_thread_count_and_modalities_switch(trained):
    import torch

    tmp, _, _ = trained
    timing = "retrieval_ms_per_query"  # a measurement, not a result
    reports = []
    for threads, seed in ((1, 4), (2, 4), (2, 5)):
        torch.set_num_threads(threads)  # the caller's thread count must not matter
        report = train(tmp / "out", "3rscan", TrainSettings(epochs=2, seed=seed))
        reports.append({k: v for k, v in report.items() if k != timing})
    assert reports[0] == reports[1]
    assert reports[2]["loss"] != reports[0]["loss"]  # a control: another seed is another run
    only_points = train(tmp / "out", "3rscan", TrainSettings(epochs=1, modalities="P"))
    a = reports[0]
    assert "static" in only_points["retrieval"]["test"] and "static" not in a["retrieval"]["test"]  # P: no images
    assert [r["queries"] for r in only_points["retrieval"]["test"]["temporal"].values()] == \
        [r["queries"] for r in a["retrieval"]["test"]["temporal"].values()]


def test_view_features_feed_the_image_modality(trained):
    from sgprep.train.index import load_graphs

    tmp, _, report = trained
    out = tmp / "out"
    scans = sorted(p.stem[5:] for p in (out / "3rscan" / "object_view_features").glob("part-*.parquet"))
    graphs = load_graphs(out, "3rscan", scans[:2], view_features=out / "3rscan" / "object_view_features")
    for g in graphs.values():
        assert g["I"].shape == (len(g["ids"]), 48)
        seen = [oid for oid, views in g["views"].items() if views]
        rows = [list(g["ids"]).index(o) for o in seen]
        assert (g["I"][rows].sum(1) > 0).all()
    assert report["settings"]["modalities"] == "PIASR"


def _altered(tmp, name: str, table: str, edit):
    """A copy of the trained OUT whose ``table`` shards ``edit(tables, rng)`` rewrote (a list of
    (path, Arrow table) in, the new tables out, in order)."""
    import shutil

    import numpy as np
    import pyarrow.parquet as pq

    copy = Path(shutil.copytree(tmp / "out", tmp / name))
    parts = sorted((copy / "3rscan" / table).glob("part-*.parquet"))
    for part, new in zip(parts, edit([(p, pq.read_table(p)) for p in parts], np.random.default_rng(0))):
        pq.write_table(new, part)
    return copy


def _noise(tables, rng):
    """Patch features replaced by uniform noise of the same shape: decoupled from what they show."""
    import pyarrow as pa

    out = []
    for _, t in tables:
        i = t.schema.get_field_index("features")
        noise = rng.random((t.num_rows, len(t.column("features")[0])), dtype="float32")
        out.append(t.set_column(i, t.schema.field(i), pa.array(noise.tolist(), t.schema.field(i).type)))
    return out


def _shuffled_labels(train_scans):
    """The training frames' patch labels permuted across the frames of every training scan."""
    def edit(tables, rng):
        import pyarrow as pa

        train = [k for k, (path, _) in enumerate(tables) if path.stem[5:] in train_scans]
        out = [t for _, t in tables]
        for name in ("labels", "labels_reference"):
            pool = [v for k in train for v in tables[k][1].column(name).to_pylist()]
            pool = [pool[i] for i in rng.permutation(len(pool))]
            for k in train:
                i, rows = out[k].schema.get_field_index(name), out[k].num_rows
                out[k] = out[k].set_column(i, out[k].schema.field(i), pa.array(pool[:rows], out[k].schema.field(i).type))
                pool = pool[rows:]
        return out
    return edit


@pytest.mark.parametrize("control", ["features-decoupled-from-labels", "shuffled-labels"])
def test_controls_that_must_not_learn(trained, control):
    """What the learning bar must catch: a model trained as the real one on features that carry no
    information, or on labels that point at the wrong objects, stays under the bar."""
    from sgprep.train.index import ShardIndex

    tmp, _, real = trained
    if control == "features-decoupled-from-labels":
        out = _altered(tmp, control, "patch_features", _noise)
    else:
        train_scans = set(ShardIndex(tmp / "out", "3rscan").split_scans("train"))
        out = _altered(tmp, control, "patches", _shuffled_labels(train_scans))
    report = train(out, "3rscan", TrainSettings(**real["settings"]))
    row = report["retrieval"]["test"]["temporal"]["N10"]
    untrained = max(report["reference"][name]["test"]["temporal"]["N10"]["R@1"]
                    for name in ("untrained_model", "raw_descriptor_matcher"))
    assert row["R@1"] < untrained + MARGIN, (control, row, untrained)
