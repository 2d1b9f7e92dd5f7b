"""ScanNet++: the reader on a generated sample of the release layout (labels, class map, poses,
pixel centres, frames joined by name, both depth.bin encodings, the streamed video), the sample's
determinism, and the whole journey check → project → graphs → features → train-minimal → evaluate
→ pack → report through the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("lz4")

from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402
from sgprep.datasets import open_dataset  # noqa: E402
from sgprep.datasets.base import Dataset, Scan  # noqa: E402
from sgprep.errors import DataError, MissingFileError  # noqa: E402
from sgprep.io.colmap import matrix_quaternion, quaternion_matrix, read_cameras  # noqa: E402
from sgprep.io.iphone import KEEP, DepthBin, Video, write_depth_bin, write_video  # noqa: E402
from sgprep.sample.scannetpp import COLOR_K, write_scannetpp  # noqa: E402

#: 6 scenes (4 in nvs_sem_val: resplit makes 2 val, 2 test, the fewest a retrieval row needs), 3 JSON
#: frames each (the video holds 4)
SAMPLE = dict(rooms=6, frames=3, seed=0, detail=2.0, validation=4)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scannetpp") / "root"
    write_scannetpp(path, **SAMPLE)
    return path


@pytest.fixture(scope="module")
def ds(root):
    return open_dataset("scannetpp", root)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_the_sample_is_the_release_layout_and_deterministic(root, tmp_path):
    scenes = sorted(p.name for p in (root / "data").iterdir())
    assert len(scenes) == 6 and all(len(s) == 10 and int(s, 16) >= 0 for s in scenes)
    for name in ("splits/nvs_sem_train.txt", "splits/nvs_sem_val.txt", "metadata/semantic_classes.txt",
                 "metadata/semantic_benchmark/top100.txt", "metadata/semantic_benchmark/map_benchmark.csv"):
        assert (root / name).is_file(), name
    kinds = {(p / "iphone" / "rgb").is_dir() for p in (root / "data").iterdir()}
    encodings = {DepthBin(p / "iphone" / "depth.bin").encoding for p in (root / "data").iterdir()}
    assert kinds == {True, False} and encodings == {1, 2}  # extracted frames and video; both depth encodings
    # the first two scenes depend only on the seed: a 2-scene sample of the same seed holds them byte for byte
    again = tmp_path / "again"
    write_scannetpp(again, **{**SAMPLE, "rooms": 2, "validation": 1})
    for scene in sorted(p.name for p in (again / "data").iterdir()):
        assert _files(again / "data" / scene) == _files(root / "data" / scene), scene


def test_the_reader_implements_the_protocols(ds):
    assert isinstance(ds, Dataset) and not ds.has_reference and not ds.sideways
    splits = ds.splits("resplit")
    assert len(splits["val"]) == 2 and len(splits["test"]) == 2 and len(splits["train"]) == 2
    assert ds.splits("official")["test"] == []  # sem_test scenes carry no labels: the sample writes none
    for scan_id in ds.scan_ids():
        scan = ds.scan(scan_id)
        assert isinstance(scan, Scan) and ds.rooms()[scan.room_id] == [scan_id]
        assert scan.reference() is None and scan.relationships() is None and scan.to_reference is None


def test_overlapping_groups_give_the_smallest_group_and_masked_vertices_are_0(ds):
    for scan_id in ds.scan_ids():
        scan = ds.scan(scan_id)
        mesh, groups = scan.mesh(), scan.seg_groups()
        claims: dict[int, list[tuple[int, int]]] = {}
        for g in groups:
            for v in g["segments"]:
                claims.setdefault(v, []).append((len(g["segments"]), g["objectId"]))
        shared = [v for v, c in claims.items() if len(c) > 1 and not mesh.masked[v]]
        assert shared, "the sample must hold overlapping groups"
        assert all(mesh.instance[v] == min(claims[v])[1] for v in shared)
        # control: the toolbox's load_annotation (the later group wins) labels them otherwise
        last = {v: oid for g in groups for v in g["segments"] for oid in [g["objectId"]]}
        assert any(mesh.instance[v] != last[v] for v in shared)
        assert mesh.masked.sum() > 0 and (mesh.instance[mesh.masked] == 0).all()
        assert set(np.unique(mesh.instance)) - {0} <= set(scan.objects())


def test_labels_map_to_benchmark_classes_by_exact_name(ds):
    top = ds.benchmark_classes
    objects = [o for s in ds.scan_ids() for o in ds.scan(s).objects().values()]
    pillows = [o for o in objects if o.label == "pillow"]
    assert pillows and all(o.benchmark == "cushion" and o.global_id == top.index("cushion") + 1 for o in pillows)
    assert all(o.benchmark is None and o.global_id == 0 for o in objects if o.label == "box")  # "None": dropped
    chairs = [o for o in objects if o.label == "chair"]
    assert chairs and all(o.benchmark == "chair" and o.instance_class for o in chairs)  # empty: keeps its name


def test_colmap_poses_and_pixel_centres(ds, root):
    scan = ds.scan(ds.scan_ids()[0])
    colour, depth = scan.cameras()
    stored = read_cameras(scan.iphone / "colmap" / "cameras.txt")[1]
    text = (scan.iphone / "colmap" / "cameras.txt").read_text().split("\n")[-2].split()
    assert float(text[6]) == pytest.approx(COLOR_K[0, 2] + 0.5)  # COLMAP: the top-left pixel's centre is 0.5
    assert np.allclose(colour.K, COLOR_K) and np.allclose(stored.K, COLOR_K)
    assert (colour.width, colour.height, depth.width, depth.height) == (1920, 1440, 256, 192)
    listing = json.loads((scan.iphone / "pose_intrinsic_imu.json").read_text())
    for frame in scan.frames():
        aligned = np.array(listing[f"frame_{frame.index:06d}"]["aligned_pose"])
        assert np.allclose(frame.pose[:3, :3], aligned[:3, :3], atol=1e-5)  # the same frame and axes …
        assert np.linalg.norm(frame.pose[:3, 3] - aligned[:3, 3]) < 0.02  # … ARKit a little off
        arkit = np.array(listing[f"frame_{frame.index:06d}"]["pose"])
        assert not np.allclose(frame.pose[:3, :3], arkit[:3, :3], atol=0.1)  # control: 'pose' is not OpenCV c2w


def test_frames_are_joined_by_name(ds, root, tmp_path):
    for scan_id in ds.scan_ids():
        scan = ds.scan(scan_id)
        # the JSON lists 0-2, COLMAP registers 0 and 2, the video and depth.bin hold 0-3
        assert scan.frame_indices() == [0, 2] and scan.stray_images() == []
        assert DepthBin(scan.iphone / "depth.bin").count() == 4
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    shutil.rmtree(copy / "data" / ds.scan_ids()[0] / "iphone" / "colmap")
    scan = open_dataset("scannetpp", copy).scan(ds.scan_ids()[0])
    assert scan.frame_indices() == [0, 1, 2]  # without colmap/: every JSON frame, posed by aligned_pose
    assert [f.pose_problem for f in scan.frames()] == [None] * 3


@pytest.mark.parametrize("encoding", [1, 2])
def test_depth_bin_round_trip_and_a_cut(tmp_path, encoding):
    rng = np.random.default_rng(encoding)
    frames = [rng.integers(0, 8000, (192, 256)).astype(np.uint16) for _ in range(5)]
    path = tmp_path / "depth.bin"
    write_depth_bin(path, frames, encoding)
    depth = DepthBin(path)
    assert depth.encoding == encoding and depth.count() == 5
    for i in (3, 0, 4, 1):  # out of order: encoding 1 restarts its stream
        assert np.array_equal(depth.frame(i), frames[i])
    with pytest.raises(MissingFileError):
        depth.frame(5)
    path.write_bytes(path.read_bytes()[: path.stat().st_size * 3 // 5 + 99])  # not at a record boundary
    cut = DepthBin(path)
    assert np.array_equal(cut.frame(0), frames[0])
    with pytest.raises(DataError, match="truncated"):
        cut.frame(4)


def test_the_video_is_decoded_streaming(tmp_path):
    y, x = np.mgrid[0:96, 0:128]
    frames = [np.stack([np.full_like(x, 20 * i), x * 2, y * 2], -1).astype(np.uint8) for i in range(12)]
    write_video(tmp_path / "rgb.mkv", frames, 128, 96)
    video = Video(tmp_path / "rgb.mkv")
    assert video.size() == (96, 128) and video.count() == 12
    errors = [np.abs(video.frame(i).astype(int) - frames[i]).mean() for i in (0, 11, 3)]
    assert max(errors) < 3  # lossy H.264; a neighbouring frame is 20 off in red
    wrong = np.abs(video.frame(5).astype(int) - frames[6]).mean()
    assert wrong > 5  # control: the next frame is off
    assert len(video.cache) <= KEEP  # never the whole stream in memory
    with pytest.raises(MissingFileError):
        video.frame(12)  # control: a whole stream holds no frame past its end (missing, not cut)
    data = (tmp_path / "rgb.mkv").read_bytes()
    (tmp_path / "cut.mkv").write_bytes(data[: len(data) // 2])
    cut = Video(tmp_path / "cut.mkv")
    with pytest.raises(DataError, match=r"is cut at frame \d+ \(truncated: its header declares 12 frames\)") as err:
        cut.frame(11)
    assert not isinstance(err.value, MissingFileError)


def test_quaternions_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * np.sign(q[0])
        assert np.allclose(matrix_quaternion(quaternion_matrix(q)), q, atol=1e-9)


def _cli(*args, env: dict | None = None) -> str:
    result = CliRunner().invoke(app, [str(a) for a in args], env=env)
    assert result.exit_code == 0, result.output
    return result.output


def test_the_default_root_is_generated_into_the_user_cache(tmp_path, monkeypatch):
    """Not bundled (its frames are tens of MB): a command without --root generates the sample of
    configs/scannetpp.yaml once into the cache, here with fewer scenes and frames."""
    monkeypatch.chdir(tmp_path)
    small = ["--set", "sample.rooms=1", "--set", "sample.frames=1", "--set", "sample.validation=0"]
    env = {"SGPREP_CACHE": str(tmp_path / "cache")}
    first = _cli("check", "--dataset", "scannetpp", *small, env=env)
    assert "generating the bundled sample" in first and "clean" in first
    generated = [p for p in (tmp_path / "cache").rglob("segments_anno.json")]
    assert len(generated) == 1
    again = _cli("check", "--dataset", "scannetpp", *small, env=env)
    assert "generating" not in again and "clean" in again


def test_the_whole_journey(root, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dinov2_files import save_official
    from sgprep.store.schemas import node_embedding_schema, patch_embedding_schema

    out, common = tmp_path / "out", ["--dataset", "scannetpp", "--root", root]
    fast = ["--set", "project.frame_step=1"]
    assert "clean" in _cli("check", *common)
    _cli("project", *common, "--out", out, *fast)
    _cli("graphs", *common, "--out", out)
    weights = save_official(tmp_path / "dinov2_vits14_pretrain.pth", depth=2)
    _cli("features", *common, "--out", out, "--weights", weights, *fast, "--set", "features.backbone=vits14",
         "--set", "features.block=1", "--set", "features.crop_size=56", "--set", "features.device=cpu")
    assert pq.read_table(out / "scannetpp" / "patch_tokens").num_rows == 12
    text = _cli("train-minimal", *common, "--out", out, "--epochs", "2", "--modalities", "PASR", *fast)
    assert "no temporal rows" in text
    report = json.loads((out / "scannetpp" / "train" / "report.json").read_text())
    assert report["retrieval"]["test"]["static"]["all"]["queries"] == 4 and "static_omitted" not in report
    # evaluate: embeddings that say the room (perfect) must retrieve it, static, among the test split's scenes
    patches = pq.read_table(out / "scannetpp" / "patches", columns=["scan_id", "frame_idx", "labels"]).to_pylist()
    nodes = pq.read_table(out / "scannetpp" / "nodes", columns=["scan_id", "node_id"]).to_pylist()
    scenes = sorted({n["scan_id"] for n in nodes})

    def vector(scan_id):
        return np.eye(len(scenes), dtype=np.float32)[scenes.index(scan_id)].tolist()

    pq.write_table(pa.Table.from_pylist([{**n, "embedding": vector(n["scan_id"])} for n in nodes],
                                        node_embedding_schema()), tmp_path / "nodes.parquet")
    pq.write_table(pa.Table.from_pylist([{"scan_id": p["scan_id"], "frame_idx": p["frame_idx"], "embeddings": [
        x for _ in p["labels"] for x in vector(p["scan_id"])]} for p in patches], patch_embedding_schema()),
        tmp_path / "patches.parquet")
    _cli("evaluate", "--dataset", "scannetpp", "--out", out, "--patches", tmp_path / "patches.parquet", "--nodes",
         tmp_path / "nodes.parquet", "--no-map-images", "--report", tmp_path / "r.json")
    evaluated = json.loads((tmp_path / "r.json").read_text())
    assert evaluated["retrieval"]["test"]["static"]["all"]["R@1"] == 1.0
    assert "temporal" not in evaluated["retrieval"]["test"] and "temporal_omitted" in evaluated
    _cli("pack", out)
    _cli("report", out)
    assert (out / "report" / "index.html").is_file() or any(out.rglob("index.html"))


def test_train_minimal_without_root_generates_a_set_without_rescans(tmp_path, monkeypatch):
    """train-minimal with no --root generates its training set (sgprep/sample/cache.py) with the dataset's
    own writer: ScanNet++ has no rescans, so the set it asks for has none (here a smaller set than
    TRAINING_SET, same rescans); the run ends with static rows only and says why there are no temporal ones."""
    pytest.importorskip("torch")
    from sgprep.sample import cache

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cache, "TRAINING_SET", cache.TRAINING_SET.model_copy(
        update=dict(rooms=6, frames=3, validation=4)))
    assert cache.TRAINING_SET.rescans == 2  # what the 3RScan and ScanNet sets ask for
    env = {"SGPREP_CACHE": str(tmp_path / "cache")}
    text = _cli("train-minimal", "--dataset", "scannetpp", "--out", tmp_path / "out", "--epochs", "1",
                "--modalities", "PASR", "--set", "project.frame_step=1", env=env)
    assert "synthetic scannetpp set of 6 rooms × 1 scan ×" in text and "no temporal rows" in text, text
    report = json.loads((tmp_path / "out" / "scannetpp" / "train" / "report.json").read_text())
    assert report["scenarios"] == ["static"] and "temporal_omitted" in report
    assert report["retrieval"]["test"]["static"]["all"]["queries"] == 4  # 2 test scenes × 2 COLMAP frames
    # control: the 3RScan set keeps its rescans
    assert cache.training_set("3rscan").rescans == 2 and cache.training_set("scannetpp").rescans == 0


def test_the_toolbox_face_rule_is_an_option(ds, monkeypatch):
    from dataclasses import replace

    from sgprep.config import load_config
    from sgprep.products.frame import FrameProjector, face_labels

    instance, faces = np.array([1, 2, 2]), np.array([[0, 1, 2]])
    assert face_labels(instance, faces).tolist() == [2] and face_labels(instance, faces, "first").tolist() == [1]
    scan = ds.scan(ds.scan_ids()[0])
    mesh = scan.mesh()
    # the sample's objects share no vertex; a real scan's boundary triangles straddle two: make some
    seams = replace(mesh, instance=np.where(np.arange(len(mesh.instance)) % 7 == 0, 1, mesh.instance).astype(np.uint16))
    monkeypatch.setattr(scan, "mesh", lambda: seams)
    labelled = {}
    for rule in ("majority", "first"):
        projector = FrameProjector(scan, load_config("scannetpp", sets={"project.face_rule": rule}).project)
        labelled[rule] = np.bincount(projector.ids[projector.labels], minlength=70)
    assert not np.array_equal(labelled["majority"], labelled["first"])
