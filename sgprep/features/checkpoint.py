"""DINOv2 checkpoints: which file (``--weights``, else the local torch-hub / HF caches, never a
download), its format told by its first bytes (not its name), only the tensors a run needs read
from it, mapped to transformers' names and checked before any model exists.

Checkpoints accepted (docs/features.md): the official ``dinov2_vit?14_pretrain.pth`` as torch.hub
caches it (names of ``facebookresearch/dinov2``: ``blocks.N.attn.qkv``, ``blocks.N.ls1.gamma``,
``blocks.N.mlp.w12`` …), timm's ``vit_*_patch14_dinov2`` safetensors (the same names, SwiGLU as
``mlp.fc1/fc2``), and Hugging Face's ``facebook/dinov2-*`` safetensors (old or current
transformers names). Every one is mapped to the current transformers names here, then checked
key by key and shape by shape, so a wrong file fails with one line before any frame is read.

Only the blocks up to the one read are loaded: a safetensors file by key, a torch zip file
memory-mapped (``torch.load(mmap=True)``), so its other blocks are never read into memory. torch is
imported only when a checkpoint is read (``pip install 'sgprep[features]'``).
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

from sgprep.errors import DataError

#: name → (width, depth, heads, SwiGLU FFN, hub name, HF repo, timm name), as dinov2/hub/backbones.py.
BACKBONES = {
    "vits14": (384, 12, 6, False, "dinov2_vits14", "facebook/dinov2-small", "vit_small_patch14_dinov2.lvd142m"),
    "vitb14": (768, 12, 12, False, "dinov2_vitb14", "facebook/dinov2-base", "vit_base_patch14_dinov2.lvd142m"),
    "vitl14": (1024, 24, 16, False, "dinov2_vitl14", "facebook/dinov2-large", "vit_large_patch14_dinov2.lvd142m"),
    "vitg14": (1536, 40, 24, True, "dinov2_vitg14", "facebook/dinov2-giant", "vit_giant_patch14_dinov2.lvd142m"),
}
CHUNK = 1 << 20  # values checked finite at a time
FIX = "pass --weights an official dinov2_vit?14_pretrain.pth or a timm/HF model.safetensors (docs/features.md)"


# -- checkpoints ------------------------------------------------------------------------------------
_OFFICIAL = [  # official / timm name → current transformers name (regex, replacement)
    (r"^cls_token$", "embeddings.cls_token"), (r"^mask_token$", "embeddings.mask_token"),
    (r"^pos_embed$", "embeddings.position_embeddings"),
    (r"^patch_embed\.proj\.", "embeddings.patch_embeddings.projection."),
    (r"^blocks\.(\d+)\.norm1\.", r"encoder.layer.\1.norm1."), (r"^blocks\.(\d+)\.norm2\.", r"encoder.layer.\1.norm2."),
    (r"^blocks\.(\d+)\.attn\.proj\.", r"encoder.layer.\1.attention.o_proj."),
    (r"^blocks\.(\d+)\.ls1\.gamma$", r"encoder.layer.\1.layer_scale1.lambda1"),
    (r"^blocks\.(\d+)\.ls2\.gamma$", r"encoder.layer.\1.layer_scale2.lambda1"),
    (r"^blocks\.(\d+)\.mlp\.w3\.", r"encoder.layer.\1.mlp.down_proj."),
    (r"^norm\.", "layernorm."),
]
_HF_OLD = [  # transformers < 5 names (the facebook/dinov2-* files) → current names
    (r"\.attention\.attention\.query\.", ".attention.q_proj."), (r"\.attention\.attention\.key\.", ".attention.k_proj."),
    (r"\.attention\.attention\.value\.", ".attention.v_proj."), (r"\.attention\.output\.dense\.", ".attention.o_proj."),
    (r"\.mlp\.weights_out\.", ".mlp.down_proj."),
]


def to_transformers(state: dict, swiglu: bool) -> dict:
    """A DINOv2 state dict in official, timm or transformers names → current transformers names.

    Official fused ``attn.qkv`` (3C, C) splits into q, k, v in that order (DINOv2's
    ``qkv.reshape(B, N, 3, heads, C/heads)``); SwiGLU's packed ``w12`` / timm ``fc1`` splits into
    gate (first half, through SiLU) and up (second half), as ``silu(x1) * x2``."""
    state = {re.sub(r"^(backbone|dinov2|module)\.", "", k): v for k, v in state.items()}
    official = any(k.startswith("blocks.") for k in state)
    out = {}
    for key, value in state.items():
        if key.startswith("head.") or key in ("fc_norm.weight", "fc_norm.bias"):
            continue  # classifier heads are not part of the backbone
        qkv = re.match(r"^blocks\.(\d+)\.attn\.qkv\.(weight|bias)$", key)
        packed = re.match(r"^(?:blocks|encoder\.layer)\.(\d+)\.mlp\.(w12|weights_in|fc1)\.(weight|bias)$", key)
        if qkv:
            for name, part in zip(("q_proj", "k_proj", "v_proj"), value.chunk(3, 0)):
                out[f"encoder.layer.{qkv[1]}.attention.{name}.{qkv[2]}"] = part
        elif packed and (swiglu or packed[2] != "fc1"):
            for name, part in zip(("gate_proj", "up_proj"), value.chunk(2, 0)):
                out[f"encoder.layer.{packed[1]}.mlp.{name}.{packed[3]}"] = part
        else:
            for pattern, repl in _OFFICIAL if official else _HF_OLD:
                key = re.sub(pattern, repl, key)
            if official:  # a plain MLP keeps its fc1/fc2 names
                key = re.sub(r"^blocks\.(\d+)\.mlp\.fc([12])\.", r"encoder.layer.\1.mlp.fc\2.", key)
            out[key] = value
    if swiglu:  # timm's packed SwiGLU names its output layer fc2
        out = {re.sub(r"(encoder\.layer\.\d+\.mlp)\.fc2\.", r"\1.down_proj.", k): v for k, v in out.items()}
    if "embeddings.cls_token" in out and out["embeddings.cls_token"].dim() == 2:
        out["embeddings.cls_token"] = out["embeddings.cls_token"][None]
    return out


def file_problem(path: Path) -> str | None:
    """What keeps ``path`` from being a checkpoint file before it is opened, or None: missing, a
    folder (``--weights ""`` is the working directory), a FIFO or another non-regular file, empty."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "is missing"
    except OSError as err:
        return f"cannot be read ({err.strerror or err})"
    if stat.S_ISDIR(mode):
        return "is a directory, not a checkpoint file"
    if stat.S_ISFIFO(mode):
        return "is a named pipe (FIFO), not a checkpoint file"
    if not stat.S_ISREG(mode):
        return "is not a regular file (a device or socket), not a checkpoint file"
    return "is empty (0 bytes)" if os.stat(path).st_size == 0 else None


