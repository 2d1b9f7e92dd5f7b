"""ScanNet++: the reader on a generated sample of the release layout (labels, class map, poses,
pixel centres, frames joined by name, both depth.bin encodings, the streamed video), the sample's
determinism, and the whole journey check → project → graphs → features → train-minimal → evaluate
→ pack → report through the CLI. The DSLR stills (``--dataset scannetpp-dslr``): the Kannala–Brandt
model against an independent forward projection, the undistortion against the fisheye images
raycast through the model, poses, no depth, and their journey."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("av")
pytest.importorskip("lz4")

from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402
from sgprep.datasets import open_dataset  # noqa: E402
from sgprep.datasets.base import Dataset, Scan  # noqa: E402
from sgprep.errors import DataError, MissingFileError  # noqa: E402
from sgprep.geometry.camera import Camera  # noqa: E402
from sgprep.geometry.fisheye import Fisheye  # noqa: E402
from sgprep.io.images import decode_png16  # noqa: E402
from sgprep.io.colmap import matrix_quaternion, quaternion_matrix, read_cameras  # noqa: E402
from sgprep.io.iphone import KEEP, DepthBin, Video, write_depth_bin, write_video  # noqa: E402
from sgprep.sample.scannetpp import COLOR_K, DSLR_CAMERA, write_scannetpp  # noqa: E402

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
    dslr = _cli("check", "--dataset", "scannetpp-dslr", *small, env=env)  # the same release: the same sample
    assert "generating" not in dslr and "clean" in dslr
    other = _cli("check", "--dataset", "scannetpp", *small, "--set", "sample.seed=5", env=env)
    assert "generating" in other  # control: another sample is generated


def test_the_whole_journey(root, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    import pyarrow as pa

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
    TRAINING_SET, same rescans); the run ends with static rows only and says why there are no temporal ones.
    Its frames are spread around each room, so it keeps every one (ScanNet++'s frame_step 10 would keep
    frame 0 alone: 2 test queries)."""
    pytest.importorskip("torch")
    from sgprep.sample import cache

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cache, "TRAINING_SET", cache.TRAINING_SET.model_copy(
        update=dict(rooms=6, frames=3, validation=4)))
    assert cache.TRAINING_SET.rescans == 2  # what the 3RScan and ScanNet sets ask for
    env = {"SGPREP_CACHE": str(tmp_path / "cache")}
    text = _cli("train-minimal", "--dataset", "scannetpp", "--out", tmp_path / "out", "--epochs", "1",
                "--modalities", "PASR", env=env)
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


