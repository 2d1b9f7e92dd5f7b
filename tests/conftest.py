import shutil
from pathlib import Path

import pytest

from sgprep.sample import write_rscan, write_scannet

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"


@pytest.fixture(scope="session")
def rscan_root(tmp_path_factory) -> Path:
    """A small generated 3RScan dataset, shared read-only by the tests (copy it before corrupting)."""
    root = tmp_path_factory.mktemp("rscan") / "3rscan"
    write_rscan(root, rooms=2, rescans=2, frames=5, seed=7, detail=2.0)
    return root


@pytest.fixture(scope="session")
def scannet_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("scannet") / "scannet"
    write_scannet(root, rooms=2, rescans=1, frames=4, seed=7, detail=2.0, export=True)
    return root


@pytest.fixture
def rscan_copy(rscan_root, tmp_path) -> Path:
    return Path(shutil.copytree(rscan_root, tmp_path / "3rscan"))


@pytest.fixture
def scannet_copy(scannet_root, tmp_path) -> Path:
    return Path(shutil.copytree(scannet_root, tmp_path / "scannet"))