def checkpoint_format(path: Path) -> str:
    """``safetensors``, ``torch-zip`` (torch.save since 1.6) or ``torch-pickle`` (older torch.save),
    told by the file's first bytes, whatever its name; DataError for anything else."""
    problem = file_problem(path)
    if problem:
        raise DataError(path, problem, FIX)
    with open(path, "rb") as fh:
        head = fh.read(9)
    if head[:4] == b"PK\x03\x04":
        return "torch-zip"
    if len(head) == 9 and head[8:9] == b"{" and 1 < int.from_bytes(head[:8], "little") < os.path.getsize(path):
        return "safetensors"  # an 8-byte little-endian header length, then the JSON header
    if head[:1] == b"\x80":
        return "torch-pickle"
    raise DataError(path, "is not a readable checkpoint (its first bytes are neither safetensors nor a torch file)",
                    "it may be truncated or another format: download it again; " + FIX)


def _block(key: str) -> int | None:
    m = re.match(r"^(?:(?:backbone|dinov2|module)\.)?(?:blocks|encoder\.layer)\.(\d+)\.", key)
    return None if m is None else int(m[1])


class _Reader:
    """The tensors of a checkpoint read one key at a time: a safetensors file by key, a torch zip
    file memory-mapped (nothing read until used), an old pickle whole (it cannot be mapped)."""

    def __init__(self, path: Path):
        import torch

        self.path, self.format, self.torch = path, checkpoint_format(path), torch
        try:
            if self.format == "safetensors":
                from safetensors import safe_open

                self._file = safe_open(str(path), framework="pt")
                self.keys = list(self._file.keys())
                return
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=self.format == "torch-zip")
        except Exception as err:  # noqa: BLE001 - torch/safetensors raise many types for a bad file
            raise DataError(path, f"is not a readable checkpoint ({type(err).__name__}: {str(err)[:120]})",
                            "it may be truncated or another format: download it again; " + FIX) from None
        for wrapper in ("model", "state_dict", "teacher"):
            if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
                state = state[wrapper]
        if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise DataError(path, "holds no state dict of tensors", FIX)
        self._state, self.keys = state, list(state)

    def __getitem__(self, key: str):
        """One tensor, checked: floating point (an int8 file is quantised, not DINOv2's weights) and
        finite; float32 (a half-precision file is widened, as loading it into a float32 model did)."""
        try:
            tensor = self._file.get_tensor(key) if self.format == "safetensors" else self._state[key]
        except Exception as err:  # noqa: BLE001 - a truncated file fails here, on first read
            raise DataError(self.path, f"cannot read tensor {key} ({type(err).__name__}: {str(err)[:120]})",
                            "it may be truncated: download it again; " + FIX) from None
        if not tensor.is_floating_point():
            raise DataError(self.path, f"holds {key} as {str(tensor.dtype).replace('torch.', '')}, not floating-point "
                            "weights (a quantised file?)", "pass the float16/float32 checkpoint; " + FIX)
        # in slices: isfinite of a whole tensor makes temporaries as large as it
        flat = tensor.reshape(-1)
        if not all(bool(self.torch.isfinite(flat[i:i + CHUNK]).all()) for i in range(0, len(flat), CHUNK)):
            raise DataError(self.path, f"has NaN or inf values in {key}", "the file is damaged: download it again")
        return tensor.float()  # float32 already: the same tensor, no copy