# -- the DSLR stills ----------------------------------------------------------------------------
def _kannala_brandt(fisheye: Fisheye, rays: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of (N, 3) camera-frame rays, straight from the model's definition."""
    r = np.hypot(rays[:, 0], rays[:, 1])
    theta = np.arctan2(r, rays[:, 2])
    k1, k2, k3, k4 = fisheye.k
    rd = theta + k1 * theta ** 3 + k2 * theta ** 5 + k3 * theta ** 7 + k4 * theta ** 9
    scale = np.where(r > 0, rd / np.maximum(r, 1e-300), 1.0)
    return np.stack([fisheye.K[0, 0] * rays[:, 0] * scale + fisheye.K[0, 2],
                     fisheye.K[1, 1] * rays[:, 1] * scale + fisheye.K[1, 2]], 1)


def test_fisheye_rays_invert_the_model():
    cam = DSLR_CAMERA
    rays = cam.rays()
    v, u = (g.ravel() for g in np.mgrid[0:cam.height, 0:cam.width])
    back = _kannala_brandt(cam, rays)
    assert np.abs(back - np.stack([u, v], 1)).max() < 1e-6
    opencv = cv2.fisheye.distortPoints(rays[:, None, :2].copy(), cam.K, np.array(cam.k)).reshape(-1, 2)
    assert np.abs(opencv - back).max() < 1e-6
    # control: the pinhole model of the same K puts the corner ray hundreds of pixels away
    pinhole = Camera(cam.K, cam.width, cam.height).rays()
    assert np.abs(_kannala_brandt(cam, pinhole) - np.stack([u, v], 1)).max() > 100
    with pytest.raises(ValueError, match="from its axis"):
        Fisheye(np.array([[300.0, 0, 875.5], [0, 300.0, 583.5], [0, 0, 1]]), 1752, 1168, (0, 0, 0, 0)).rays()


def test_the_undistortion_against_the_toolbox_call():
    """The toolbox's own call (dslr/undistort.py: COLMAP's cx, cy handed to OpenCV as they are, the new
    principal point at W/2, H/2) gives the same focal length within 1e-4 and samples each pixel within
    half a pixel of sgprep's exact maps: 0.18 px on average for the sample's lens (docs/datasets.md)."""
    ours = DSLR_CAMERA.undistortion()
    size, d = (DSLR_CAMERA.width, DSLR_CAMERA.height), np.array(DSLR_CAMERA.k)
    k = DSLR_CAMERA.K.copy()
    k[:2, 2] += 0.5  # COLMAP's principal point: its pixel centres sit at .5
    new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(k, d, size, np.eye(3), balance=0.0)
    new[0, 2], new[1, 2] = size[0] / 2, size[1] / 2
    map_x, map_y = cv2.fisheye.initUndistortRectifyMap(k, d, np.eye(3), new, size, cv2.CV_32FC1)
    assert abs(new[0, 0] / ours.camera.fx - 1) < 1e-4 and abs(new[1, 1] / ours.camera.fy - 1) < 1e-4
    assert (ours.camera.cx, ours.camera.cy) == ((size[0] - 1) / 2, (size[1] - 1) / 2)
    off = np.hypot(map_x - ours.map_x, map_y - ours.map_y)
    assert 0.1 < off.mean() < 0.25 and off.max() < 0.51, (off.mean(), off.max())


def test_the_undistorted_colour_is_the_pinhole_view(root, tmp_path):
    """A still read through the reader (frame.color(): decoded, undistorted) against the same room
    raycast straight through the undistorted pinhole camera. Controls: that camera half a pixel off
    either way, and the fisheye image itself."""
    from sgprep.io.images import encode_png
    from sgprep.sample.render import Renderer
    from sgprep.sample.room import build_mesh, make_room

    copy = tmp_path / "root"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("iphone"))
    scan = open_dataset("scannetpp-dslr", copy).scan(open_dataset("scannetpp-dslr", copy).scan_ids()[0])
    frame = next(scan.frames())
    rng = np.random.default_rng(4)
    renderer = Renderer(build_mesh(make_room(rng), 2.0, rng))  # any room: only image and camera must agree
    fisheye = renderer.color(DSLR_CAMERA, frame.pose)
    (scan.dslr / "resized_images" / scan.names[frame.index]).write_bytes(encode_png(fisheye))  # lossless
    got = frame.color().astype(float)
    cam = frame.color_camera

    def error(shift: float) -> float:  # mean |difference| to the view through the camera moved by shift px
        k = cam.K.copy()
        k[:2, 2] += shift
        return float(np.abs(got - renderer.color(Camera(k, cam.width, cam.height), frame.pose)).mean())

    exact, off = error(0.0), (error(-0.5), error(0.5))
    assert exact < 0.8 * min(off), (exact, off)
    assert exact < 0.2 * np.abs(got - fisheye).mean(), exact
def test_undistorted_labels_match_the_fisheye_images(root, tmp_path):
    """The id map sgprep projects on the undistorted camera equals, pixel for pixel, the ids raycast
    through the fisheye model (as the sample's images are) and resampled by the undistortion. Controls:
    the fisheye image read as if it were undistorted, and nerfstudio's ``transform_matrix`` taken for
    the pose."""
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["project", "--dataset", "scannetpp-dslr", "--root", str(root), "--out", str(out),
                                      "--set", "project.resolution=null", "--set", "project.save_id_maps=true"])
    assert result.exit_code == 0, result.output
    ds = open_dataset("scannetpp-dslr", root)
    scan = ds.scan(ds.scan_ids()[0])
    maps = {r["frame_idx"]: decode_png16(r["png16"]) for r in pq.read_table(
        out / "scannetpp-dslr" / "id_maps" / f"part-{scan.scan_id}.parquet").to_pylist()}
    undistort = DSLR_CAMERA.undistortion()
    mesh = scan.mesh()
    listed = json.loads((scan.dslr / "nerfstudio" / "transforms.json").read_text())
    transforms = {f["file_path"]: f["transform_matrix"] for f in listed["frames"] + listed["test_frames"]}
    for frame in scan.frames():
        # the sample's renderer raycasts the room mesh it was built from; the scene's mesh is that mesh
        rays = DSLR_CAMERA.rays()
        renderer = _scene_renderer(mesh)
        fisheye_ids = renderer(rays, frame.pose).reshape(DSLR_CAMERA.height, DSLR_CAMERA.width)
        resampled = cv2.remap(fisheye_ids.astype(np.uint16), undistort.map_x, undistort.map_y, cv2.INTER_NEAREST)
        agree = (resampled == maps[frame.index]).mean()
        assert agree > 0.99, agree
        assert (fisheye_ids == maps[frame.index]).mean() < agree - 0.05  # control: no undistortion
        nerfstudio = np.array(transforms[scan.names[frame.index]])
        wrong = cv2.remap(renderer(rays, nerfstudio).reshape(fisheye_ids.shape).astype(np.uint16), undistort.map_x,
                          undistort.map_y, cv2.INTER_NEAREST)
        assert (wrong == maps[frame.index]).mean() < 0.7  # control: nerfstudio's pose is in another frame
    manifest = json.loads((out / "manifest.json").read_text())
    report = manifest["datasets"]["scannetpp-dslr"]["project"]["scans"][scan.scan_id]["report"]
    assert report["skipped"] == {} and report["projected"] == 2  # no depth: no pose QA, and no frame skipped for it
    frames = pq.read_table(out / "scannetpp-dslr" / "frames").to_pylist()
    assert {f["depth_agreement"] for f in frames} == {None}


