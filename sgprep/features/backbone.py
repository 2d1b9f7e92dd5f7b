"""The frozen DINOv2 backbone: transformers' ``Dinov2Model`` built from the backbone name, its
weights read from a local checkpoint (never downloaded), and one block's facet read by a hook.

Checkpoints accepted (docs/features.md): the official ``dinov2_vit?14_pretrain.pth`` as torch.hub
caches it (names of ``facebookresearch/dinov2``: ``blocks.N.attn.qkv``, ``blocks.N.ls1.gamma``,
``blocks.N.mlp.w12`` …), timm's ``vit_*_patch14_dinov2`` safetensors (the same names, SwiGLU as
``mlp.fc1/fc2``), and Hugging Face's ``facebook/dinov2-*`` safetensors (old or current
transformers names). Every one is mapped to the current transformers names here, then checked
key by key and shape by shape, so a wrong file fails with one line before any frame is read.

torch and transformers are imported only when a model is built (``pip install 'sgprep[features]'``).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from sgprep.errors import DataError

#: name → (width, depth, heads, SwiGLU FFN, hub name, HF repo, timm name), as dinov2/hub/backbones.py.
BACKBONES = {
    "vits14": (384, 12, 6, False, "dinov2_vits14", "facebook/dinov2-small", "vit_small_patch14_dinov2.lvd142m"),
    "vitb14": (768, 12, 12, False, "dinov2_vitb14", "facebook/dinov2-base", "vit_base_patch14_dinov2.lvd142m"),
    "vitl14": (1024, 24, 16, False, "dinov2_vitl14", "facebook/dinov2-large", "vit_large_patch14_dinov2.lvd142m"),
    "vitg14": (1536, 40, 24, True, "dinov2_vitg14", "facebook/dinov2-giant", "vit_giant_patch14_dinov2.lvd142m"),
}
PATCH = 14
GRID = 37  # the checkpoints' position grid: trained at 518 px
FACETS = ("value", "key", "query", "token")


def default_block(backbone: str, block: int | None) -> int:
    """The block read: ``block`` when given (negative counts from the end), else 31 for vitg14 (the
    original's, of 40) and the same relative depth, ``int(depth·31/40)``, for the others."""
    depth = BACKBONES[backbone][1]
    if block is None:
        return depth * 31 // 40
    return block + depth if block < 0 else block


def hf_config(backbone: str, blocks: int):
    """The transformers ``Dinov2Config`` of ``backbone`` with its first ``blocks`` blocks."""
    from transformers import Dinov2Config

    width, _, heads, swiglu, *_ = BACKBONES[backbone]
    cfg = Dinov2Config(hidden_size=width, num_hidden_layers=blocks, num_attention_heads=heads, mlp_ratio=4,
                       patch_size=PATCH, image_size=PATCH * GRID, layerscale_value=1.0, use_swiglu_ffn=swiglu,
                       layer_norm_eps=1e-6, qkv_bias=True, hidden_act="gelu", drop_path_rate=0.0,
                       attn_implementation="sdpa")
    return cfg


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
    if any("reg_token" in k or "register_tokens" in k for k in state):
        raise ValueError("DINOv2 with registers (…14_reg) is not supported")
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


def read_checkpoint(path: Path) -> dict:
    """The tensors of a ``.pth``/``.pt`` (torch, weights only) or ``.safetensors`` file, unwrapped from
    a ``{"model"|"state_dict"|"teacher": …}`` wrapper. Unreadable files raise one-line DataErrors."""
    fix = "pass --weights an official dinov2_vit?14_pretrain.pth or a timm/HF model.safetensors (docs/features.md)"
    if not path.is_file():
        raise DataError(path, "is missing", fix)
    import torch

    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch/safetensors raise many types for a bad file
        raise DataError(path, f"is not a readable checkpoint ({type(err).__name__}: {str(err)[:120]})",
                        "it may be truncated or another format: download it again; " + fix) from None
    for wrapper in ("model", "state_dict", "teacher"):
        if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
            state = state[wrapper]
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(path, "holds no state dict of tensors", fix)
    return state


def check_state(path: Path, state: dict, expected: dict, backbone: str) -> None:
    """Raise one DataError when ``state`` (transformers names) does not fit ``expected`` (the model's
    own state dict): naming the backbone the file holds when it is another one."""
    width = _width(state)
    found = _depth(state)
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


# -- the model --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Spec:
    """What identifies a built backbone: plain data, so a job pickles to any worker."""

    backbone: str
    weights: str
    sha256: str
    block: int
    facet: str
    device: str


def official_pos_embed(pos: "torch.Tensor", rows: int, cols: int) -> "torch.Tensor":
    """(1, 1 + M², C) position embeddings → (1, 1 + rows·cols, C), as DINOv2's own
    ``interpolate_pos_encoding`` does it (bicubic, ``scale_factor`` with its 0.1 offset, float32).
    transformers interpolates to ``size`` instead, which samples other points, so this one is used."""
    import torch
    from torch.nn import functional as F

    grid = int(math.sqrt(pos.shape[1] - 1))
    if rows == cols == grid:
        return pos
    patch = pos[:, 1:].float().reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
    patch = F.interpolate(patch, mode="bicubic", antialias=False,
                          scale_factor=((rows + 0.1) / grid, (cols + 0.1) / grid))
    assert patch.shape[-2:] == (rows, cols)
    return torch.cat((pos[:, :1].float(), patch.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)), 1).to(pos.dtype)


