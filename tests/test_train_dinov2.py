"""`sgprep train-minimal --features dinov2` on the 12-room set with a random-init 2-block ViT-S/14
(block 1's value facet: the tokens still carry the pixels): it must clear 2× chance at N = 10 and
the untrained reference rows by tests/test_train.py's margin; the control, every frame's tokens
replaced by another room's, must not clear that margin."""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from typer.testing import CliRunner  # noqa: E402

from dinov2_files import save_official  # noqa: E402
from sgprep.cli import app  # noqa: E402
from sgprep.train.index import ShardIndex  # noqa: E402
from sgprep.train.settings import TrainSettings  # noqa: E402
from sgprep.train.trainer import train  # noqa: E402

SETS = ["features.backbone=vits14", "features.block=1", "features.crop_size=56", "features.device=cpu"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train-dinov2")
    weights = save_official(tmp / "dinov2_vits14_pretrain.pth", depth=2)
    args = ["train-minimal", "--features", "dinov2", "--weights", str(weights), "--out", str(tmp / "out")]
    result = CliRunner().invoke(app, args + [a for s in SETS for a in ("--set", s)],
                                env={"SGPREP_CACHE": str(tmp / "cache")})
    assert result.exit_code == 0, result.output
    return tmp / "out", json.loads((tmp / "out" / "3rscan" / "train" / "report.json").read_text())


def test_dinov2_tokens_train_above_twice_chance(trained):
    _, report = trained
    row = report["retrieval"]["test"]["temporal"]["N10"]  # the maps use images (I): no static rows
    assert row["R@1"] >= 2 * row["chance_R@1"], row
    # learnt, not the untrained level; the report's values are rounded to 6 decimals (0.3 is not >= 0.2 + 0.1)
    assert row["R@1"] >= round(_untrained(report) + MARGIN, 6), (row, _untrained(report))
    assert report["settings"]["patch_table"] == "patch_tokens"


#: The learning bar of tests/test_train.py: the trained model's test R@1 at N = 10 beats the better
#: untrained reference row by this much (an untrained model already sits above chance; docs/data.md
#: gives the numbers and a possible cause).
MARGIN = 0.10


def _untrained(report: dict) -> float:
    return max(report["reference"][name]["test"]["temporal"]["N10"]["R@1"]
               for name in ("untrained_model", "raw_descriptor_matcher"))


def test_control_tokens_of_another_room_fail(trained):
    """Every frame's tokens replaced by those of a frame of another room, drawn at random per frame
    (a fixed room-to-room swap would be a mapping the model could learn): no better than chance."""
    out, _ = trained
    index = ShardIndex(out, "3rscan")
    src, dst = out / "3rscan" / "patch_tokens", out / "3rscan" / "patch_tokens_swapped"
    dst.mkdir()
    tables = {scan: pq.read_table(src / f"part-{scan}.parquet") for scan in index.scans}
    rng = np.random.default_rng(0)
    for scan, mine in tables.items():
        others = [s for s in index.scans if index.room_of[s] != index.room_of[scan]]
        donors = [tables[others[i]] for i in rng.integers(len(others), size=mine.num_rows)]
        tokens = [d.column("tokens")[int(rng.integers(d.num_rows))] for d in donors]
        swapped = mine.set_column(2, "tokens", pa.array([t.as_py() for t in tokens], mine.schema.field("tokens").type))
        pq.write_table(swapped, dst / f"part-{scan}.parquet")
    report = train(out, "3rscan", TrainSettings(patch_table="patch_tokens_swapped", view_table="object_embeddings"))
    row = report["retrieval"]["test"]["temporal"]["N10"]
    assert row["R@1"] < _untrained(report) + MARGIN, (row, _untrained(report))  # nothing learnt beyond it
    shutil.rmtree(dst)
