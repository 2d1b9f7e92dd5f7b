"""End to end: generate 12 rooms → project → graphs → train-minimal, and what it must reach."""

import json

import pytest

pytest.importorskip("torch")

from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402
from sgprep.sample import write_rscan  # noqa: E402
from sgprep.train.settings import TrainSettings
from sgprep.train.trainer import train  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    write_rscan(tmp / "data", rooms=12, rescans=1, frames=6, seed=3, detail=2.0)
    result = CliRunner().invoke(app, ["train-minimal", "--root", str(tmp / "data"), "--out", str(tmp / "out")])
    assert result.exit_code == 0, result.output
    return tmp, json.loads((tmp / "out" / "3rscan" / "train" / "report.json").read_text())


def test_retrieval_report_has_honest_reference_rows(trained):
    _, report = trained
    for scenario in ("static", "temporal"):
        rows = report["retrieval"][scenario]
        assert rows and all(r["queries"] > 20 for r in rows.values())
        for name, row in rows.items():
            constant = report["reference"]["constant"][scenario][name]
            oracle = report["reference"]["semantic_oracle"][scenario][name]
            assert all(constant[f"R@{k}"] <= constant[f"chance_R@{k}"] for k in (1, 3, 5))  # the control fails
            assert oracle["chance_R@1"] <= oracle["R@1"] <= 1.0
            assert row["R@1"] >= row["chance_R@1"], (scenario, name, row)
    assert report["loss"][-1] < report["loss"][0]


def test_seeded_runs_reproduce_and_modalities_switch(trained):
    tmp, _ = trained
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

    tmp, report = trained
    out = tmp / "out"
    scans = sorted(p.stem[5:] for p in (out / "3rscan" / "object_view_features").glob("part-*.parquet"))
    graphs = load_graphs(out, "3rscan", scans[:2], view_features=out / "3rscan" / "object_view_features")
    for g in graphs.values():
        assert g["I"].shape == (len(g["ids"]), 48)
        seen = [oid for oid, views in g["views"].items() if views]
        rows = [list(g["ids"]).index(o) for o in seen]
        assert (g["I"][rows].sum(1) > 0).all()
    assert report["settings"]["modalities"] == "PIASR"
