"""End to end: `sgprep train-minimal` with no dataset generates its 12-room set, projects it, builds
graphs and trains; the numbers it must reach, each beside a control that must fail."""

import json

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


def test_first_run_learns_well_above_chance(trained):
    _, _, report = trained
    for scenario in ("static", "temporal"):
        rows = report["retrieval"][scenario]
        assert "N10" in rows and rows["N10"]["queries"] >= 80, rows  # 5 test rooms × 3 scans × 6 frames
        for name, row in rows.items():
            constant = report["reference"]["constant"][scenario][name]
            assert all(constant[f"R@{k}"] <= constant[f"chance_R@{k}"] for k in (1, 3, 5))  # the control fails
        row, oracle = rows["N10"], report["reference"]["semantic_oracle"][scenario]["N10"]
        assert row["R@1"] >= 2 * row["chance_R@1"], (scenario, row)
        assert oracle["chance_R@1"] < oracle["R@1"] < 1.0, (scenario, oracle)
    assert report["loss"][-1] < report["loss"][0]


def test_a_second_run_reuses_the_generated_set(trained):
    tmp, env, _ = trained
    result = CliRunner().invoke(app, ["train-minimal", "--out", str(tmp / "out"), "--epochs", "1",
                                      "--report", str(tmp / "again.json")], env=env)
    assert result.exit_code == 0, result.output
    assert "generated on an earlier run" in result.output and "first use" not in result.output


def test_seeded_runs_reproduce_and_modalities_switch(trained):
    tmp, _, _ = trained
    a = train(tmp / "out", "3rscan", TrainSettings(epochs=2, seed=4))
    b = train(tmp / "out", "3rscan", TrainSettings(epochs=2, seed=4))
    timing = "retrieval_ms_per_query"  # a measurement, not a result
    assert {k: v for k, v in a.items() if k != timing} == {k: v for k, v in b.items() if k != timing}
    only_points = train(tmp / "out", "3rscan", TrainSettings(epochs=1, modalities="P"))
    assert only_points["retrieval"]["static"].keys() == a["retrieval"]["static"].keys()
    assert [r["queries"] for r in only_points["retrieval"]["static"].values()] == \
        [r["queries"] for r in a["retrieval"]["static"].values()]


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