def _scene_renderer(mesh):
    """Per-ray first-hit instance id on a scene's mesh (0 = miss or unannotated), by Embree."""
    from embreex.mesh_construction import TriangleMesh
    from embreex.rtcore_scene import EmbreeScene

    from sgprep.geometry.engines import world_directions

    scene = EmbreeScene(robust=True)
    TriangleMesh(scene, mesh.points.astype(np.float32), mesh.faces.astype(np.int32))
    face_id = mesh.instance[mesh.faces[:, 0]].astype(np.int64)

    def cast(rays, pose):
        d = world_directions(rays, pose).astype(np.float32)
        hit = scene.run(np.ascontiguousarray(np.broadcast_to(pose[:3, 3].astype(np.float32), d.shape)), d,
                        output=True)["primID"]
        return np.where(hit >= 0, face_id[np.maximum(hit, 0)], 0)
    return cast


def test_the_dslr_journey(root, tmp_path):
    """check → project → graphs → features → train-minimal → pack → report → viz on the DSLR stills,
    beside the iPhone products of the same root in the same OUT."""
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from dinov2_files import save_official

    out, common = tmp_path / "out", ["--dataset", "scannetpp-dslr", "--root", root]
    assert "clean" in _cli("check", *common)
    _cli("project", *common, "--out", out)
    _cli("project", "--dataset", "scannetpp", "--root", root, "--out", out, "--set", "project.frame_step=1")
    _cli("graphs", "--dataset", "scannetpp-dslr", "--out", out)
    weights = save_official(tmp_path / "dinov2_vits14_pretrain.pth", depth=2)
    _cli("features", "--dataset", "scannetpp-dslr", "--out", out, "--weights", weights, "--set",
         "features.backbone=vits14", "--set", "features.block=1", "--set", "features.crop_size=56",
         "--set", "features.device=cpu")
    tokens = pq.read_table(out / "scannetpp-dslr" / "patch_tokens")
    assert tokens.num_rows == 12  # 6 scenes × 2 stills
    assert tokens.schema.field("tokens").type.list_size == 24 * 36 * 384  # the 3:2 grid of 504×336
    patches = pq.read_table(out / "scannetpp-dslr" / "patches", columns=["scan_id", "frame_idx"]).to_pylist()
    assert min(p["frame_idx"] for p in patches) > 0  # frame index = the DSC number
    text = _cli("train-minimal", "--dataset", "scannetpp-dslr", "--out", out, "--epochs", "2", "--modalities", "PASR")
    assert "no temporal rows" in text
    _cli("pack", out)
    _cli("report", out)
    assert (out / "report" / "scannetpp-dslr").is_dir() and (out / "report" / "scannetpp").is_dir()
    scan, frame = patches[0]["scan_id"], patches[0]["frame_idx"]
    for kind in ("object", "frame"):
        _cli("viz", kind, "--dataset", "scannetpp-dslr", "--out", out, "--scan", scan, "--frame", frame, "--to",
             tmp_path / "viz")
    _cli("viz", "pose-qa", "--dataset", "scannetpp-dslr", "--out", out, "--scan", scan, "--to", tmp_path / "viz")
    assert len(list((tmp_path / "viz").glob("*.png"))) == 3
