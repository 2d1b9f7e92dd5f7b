"""The generator is deterministic, and the bundled sample_data/ is exactly what the documented command makes."""

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import SAMPLE
from sgprep.cli import app
from sgprep.config import DATASETS


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_data(tmp_path):
    from sgprep.sample import write_rscan, write_scannet

    for writer in (write_rscan, write_scannet):
        a, b, c = (tmp_path / writer.__name__ / k for k in "abc")
        writer(a, rooms=1, rescans=1, frames=2, seed=3, detail=1.5)
        writer(b, rooms=1, rescans=1, frames=2, seed=3, detail=1.5)
        writer(c, rooms=1, rescans=1, frames=2, seed=4, detail=1.5)
        assert tree_digest(a) == tree_digest(b)
        assert tree_digest(a) != tree_digest(c)


@pytest.mark.parametrize("dataset", DATASETS)
def test_bundled_sample_regenerates_identically(tmp_path, dataset):
    """``sgprep sample --dataset D --out sample_data/D`` (README) reproduces sample_data/D byte for byte."""
    result = CliRunner().invoke(app, ["sample", "--dataset", dataset, "--out", str(tmp_path / dataset)])
    assert result.exit_code == 0, result.output
    fresh, bundled = tree_digest(tmp_path / dataset), tree_digest(SAMPLE / dataset)
    assert sorted(fresh) == sorted(bundled)
    assert [k for k in fresh if fresh[k] != bundled[k]] == []


def test_bundled_sample_is_small():
    size = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert size <= 25 * 2**20
