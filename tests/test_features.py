"""``sgprep features`` on a randomly initialised small DINOv2 (2 blocks of ViT-S/14 width), whose
official-format state dict is saved and loaded back through the real weights path: key mapping,
facet, token order, batch and dtype invariance, byte-identical reruns, crops."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from dinov2_files import official_state, save_official  # noqa: E402
from sgprep.config import load_config  # noqa: E402
from sgprep.datasets import open_dataset  # noqa: E402
from sgprep.errors import DataError  # noqa: E402
from sgprep.features import extract  # noqa: E402
from sgprep.features.backbone import Backbone, Spec, hf_config  # noqa: E402
from sgprep.features.checkpoint import check_state, to_transformers  # noqa: E402
from sgprep.features.images import crop_inputs, frame_input, normalise, resize_bicubic, scale_box, \
    to_patch_order  # noqa: E402
from sgprep.products import project  # noqa: E402
from sgprep.sample import write_rscan, write_scannet  # noqa: E402

FAST = {"features.backbone": "vits14", "features.block": 1, "features.crop_size": 28, "features.device": "cpu"}


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return save_official(tmp_path_factory.mktemp("w") / "dinov2_vits14_pretrain.pth")


def _spec(path: Path, block: int = 1, facet: str = "value") -> Spec:
    return Spec("vits14", str(path), "test", block, facet, "cpu")


@pytest.fixture(scope="module")
def projected(tmp_path_factory) -> dict:
    """Both datasets, 1 room × 1 scan × 3 frames, projected once."""
    top, out = tmp_path_factory.mktemp("data"), {}
    for name, writer in (("3rscan", write_rscan), ("scannet", write_scannet)):
        writer(top / name, rooms=1, rescans=0, frames=3, seed=5, detail=2.0)
        cfg = load_config(name, root=str(top / name), out=str(top / "out"))
        project.run(cfg)
        out[name] = cfg
    return out


def _run(cfg, weights: Path, out: Path, **sets):
    """Run the stage into ``out``, a copy of the projected OUT (shards and manifest)."""
    shutil.copytree(cfg.out, out)
    cfg = load_config(cfg.dataset, root=str(cfg.root), out=str(out),
                      **{**FAST, "features.weights": str(weights), **sets})
    extract.run(cfg)
    return cfg


def _values(path: Path, column: str) -> np.ndarray:
    """Every number of a list column of one shard, float32."""
    col = pq.read_table(path).column(column).combine_chunks()
    while hasattr(col, "flatten"):
        col = col.flatten()
    return np.asarray(col, np.float32)


def _shards(out: Path, dataset: str) -> dict[str, str]:
    return {p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for t in ("patch_tokens", "object_embeddings") for p in sorted((out / dataset / t).glob("*.parquet"))}


# -- weights ----------------------------------------------------------------------------------------
def test_official_names_map_onto_transformers():
    from transformers import Dinov2Model

    for swiglu, width in ((False, 384), (True, 1536)):
        state = official_state(width=width, depth=1, swiglu=swiglu)
        mapped = to_transformers(state, swiglu)
        model = Dinov2Model(hf_config("vitg14" if swiglu else "vits14", 1))
        missing, unexpected = model.load_state_dict(mapped, strict=False)
        assert missing == [] and unexpected == []
        qkv = state["blocks.0.attn.qkv.weight"]
        assert torch.equal(model.encoder.layer[0].attention.v_proj.weight, qkv[2 * width:])
        assert torch.equal(model.encoder.layer[0].attention.q_proj.weight, qkv[:width])
        x = torch.randn(2, 5, width)
        mlp = model.encoder.layer[0].mlp
        if swiglu:  # DINOv2's SwiGLUFFN: x1, x2 = w12(x).chunk(2); w3(silu(x1) * x2)
            x1, x2 = (x @ state["blocks.0.mlp.w12.weight"].T + state["blocks.0.mlp.w12.bias"]).chunk(2, -1)
            ref = (torch.nn.functional.silu(x1) * x2) @ state["blocks.0.mlp.w3.weight"].T + state["blocks.0.mlp.w3.bias"]
        else:
            h = torch.nn.functional.gelu(x @ state["blocks.0.mlp.fc1.weight"].T + state["blocks.0.mlp.fc1.bias"])
            ref = h @ state["blocks.0.mlp.fc2.weight"].T + state["blocks.0.mlp.fc2.bias"]
        assert torch.allclose(mlp(x), ref, atol=1e-5)


def test_hf_safetensors_names_load_the_same_model(weights, tmp_path):
    from safetensors.torch import save_file

    current = to_transformers(torch.load(weights, weights_only=True), False)
    old = {k.replace("attention.q_proj", "attention.attention.query").replace("attention.k_proj", "attention.attention.key")
           .replace("attention.v_proj", "attention.attention.value").replace("attention.o_proj", "attention.output.dense"): v
           for k, v in current.items()}
    save_file({"dinov2." + k: v.contiguous() for k, v in old.items()}, tmp_path / "model.safetensors")
    x = np.random.default_rng(0).standard_normal((1, 3, 28, 42)).astype(np.float32)
    assert np.array_equal(Backbone(_spec(weights))(x), Backbone(_spec(tmp_path / "model.safetensors"))(x))


def test_wrong_backbone_names_the_backbone_the_file_holds(weights):
    from transformers import Dinov2Model

    expected = Dinov2Model(hf_config("vitb14", 2)).state_dict()
    with pytest.raises(DataError, match="holds DINOv2 vits14 weights"):
        check_state(weights, to_transformers(torch.load(weights, weights_only=True), False), expected, "vitb14")


# -- the model --------------------------------------------------------------------------------------
def test_value_facet_is_the_blocks_own_value_projection(weights):
    state = torch.load(weights, weights_only=True)
    x = np.random.default_rng(1).standard_normal((2, 3, 42, 28)).astype(np.float32)
    model = Backbone(_spec(weights, block=1))
    seen = []
    model.model.encoder.layer[1].register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    value = model(x, l2_norm=False)
    h = torch.nn.functional.layer_norm(seen[0], (384,), state["blocks.1.norm1.weight"], state["blocks.1.norm1.bias"], 1e-6)
    w, b = state["blocks.1.attn.qkv.weight"], state["blocks.1.attn.qkv.bias"]
    ref_v = (h @ w[768:].T + b[768:]).numpy()
    assert np.allclose(value, ref_v, atol=1e-5)
    key = Backbone(_spec(weights, block=1, facet="key"))(x, l2_norm=False)
    assert not np.allclose(key, ref_v, atol=1e-2)  # control: another facet is not the value
    assert np.allclose(key, (h @ w[384:768].T + b[384:768]).numpy(), atol=1e-5)


def test_batch_size_does_not_change_tokens(weights):
    x = np.random.default_rng(2).standard_normal((7, 3, 126, 224)).astype(np.float32)
    model = Backbone(_spec(weights))
    one = np.concatenate([model(x[i:i + 1]) for i in range(7)])
    assert np.abs(model(x) - one).max() < 1e-5  # float32 sums in another order, nothing more


@pytest.mark.parametrize("dataset,size,grid,turn", [("3rscan", (960, 540), (9, 16), True),
                                                    ("3rscan", (960, 540), (9, 16), False),
                                                    ("scannet", (1296, 968), (24, 32), False)])
def test_token_order_is_patch_label_order(weights, dataset, size, grid, turn):
    """A frame black except inside one patch: the token that changes most is that patch's."""
    cfg = load_config(dataset).features
    rows, cols = grid
    w, h = size
    model = Backbone(_spec(weights, block=0))
    black = np.zeros((h, w, 3), np.uint8)
    base = model(frame_input(black, cfg.resize, turn, cfg.mean, cfg.std)[None])[0, 1:]
    for r, c in ((1, 2), (rows - 1, 0), (rows // 2, cols - 2)):
        lit = black.copy()
        lit[round(r * h / rows):round((r + 1) * h / rows), round(c * w / cols):round((c + 1) * w / cols)] = 255
        tokens = model(frame_input(lit, cfg.resize, turn, cfg.mean, cfg.std)[None])[0, 1:]
        change = np.linalg.norm(to_patch_order(tokens - base, rows, cols, turn), axis=1)
        assert change.argmax() == r * cols + c
        if turn:  # control: the model's own (upright) order is not the label order
            assert np.linalg.norm(tokens - base, axis=1).argmax() != r * cols + c


# -- the stage --------------------------------------------------------------------------------------
def test_stage_tokens_are_the_model_on_the_frame_and_rerun_byte_identical(projected, weights, tmp_path):
    cfg = _run(projected["3rscan"], weights, tmp_path / "a")
    first = _shards(tmp_path / "a", "3rscan")
    _run(projected["3rscan"], weights, tmp_path / "c")
    assert _shards(tmp_path / "c", "3rscan") == first  # byte-identical rerun on CPU
    _run(projected["3rscan"], weights, tmp_path / "b", **{"features.batch_size": 1})
    for name in first:  # batch size 1: the same tokens, up to one float16 step (unit-norm values)
        assert np.abs(_values(tmp_path / "a" / name, name.split("/")[1] == "patch_tokens" and "tokens" or "embeddings")
                      - _values(tmp_path / "b" / name, name.split("/")[1] == "patch_tokens" and "tokens" or "embeddings")
                      ).max() <= 4.9e-4
    table = pq.read_table(next((tmp_path / "a" / "3rscan" / "patch_tokens").glob("*.parquet")))
    scan = open_dataset("3rscan", cfg.root).scan(table.column("scan_id")[0].as_py())
    frame = next(f for f in scan.frames() if f.index == table.column("frame_idx")[0].as_py())
    f = cfg.features
    ref = Backbone(_spec(weights))(frame_input(frame.color(), f.resize, True, f.mean, f.std)[None])[0, 1:]
    stored = np.asarray(table.column("tokens")[0].values, np.float32).reshape(144, 384)
    assert np.abs(stored - to_patch_order(ref, 9, 16, True)).max() <= 4.9e-4


def test_float16_is_float32_within_half_precision(projected, weights, tmp_path):
    _run(projected["scannet"], weights, tmp_path / "h")
    _run(projected["scannet"], weights, tmp_path / "f", **{"features.dtype": "float32"})
    for name in _shards(tmp_path / "h", "scannet"):
        column = "tokens" if "patch_tokens" in name else "embeddings"
        x, y = _values(tmp_path / "h" / name, column), _values(tmp_path / "f" / name, column)
        # unit-norm tokens: |x| <= 1, so float16's relative 2^-11 is at most 4.9e-4 absolute
        assert x.shape == y.shape and 0 < np.abs(x - y).max() <= 4.9e-4


def test_crops_are_the_object_views_boxes(projected, weights, tmp_path):
    cfg = _run(projected["3rscan"], weights, tmp_path / "o", **{"features.keep_levels": True})
    views = pq.read_table(next((tmp_path / "o" / "3rscan" / "object_views").glob("*.parquet"))).to_pylist()
    emb = {r["object_id"]: r for r in pq.read_table(next((tmp_path / "o" / "3rscan" / "object_embeddings")
                                                         .glob("*.parquet"))).to_pylist()}
    row = max(views, key=lambda r: (r["views"][0]["crops"][0] != r["views"][0]["crops"][1], len(r["views"])))
    view = row["views"][0]
    assert view["crops"][0] != view["crops"][1]
    scan = open_dataset("3rscan", cfg.root).scan(row["scan_id"])
    rgb = next(f for f in scan.frames() if f.index == view["frame_idx"]).color()
    upright = np.ascontiguousarray(np.rot90(rgb, -1))
    f = cfg.features
    got = crop_inputs(rgb, view["crops"], (1.0, 1.0), True, f.crop_size, f.mean, f.std)
    for level, (x0, y0, x1, y1) in enumerate(view["crops_upright"]):
        ref = normalise(resize_bicubic(np.ascontiguousarray(upright[y0:y1, x0:x1]), f.crop_size, f.crop_size), f.mean, f.std)
        assert np.array_equal(got[level], ref)
    # control: the box shifted by one level is another crop
    assert not np.array_equal(got[0], crop_inputs(rgb, view["crops"][1:2], (1.0, 1.0), True, f.crop_size, f.mean, f.std)[0])
    cls = Backbone(_spec(weights))(got)[:, 0]
    stored = emb[row["object_id"]]
    assert stored["frame_idx"] == [v["frame_idx"] for v in row["views"]]
    assert np.abs(np.asarray(stored["embeddings"][0], np.float32) - cls.mean(0)).max() <= 1e-3
    assert np.abs(np.asarray(stored["levels"][0], np.float32) - cls.reshape(-1)).max() <= 1e-3


def test_scaled_boxes_cover_the_same_region():
    """ScanNet boxes are at project's 448×336: scaled to the 1296×968 colour, not used as they are."""
    sx, sy = 1296 / 448, 968 / 336
    box = scale_box((10, 20, 30, 41), sx, sy, 1296, 968)
    assert box[0] <= 10 * sx < box[0] + 1 and box[3] - 1 < 41 * sy <= box[3]
    assert scale_box((447, 335, 448, 336), sx, sy, 1296, 968)[2:] == (1296, 968)


def test_weights_are_found_in_the_local_caches_only(tmp_path, monkeypatch):
    from sgprep.features.checkpoint import find_weights

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    with pytest.raises(DataError, match="never downloads"):
        find_weights("vits14", None)
    snap = tmp_path / "hf" / "models--timm--vit_small_patch14_dinov2.lvd142m" / "snapshots" / "abc" / "model.safetensors"
    snap.parent.mkdir(parents=True)
    snap.write_bytes(b"x")
    assert find_weights("vits14", None) == snap
    hub = save_official(tmp_path / "torch" / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth")
    assert find_weights("vits14", None) == hub  # the torch-hub cache is looked in first
    with pytest.raises(DataError, match="dinov2_vitb14_pretrain.pth"):
        find_weights("vitb14", None)  # another backbone's file is not taken


# -- float32 is pinned: every speed-up keeps today's numbers bit for bit -----------------------------
#: sha256 of float32 outputs computed with the code before precision modes, uint8 transfers, bounded
#: batches, deduplicated crops and the early stop existed (this machine's CPU torch; another CPU's
#: BLAS may round otherwise, then recompute them at the commit that added this test)
PINNED = {"value": "d4759450cecc3c8de904ac9c13ee89cb7406515ae0ce250228da5a43fc4720c5",
          "token": "4add756d89765b52a81804dc9c84fa25ca1c9d430af206af4ef555e12b615f01",
          "3rscan": "e85eb23e1b79257cf7fd518d2cef6874802429d35142980fc8a4dc873581d38b",
          "scannet": "cabb1afbff60441b4ada6e4ca9b35fb28eeb5fd2887e749adb9fd5bf9c476070"}


@pytest.mark.parametrize("facet", ["value", "token"])
def test_float32_model_output_is_pinned(weights, facet):
    x = np.random.default_rng(7).standard_normal((3, 3, 126, 224)).astype(np.float32)
    out = Backbone(_spec(weights, facet=facet))(x)
    assert hashlib.sha256(out.tobytes()).hexdigest() == PINNED[facet]
    out[0, 0, 0] = np.nextafter(out[0, 0, 0], np.float32(2))  # control: one ulp is another hash
    assert hashlib.sha256(out.tobytes()).hexdigest() != PINNED[facet]


@pytest.mark.parametrize("dataset", ["3rscan", "scannet"])
def test_float32_stage_output_is_pinned(projected, weights, tmp_path, dataset):
    _run(projected[dataset], weights, tmp_path / "p", **{"features.dtype": "float32", "features.keep_levels": True})
    h = hashlib.sha256()
    for table, column in (("patch_tokens", "tokens"), ("object_embeddings", "embeddings"),
                          ("object_embeddings", "levels")):
        for path in sorted((tmp_path / "p" / dataset / table).glob("*.parquet")):
            h.update(_values(path, column).tobytes())
    assert h.hexdigest() == PINNED[dataset]


# -- precision ------------------------------------------------------------------------------------
def test_pixels_normalised_on_the_device_are_the_hosts_bit_for_bit(weights):
    """Every uint8 value in every channel: the device's (x/255 − mean)/std is normalise()'s."""
    cfg = load_config("3rscan").features
    model = Backbone(_spec(weights))
    pixels = np.stack(np.meshgrid(np.arange(256), np.arange(3), indexing="ij"), -1)[..., 0].astype(np.uint8)
    pixels = np.repeat(pixels[:, :, None], 3, 2)  # (256, 3, 3): value v in every channel
    with torch.inference_mode():
        x = model._to_device(pixels[None]).permute(0, 3, 1, 2).float()
        x = x / torch.tensor(255.0)
        x = (x - torch.tensor(cfg.mean)[:, None, None]) / torch.tensor(cfg.std)[:, None, None]
    host = normalise(pixels, cfg.mean, cfg.std)
    assert np.array_equal(x[0].numpy(), host)
    assert not np.array_equal(normalise(pixels, cfg.mean, (0.23, 0.224, 0.225)), host)  # control: another std


@pytest.mark.parametrize("mode", ["bfloat16", "float16"])
def test_half_precision_on_cpu_agrees_with_float32(weights, mode):
    rng = np.random.default_rng(3)
    pixels = rng.integers(0, 256, (4, 126, 224, 3), dtype=np.uint8)
    cfg = load_config("3rscan").features
    model = Backbone(_spec(weights))
    ref = model.encode(pixels, cfg.mean, cfg.std).reshape(-1, 384)
    model.precision = mode
    low = model.encode(pixels, cfg.mean, cfg.std).reshape(-1, 384)
    cos = (ref * low).sum(1)  # both L2-normalised
    assert cos.mean() >= 0.9999 and not np.array_equal(ref, low)
    assert np.array_equal((low @ ref.T).argmax(1), np.arange(len(ref)))  # each token's nearest is itself
    shuffled = np.roll(low, 1, axis=0)  # control: tokens out of place are not their own nearest
    assert not np.array_equal((shuffled @ ref.T).argmax(1), np.arange(len(ref)))


def test_auto_chooses_the_fastest_mode_that_clears_the_threshold():
    from sgprep.features.precision import Measured, choose

    measured = [Measured("float32", 1.0, 1.0), Measured("tf32", 0.3, 0.9999),
                Measured("bfloat16", 0.1, 0.79), Measured("float16", 0.2, 0.9995)]
    assert choose(measured, 0.999)[0].mode == "float16"
    assert choose(measured, 0.5)[0].mode == "bfloat16"
    assert choose(measured, 0.99999)[0].mode == "float32"


def test_auto_that_no_mode_satisfies_falls_back_to_float32_and_records_it(projected, weights, tmp_path):
    import json

    _run(projected["3rscan"], weights, tmp_path / "a",
               **{"features.precision": "auto", "features.min_cosine": 1.0})
    section = json.loads((tmp_path / "a" / "manifest.json").read_text())["datasets"]["3rscan"]["dinov2"]
    assert section["precision"] == "float32"
    measured = section["precision_auto"]["measured"]
    assert set(measured) == {"float32", "bfloat16", "float16"} and measured["float32"]["worst_cosine"] == 1.0
    assert measured["bfloat16"]["worst_cosine"] < 1.0  # the threshold, not chance, ruled bfloat16 out
    meta = json.loads(pq.read_schema(next((tmp_path / "a" / "3rscan" / "patch_tokens").glob("*.parquet")))
                      .metadata[b"sgprep"])
    assert meta["precision"] == "float32"
    # the same float32 numbers as a plain float32 run: the calibration leaves the model in float32
    _run(projected["3rscan"], weights, tmp_path / "b")
    assert _shards(tmp_path / "a", "3rscan") == _shards(tmp_path / "b", "3rscan")


def test_precision_is_a_setting_resume_compares(projected, weights, tmp_path):
    cfg = _run(projected["3rscan"], weights, tmp_path / "a", **{"features.precision": "bfloat16"})
    meta = pq.read_schema(next((tmp_path / "a" / "3rscan" / "patch_tokens").glob("*.parquet"))).metadata[b"sgprep"]
    assert b'"precision": "bfloat16"' in meta
    with pytest.raises(DataError, match="float32 contradicts the bfloat16"):  # OUT's record, unless --force
        extract.run(cfg.model_copy(update={"features": cfg.features.model_copy(update={"precision": "float32"})}))


# -- memory ---------------------------------------------------------------------------------------
_PEAK = r"""
import sys
import torch, transformers  # imported before the baseline: only the loading is measured
from transformers import Dinov2Model
from sgprep.features.backbone import Backbone, Spec, hf_config
from sgprep.features.checkpoint import to_transformers
path, way = sys.argv[1], sys.argv[2]

def status(key):
    return next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith(key))

open("/proc/self/clear_refs", "w").write("5")  # the peak (VmHWM) starts again from here
base = status("VmRSS:")
if way == "new":
    model = Backbone(Spec("vitg14", path, "t", 2, "value", "cpu"))
else:  # the loading before this change: a randomly initialised model, then the whole file beside it
    model = Dinov2Model(hf_config("vitg14", 3))
    model.load_state_dict(to_transformers(torch.load(path, weights_only=True), True), strict=False)
print(status("VmHWM:") - base)
"""


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="reads peak RSS from /proc (Linux)")
def test_a_vitg_width_checkpoint_loads_in_about_its_own_size(tmp_path):
    """3 blocks of ViT-g/14 width (1536, SwiGLU): the peak RSS of loading (VmHWM, reset after the
    imports) ≤ 1.25 × the file; control: the old way (random init, then the whole file beside it)
    needs more."""
    import subprocess
    import sys

    path = save_official(tmp_path / "dinov2_vitg14_pretrain.pth", width=1536, depth=3, swiglu=True)
    size = path.stat().st_size
    grown = {}
    for way in ("new", "old"):
        run = subprocess.run([sys.executable, "-c", _PEAK, str(path), way], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        grown[way] = int(run.stdout.split()[-1])
    assert grown["new"] <= 1.25 * size, (grown, size)
    assert grown["old"] > 1.25 * size, (grown, size)  # control


@pytest.fixture(scope="module")
def two_scans(tmp_path_factory):
    """A 3RScan room and its rescan, 2 frames each, projected."""
    top = tmp_path_factory.mktemp("two")
    write_rscan(top / "3rscan", rooms=1, rescans=1, frames=2, seed=6, detail=2.0)
    cfg = load_config("3rscan", root=str(top / "3rscan"), out=str(top / "out"))
    project.run(cfg)
    return cfg


def test_jobs_2_keeps_no_model_in_the_main_process(two_scans, weights, tmp_path):
    from sgprep.features import backbone

    backbone.release_backbones()
    _run(two_scans, weights, tmp_path / "a", jobs=2)
    assert backbone._built.cache_info().currsize == 0  # the 2 workers hold the 2 models
    _run(two_scans, weights, tmp_path / "b", jobs=1)
    assert backbone._built.cache_info().currsize == 1  # control: a serial run keeps (and uses) its own
    assert _shards(tmp_path / "a", "3rscan") == _shards(tmp_path / "b", "3rscan")


def test_format_is_told_by_the_bytes_not_the_name(weights, tmp_path):
    """A good safetensors file named .pth loads as safetensors; control: text named .safetensors is refused."""
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in torch.load(weights, weights_only=True).items()}, tmp_path / "model.pth")
    x = np.random.default_rng(0).standard_normal((1, 3, 28, 42)).astype(np.float32)
    assert np.array_equal(Backbone(_spec(weights))(x), Backbone(_spec(tmp_path / "model.pth"))(x))
    (tmp_path / "text.safetensors").write_text("not a checkpoint at all")
    with pytest.raises(DataError, match="neither safetensors nor a torch file"):
        Backbone(_spec(tmp_path / "text.safetensors"))


def test_a_run_redirected_to_a_file_logs_progress_lines_with_an_eta(two_scans, weights, tmp_path):
    import re
    import subprocess
    import sys

    shutil.copytree(two_scans.out, tmp_path / "out")
    with open(tmp_path / "log", "w") as log:  # not a terminal: no bars, plain lines
        run = subprocess.run([sys.executable, "-m", "sgprep", "features", "--dataset", "3rscan", "--root",
                              str(two_scans.root), "--out", str(tmp_path / "out"), "--weights", str(weights),
                              "--backbone", "vits14", "--device", "cpu", "--set", "features.block=1",
                              "--set", "features.crop_size=28"], stdout=log, stderr=subprocess.STDOUT, timeout=600)
    text = (tmp_path / "log").read_text()
    assert run.returncode == 0, text
    lines = re.findall(r"^features \(3rscan\): (\d)/2 scans, (\d+)/(\d+) frames \([\d.]+ frames/s\), (\d+) crops "
                       r"\([\d.]+ crops/s\), ETA (\d+:\d\d:\d\d|-:--:--)$", text, re.M)
    assert [n for n, *_ in lines] == ["1", "2"], text  # one at each scan's end, the first while it runs
    assert lines[0][4] != "-:--:--" and int(lines[0][1]) > 0 and int(lines[0][3]) > 0, lines
    assert lines[-1][4] == "0:00:00"