def needed_weights(path: Path, backbone: str, blocks: int) -> tuple[dict, int]:
    """({transformers name: float32 tensor} of ``backbone``'s embeddings, its first ``blocks``
    blocks and final norm, read from ``path``; the number of blocks the file holds). Blocks past
    those are never read. Every bad file is one DataError naming it."""
    reader = _Reader(Path(path))
    if any("reg_token" in k or "register_tokens" in k for k in reader.keys):
        raise DataError(path, "DINOv2 with registers (…14_reg) is not supported",
                        "pass the weights of a model without registers")
    found = len({b for k in reader.keys if (b := _block(k)) is not None})
    keep = [k for k in reader.keys if (_block(k) is None or _block(k) < blocks)
            and not re.search(r"(^|\.)(head\.|fc_norm\.)", k)]
    return to_transformers({k: reader[k] for k in keep}, BACKBONES[backbone][3]), found


def held_backbone(path: Path) -> tuple[str | None, int | None]:
    """(the DINOv2 backbone of :data:`BACKBONES` a checkpoint holds, or None; its token width), told by
    its ``cls_token`` alone (each backbone has its own width): one tensor read, whatever the file's size."""
    reader = _Reader(Path(path))
    key = next((k for k in reader.keys if k.rsplit(".", 1)[-1] == "cls_token"), None)
    width = None if key is None else int(reader[key].shape[-1])
    return next((n for n, b in BACKBONES.items() if b[0] == width), None), width


