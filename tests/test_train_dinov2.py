"""`sgprep train-minimal --features dinov2` on the 12-room set with a random-init 2-block ViT-S/14
(block 1's value facet: the tokens still carry the pixels): it must clear 2× chance at N = 10,
and the control, every frame's tokens replaced by another room's, must not."""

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
    assert report["settings"]["patch_table"] == "patch_tokens"


def test_control_tokens_of_another_room_fail(trained):
    out, _ = trained
    index = ShardIndex(out, "3rscan")
    rooms = sorted({index.room_of[s] for s in index.scans})
    by_room = {r: sorted(s for s in index.scans if index.room_of[s] == r) for r in rooms}
    src, dst = out / "3rscan" / "patch_tokens", out / "3rscan" / "patch_tokens_swapped"
    dst.mkdir()
    for n, room in enumerate(rooms):
        other = by_room[rooms[(n + 1) % len(rooms)]]
        for k, scan in enumerate(by_room[room]):
            mine, theirs = pq.read_table(src / f"part-{scan}.parquet"), pq.read_table(src / f"part-{other[k % len(other)]}.parquet")
            take = np.arange(mine.num_rows) % theirs.num_rows
            swapped = mine.set_column(2, "tokens", theirs.column("tokens").take(pa.array(take)))
            pq.write_table(swapped, dst / f"part-{scan}.parquet")
    report = train(out, "3rscan", TrainSettings(patch_table="patch_tokens_swapped", view_table="object_embeddings"))
    row = report["retrieval"]["test"]["temporal"]["N10"]
    assert row["R@1"] < 2 * row["chance_R@1"], row
    shutil.rmtree(dst)
