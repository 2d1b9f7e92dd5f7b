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
    """Also: ScanNet's SensReader export only adds its folders, every other file the same, which lets
    tests/test_corpus.py render ScanNet once for both layouts (.sens, and export only)."""
    from sgprep.datasets.scannet import EXPORT_DIRS
    from sgprep.sample import write_rscan, write_scannet

    for writer in (write_rscan, write_scannet):
        a, b, c = (tmp_path / writer.__name__ / k for k in "abc")
        writer(a, rooms=1, rescans=1, frames=2, seed=3, detail=1.5)
        writer(b, rooms=1, rescans=1, frames=2, seed=3, detail=1.5, **({"export": True} if writer is write_scannet else {}))
        writer(c, rooms=1, rescans=1, frames=2, seed=4, detail=1.5)
        same, export = tree_digest(a), tree_digest(b)
        assert {k: export[k] for k in same} == same
        assert {k.split("/")[2] for k in export if k not in same} == (set(EXPORT_DIRS) if writer is write_scannet else set())
        assert same != tree_digest(c)


#: Files holding the frames Embree renders: its arithmetic depends on the CPU it runs on (vector width,
#: reciprocal approximations), so across CPUs a few hit distances differ in the last bit, a depth rounds
#: to the next millimetre or an edge pixel hits the neighbouring face (≤ 0.04 % of values, Zen 2 against
#: the CPU that made sample_data/). Everything else must be byte-identical on any machine.
FRAME_FILES = ("sequence.zip", ".sens")  # path endings
FRAME_TOLERANCE = 1e-3  # largest fraction of colour values or depth pixels that may differ across CPUs


def assert_regenerates(fresh: Path, bundled: Path, dataset: str) -> None:
    """``fresh`` holds ``bundled`` regenerated: every file of it, byte-identical except the frame
    containers, whose frames must have the same poses and all but :data:`FRAME_TOLERANCE` of their
    colour values and depth pixels equal, depth within one unit, and the same cameras."""
    import numpy as np

    from sgprep.datasets import open_dataset

    a, b = tree_digest(fresh), tree_digest(bundled)
    assert set(b) <= set(a)
    assert any(k.endswith(FRAME_FILES) for k in b)
    assert [k for k in b if a[k] != b[k] and not k.endswith(FRAME_FILES)] == []
    new, old = open_dataset(dataset, fresh), open_dataset(dataset, bundled)
    assert new.scan_ids() == old.scan_ids()
    for scan_id in old.scan_ids():
        for c, d in zip(new.scan(scan_id).cameras(), old.scan(scan_id).cameras(), strict=True):
            assert np.array_equal(c.K, d.K) and (c.width, c.height) == (d.width, d.height), scan_id
        for f, g in zip(new.scan(scan_id).frames(), old.scan(scan_id).frames(), strict=True):
            assert np.array_equal(f.pose, g.pose), (scan_id, f.index)
            colour, depth = f.color().astype(int) - g.color(), f.depth().astype(int) - g.depth()
            assert (colour != 0).mean() <= FRAME_TOLERANCE, (scan_id, f.index)
            assert (depth != 0).mean() <= FRAME_TOLERANCE and np.abs(depth).max() <= 1, (scan_id, f.index)


#: the datasets sample_data/ bundles; ScanNet++'s sample (1920×1440 frames, tens of MB; its DSLR reads the
#: same one) is generated into the user cache on first use instead (tests/test_scannetpp.py)
BUNDLED = tuple(d for d in DATASETS if (SAMPLE / d).is_dir())
assert len(BUNDLED) == 2, BUNDLED


@pytest.mark.parametrize("dataset", BUNDLED)
def test_bundled_sample_regenerates_identically(tmp_path, dataset):
    """``sgprep sample --dataset D --out sample_data/D`` (README) reproduces sample_data/D: byte for byte
    on one machine (above), and across CPUs up to Embree's last bits in the frames (:func:`assert_regenerates`)."""
    result = CliRunner().invoke(app, ["sample", "--dataset", dataset, "--out", str(tmp_path / dataset)])
    assert result.exit_code == 0, result.output
    assert sorted(tree_digest(tmp_path / dataset)) == sorted(tree_digest(SAMPLE / dataset))
    assert_regenerates(tmp_path / dataset, SAMPLE / dataset, dataset)


def test_bundled_sample_is_small():
    size = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert size <= 25 * 2**20


@pytest.mark.parametrize("fault", ["colour", "depth", "intrinsics"])
def test_a_changed_frame_fails_the_regeneration_check(tmp_path, fault):
    """The control of :func:`assert_regenerates`: the bundled sample passes against itself, and one
    frame's colour darkened by 2 levels, one depth image off by 2 mm, or the colour focal length
    changed in the container's header, fails it."""
    import re
    import shutil
    import zipfile

    import numpy as np

    from sgprep.io.images import decode_color, decode_pgm16, encode_jpeg, encode_pgm16

    copy = tmp_path / "3rscan"
    shutil.copytree(SAMPLE / "3rscan", copy)
    assert_regenerates(copy, SAMPLE / "3rscan", "3rscan")
    zip_path = sorted(copy.glob("*/sequence.zip"))[0]
    with zipfile.ZipFile(zip_path) as z:
        entries = {name: z.read(name) for name in z.namelist()}
    if fault == "colour":
        name = "frame-000000.color.jpg"
        entries[name] = encode_jpeg(np.clip(decode_color(entries[name]).astype(int) - 2, 0, 255).astype(np.uint8))
    elif fault == "intrinsics":
        entries["_info.txt"] = re.sub(rb"(ColorIntrinsic = )", rb"\g<1>1", entries["_info.txt"])  # fx 757 → 1757
    else:
        name = "frame-000000.depth.pgm"
        depth = decode_pgm16(entries[name])
        entries[name] = encode_pgm16(np.where(depth > 0, depth + 2, 0).astype(np.uint16))
    with zipfile.ZipFile(zip_path, "w") as z:
        for entry, data in entries.items():
            z.writestr(entry, data)
    with pytest.raises(AssertionError):
        assert_regenerates(copy, SAMPLE / "3rscan", "3rscan")