class Backbone:
    """A frozen DINOv2 truncated after the block read, returning that block's facet.

    ``__call__`` takes (B, 3, H, W) float32 normalised images (H, W multiples of 14) and returns
    (B, 1 + H/14·W/14, C) float32 tokens, CLS first, patches row-major, L2-normalised per token when
    ``l2_norm`` (what the original's ``DinoV2ExtractFeatures`` returns before dropping CLS).
    """

    def __init__(self, spec: Spec):
        import torch
        from transformers import Dinov2Model

        path = Path(spec.weights)
        try:
            state = to_transformers(read_checkpoint(path), BACKBONES[spec.backbone][3])
        except ValueError as err:
            raise DataError(path, str(err), "pass the weights of a model without registers") from None
        if not 0 <= spec.block < BACKBONES[spec.backbone][1]:
            raise DataError("features.block", f"block {spec.block} is not in {spec.backbone}'s 0…"
                            f"{BACKBONES[spec.backbone][1] - 1}", "set --set features.block=N")
        depth = _depth(state)
        model = Dinov2Model(hf_config(spec.backbone, spec.block + 1))  # later blocks are never needed
        expected = model.state_dict()
        check_state(path, state, expected, spec.backbone)
        model.load_state_dict({k: v for k, v in state.items() if k in expected}, strict=False)
        model.embeddings.interpolate_pos_encoding = self._positions  # DINOv2's own interpolation
        self.device = resolve_device(spec.device)  # on the worker that runs it
        self.model, self.spec, self.blocks_in_file = model.eval().to(self.device), spec, depth
        self._out: list = []
        layer = model.encoder.layer[spec.block]
        module = layer if spec.facet == "token" else getattr(layer.attention, spec.facet[0] + "_proj")
        module.register_forward_hook(lambda _m, _i, out: self._out.append(out))
        self.torch = torch

    def _positions(self, embeddings, height: int, width: int):
        return official_pos_embed(self.model.embeddings.position_embeddings, height // PATCH, width // PATCH)

    def __call__(self, images: np.ndarray, l2_norm: bool = True) -> np.ndarray:
        """(B, 3, H, W) float32 → (B, 1 + (H/14)(W/14), C) float32 numpy."""
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % PATCH or images.shape[3] % PATCH:
            raise ValueError(f"images must be (B, 3, H, W) with H, W multiples of {PATCH}, got {images.shape}")
        torch = self.torch
        self._out.clear()
        with torch.inference_mode():
            self.model(pixel_values=torch.from_numpy(np.ascontiguousarray(images)).to(self.device))
            tokens = self._out[0].float()
            if l2_norm:
                tokens = torch.nn.functional.normalize(tokens, dim=-1)
        return tokens.cpu().numpy()


@lru_cache(maxsize=1)
def load_backbone(spec: Spec) -> Backbone:
    """The backbone of ``spec``, built once per process (workers reuse it across scans)."""
    return Backbone(spec)


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is a DataError."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda", "torch sees no CUDA device here", "use --device cpu, or a CUDA build of torch")
    return device
