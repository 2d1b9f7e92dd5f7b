"""The trained model's row in the paper's table, end to end (issue 30): project → graphs → features →
train-minimal --with-baselines on a small generated set prints, on stdout and within 100 columns,
the model's row beside image-db, object-retrieval and chance; its exported embeddings given to
`sgprep evaluate` reproduce its own numbers exactly (control: a perturbed export does not); a
rerun keeps the trained model (control: other settings retrain)."""

import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402

SETS = ["features.block=1", "features.crop_size=28", "features.device=cpu"]
MODEL = "train-minimal P+I+A+S+R"


def _run(*args):
    result = CliRunner().invoke(app, [*args, *(a for s in SETS for a in ("--set", s))])
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """The README's sequence on 8 rooms × (1 + 1 rescan) × 2 frames, 5 rooms held out, a random-init
    2-block ViT-S/14 (tests/dinov2_files.py); train-minimal names no backbone: its weights say it."""
    from dinov2_files import save_official
    from sgprep.sample import write_rscan

    top = tmp_path_factory.mktemp("model-row")
    raw, out = top / "raw", top / "out"
    write_rscan(raw, rooms=8, rescans=1, frames=2, seed=5, detail=2.0, validation=5)
    weights = save_official(top / "w" / "dinov2_vits14_pretrain.pth")
    where = ["--dataset", "3rscan", "--root", str(raw), "--out", str(out)]
    _run("project", *where)
    _run("graphs", *where)
    _run("features", *where, "--weights", str(weights), "--set", "features.backbone=vits14")
    train = ["train-minimal", *where, "--features", "dinov2", "--weights", str(weights), "--epochs", "2"]
    result = _run(*train, "--with-baselines")
    return out, train, result, json.loads((out / "3rscan" / "train" / "report.json").read_text())


def test_the_sequence_prints_the_model_row_beside_the_baselines_on_stdout(sequence):
    _, _, result, report = sequence
    rows = {line.split("│")[1].strip() for line in result.stdout.splitlines() if line.count("│") > 2}
    assert {MODEL, "image-db", "object-retrieval", "chance"} <= rows, result.stdout
    assert max(len(line) for line in result.stdout.splitlines()) <= 100, result.stdout
    assert "static: sgprep's own row, not in the paper" in result.stdout  # the ±10-frame window row, marked
    assert re.search(r"image-db +│ [\d.]+/[\d.]+/[\d.]+ \*", result.stdout), result.stdout
    assert MODEL not in result.stderr and "│" not in result.stderr  # results on stdout, progress on stderr
    assert "holds DINOv2 vits14 weights" in result.stderr and "backbone vits14" in result.stderr
    epochs = re.findall(r"epoch (\d)/2: loss [\d.]+(, val R@1 [\d.]+)?", result.stderr)
    assert [e[0] for e in epochs] == ["1", "2"] and len(report["loss"]) == len(report["epoch_R@1"]) == 2
    methods = json.loads((sequence[0] / "3rscan" / "evaluation" / "methods.json").read_text())
    assert set(methods["methods"]) == {MODEL, "image-db", "object-retrieval"}


def _evaluate(out, patches, nodes, report):
    result = CliRunner().invoke(app, ["evaluate", "--dataset", "3rscan", "--out", str(out), "--patches", str(patches),
                                      "--nodes", str(nodes), "--report", str(report)])
    assert result.exit_code == 0, result.output
    return json.loads(report.read_text())


SAME = ("retrieval", "coverage", "unlabelled", "storage_mb_per_scene", "scenarios", "static_omitted")


def test_exported_embeddings_reproduce_train_minimals_numbers_exactly(sequence, tmp_path):
    out, _, _, report = sequence
    folder = out / "3rscan"
    again = _evaluate(out, folder / "model_patch_embeddings", folder / "model_node_embeddings", tmp_path / "e.json")
    assert report["retrieval"]["test"] and {k: again[k] for k in SAME} == {k: report[k] for k in SAME}
    for name in ("semantic_oracle", "tie_rule_control"):
        assert again["reference"][name] == report["reference"][name]
    # control: the same export with each frame's patch embeddings negated is not the model's numbers
    table = pq.read_table(folder / "model_patch_embeddings")
    flipped = [(-np.asarray(e, np.float32)).tolist() for e in table.column("embeddings").to_pylist()]
    pq.write_table(table.set_column(2, "embeddings", __import__("pyarrow").array(
        flipped, table.schema.field("embeddings").type)), tmp_path / "flipped.parquet")
    changed = _evaluate(out, tmp_path / "flipped.parquet", folder / "model_node_embeddings", tmp_path / "c.json")
    assert changed["retrieval"] != report["retrieval"]


def test_storage_is_the_mean_over_the_test_scans_not_every_scan_embedded(sequence):
    out, _, _, report = sequence
    manifest = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]
    nodes = pq.read_table(out / "3rscan" / "model_node_embeddings").to_pylist()
    size = {s: 4 * sum(len(r["embedding"]) for r in nodes if r["scan_id"] == s) for s in {r["scan_id"] for r in nodes}}
    test = manifest["splits"]["test"]
    assert report["storage_mb_per_scene"] == round(np.mean([size[s] for s in test]) / 1e6, 6)
    assert set(manifest["train"]["scans"]) == set(manifest["splits"]["val"]) | set(test)  # recorded, held out only
    assert round(np.mean(list(size.values())) / 1e6, 6) != report["storage_mb_per_scene"]  # control: not val + test


def test_json_reports_round_their_floats(sequence):
    out, *_ = sequence
    for path in (out / "3rscan" / "train" / "report.json", out / "3rscan" / "evaluation" / "methods.json"):
        decimals = [len(m) for m in re.findall(r"\d\.(\d+)(?![\d.e])", path.read_text())]
        assert decimals and max(decimals) <= 6, path


def test_a_rerun_keeps_the_trained_model_and_other_settings_retrain(sequence, tmp_path):
    out, train, _, report = sequence
    kept = _run(*train)
    assert "is complete" in kept.stderr and "epoch 1/2" not in kept.stderr
    assert json.loads((out / "3rscan" / "train" / "report.json").read_text()) == report
    other = _run(*train[:-1], "1")  # --epochs 1: another model
    assert "epoch 1/1" in other.stderr and "replacing the trained model of other settings" in other.stderr
    assert len(json.loads((out / "3rscan" / "train" / "report.json").read_text())["loss"]) == 1


def test_the_report_shows_training_features_and_the_methods_table(sequence):
    pytest.importorskip("matplotlib")
    from sgprep.viz.report import write_report

    out, _, _, report = sequence
    index = write_report(out).read_text()
    page = (out / "report" / "3rscan" / "training.html").read_text()
    assert (out / "report" / "3rscan" / "training.png").stat().st_size > 1000 and "training.png" in page
    manifest = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]
    assert manifest["train"]["checkpoint"]["sha256"] in page and "modalities" in page and "PIASR" in page
    meta = json.loads(pq.read_schema(next((out / "3rscan" / "patch_tokens").glob("*.parquet"))).metadata[b"sgprep"])
    assert meta["weights_sha256"] in index and "vits14" in index and "value" in index  # the features summary
    assert "3rscan/training.html" in index and MODEL in index  # the link, and the methods table's model row
    assert "class='warn'" in index or "never visible" not in index  # warnings amber, not the failures' red
    assert "<span class='bad'>objects never visible" not in index


def test_help_says_what_happens_without_root():
    result = CliRunner().invoke(app, ["train-minimal", "--help"], env={"COLUMNS": "200"})
    assert "synthetic 12-room set" in result.output and "sample_data" not in result.output