def check_state(path: Path, state: dict, expected: dict, backbone: str, found: int | None = None) -> None:
    """Raise one DataError when ``state`` (transformers names) does not fit ``expected`` (the model's
    own state dict, shapes only: meta tensors do): naming the backbone the file holds when it is
    another one. ``found``: the blocks the file holds (default: those in ``state``)."""
    width = _width(state)
    found = _depth(state) if found is None else found
    if width is not None and width != BACKBONES[backbone][0]:
        other = next((n for n, b in BACKBONES.items() if b[0] == width), f"a {width}-wide ViT")
        raise DataError(path, f"holds DINOv2 {other} weights ({width}-dim tokens, {found} blocks), not {backbone}",
                        f"pass --backbone {other}" if other in BACKBONES else f"pass {backbone} weights")
    if 0 < found < _depth(expected):
        raise DataError(path, f"has {found} blocks, block {_depth(expected) - 1} is asked for",
                        "set --set features.block lower, or pass the full checkpoint")
    missing = [k for k in expected if k not in state and not k.endswith("mask_token")]
    if missing:
        raise DataError(path, f"is not a DINOv2 {backbone} checkpoint: it lacks {missing[0]} "
                        f"({len(missing)} of {len(expected)} tensors missing; {found} blocks found)",
                        "pass an official .pth or timm/HF .safetensors of that backbone (docs/features.md)")
    for key, tensor in expected.items():
        if key in state and tuple(state[key].shape) != tuple(tensor.shape):
            raise DataError(path, f"has {key} of shape {tuple(state[key].shape)}, {backbone} needs "
                            f"{tuple(tensor.shape)}", "pass weights of that backbone")


def _width(state: dict) -> int | None:
    cls = state.get("embeddings.cls_token")
    return None if cls is None else int(cls.shape[-1])


def _depth(state: dict) -> int:
    return len({m[1] for k in state if (m := re.match(r"^encoder\.layer\.(\d+)\.", k))})


def cache_candidates(backbone: str) -> list[Path]:
    """Where a checkpoint of ``backbone`` is looked for when ``--weights`` is not given: the torch-hub
    cache (``$TORCH_HOME/hub/checkpoints``) and the HF hub cache (``$HF_HUB_CACHE``) for the
    facebook and timm repositories. Only paths: nothing is fetched."""
    *_, hub, repo, timm = BACKBONES[backbone]
    torch_home = Path(os.environ.get("TORCH_HOME", Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")) / "torch"))
    hf = Path(os.environ.get("HF_HUB_CACHE") or Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "hub")
    out = [torch_home.expanduser() / "hub" / "checkpoints" / f"{hub}_pretrain.pth"]
    for name in (repo, f"timm/{timm}"):
        out.append(hf.expanduser() / f"models--{name.replace('/', '--')}" / "snapshots" / "*" / "model.safetensors")
    return out


def find_weights(backbone: str, weights: Path | None) -> Path:
    """``weights`` when given, else the first cached checkpoint of :func:`cache_candidates`; when there
    is none, one DataError naming every place looked and how to get the file."""
    if weights is not None:
        return Path(weights)
    looked = cache_candidates(backbone)
    for pattern in looked:
        found = sorted(pattern.parent.parent.glob(f"*/{pattern.name}")) if "*" in str(pattern) else \
            ([pattern] if pattern.is_file() else [])
        if found:
            return found[-1]
    hub, repo = BACKBONES[backbone][4:6]
    raise DataError("--weights", f"not given, and no {backbone} checkpoint in {', '.join(map(str, looked))}",
                    f"download https://dl.fbaipublicfiles.com/dinov2/{hub}/{hub}_pretrain.pth (or `hf download "
                    f"{repo} model.safetensors`) and pass --weights PATH; sgprep never downloads")


