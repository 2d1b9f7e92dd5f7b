"""The frozen DINOv2 backbone: transformers' ``Dinov2Model`` built from the backbone name on the
``meta`` device (no random init), the checkpoint's needed tensors assigned to it (never copied
beside a second model), cut after the block read, one facet read by a hook that also ends the
forward there, at one compute precision.

Precisions (docs/features.md): ``float32`` (TF32 off: the exact numbers), ``tf32`` (CUDA matmuls and
convolutions in TF32; on CPU the same as float32), ``bfloat16`` and ``float16`` (autocast; allowed on
CPU so tests cover them, where they are slower). ``auto`` is resolved by
:mod:`sgprep.features.precision` before the run.

torch and transformers are imported only when a model is built (``pip install 'sgprep[features]'``).
"""

from __future__ import annotations

import math
import os
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from sgprep.errors import DataError
from sgprep.features.checkpoint import BACKBONES, check_state, needed_weights

PATCH = 14
GRID = 37  # the checkpoints' position grid: trained at 518 px
FACETS = ("value", "key", "query", "token")
PRECISIONS = ("float32", "tf32", "bfloat16", "float16")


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


@dataclass(frozen=True)
class Spec:
    """What identifies a built backbone: plain data, so a job pickles to any worker. ``precision``
    is a resolved one of :data:`PRECISIONS` (never ``auto``)."""

    backbone: str
    weights: str
    sha256: str
    block: int
    facet: str
    device: str
    precision: str = "float32"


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


def check_weights(spec: Spec) -> int:
    """Read and check ``spec``'s checkpoint as a worker will (format, float and finite values, keys,
    shapes) against a model built on the ``meta`` device, which holds no memory; keep nothing.
    Returns the blocks the file holds. One DataError for a bad file or block."""
    return _weights(spec)[2]


def _weights(spec: Spec):
    """(the meta-device model, its needed tensors, the blocks in the file), checked."""
    import torch
    from transformers import Dinov2Model

    depth = BACKBONES[spec.backbone][1]
    if not 0 <= spec.block < depth:
        raise DataError("features.block", f"block {spec.block} is not in {spec.backbone}'s 0…{depth - 1}",
                        "set --set features.block=N")
    path = Path(spec.weights)
    state, found = needed_weights(path, spec.backbone, spec.block + 1)
    with torch.device("meta"):  # shapes only: no memory, no random init
        model = Dinov2Model(hf_config(spec.backbone, spec.block + 1))  # later blocks are never needed
    expected = model.state_dict()
    check_state(path, state, expected, spec.backbone, found)
    return model, {k: v for k, v in state.items() if k in expected}, found


class _Stop(Exception):
    """Raised by the facet's hook: nothing after the facet of the block read changes the output."""


class Backbone:
    """A frozen DINOv2 truncated after the block read, returning that block's facet.

    ``__call__`` takes (B, 3, H, W) float32 normalised images, :meth:`encode` (B, H, W, 3) uint8
    pixels normalised on the device (H, W multiples of 14); both return (B, 1 + H/14·W/14, C)
    float32 tokens, CLS first, patches row-major, L2-normalised per token when ``l2_norm`` (what
    the original's ``DinoV2ExtractFeatures`` returns before dropping CLS), or only (B, 1, C) CLS
    rows with ``cls_only``.
    """

    def __init__(self, spec: Spec):
        import torch

        model, state, self.blocks_in_file = _weights(spec)
        # the file's tensors become the parameters (mmap-backed for a torch zip file): no copy on CPU
        model.load_state_dict(state, strict=False, assign=True)
        token = model.embeddings.mask_token  # unused without masks, absent from some files
        if token.is_meta:
            model.embeddings.mask_token = torch.nn.Parameter(torch.zeros(token.shape), requires_grad=False)
        model.embeddings.interpolate_pos_encoding = self._positions  # DINOv2's own interpolation
        self.device = resolve_device(spec.device)  # on the worker that runs it
        with gpu_lock(self.device):
            if self.device == "cuda":
                self.device = pick_gpu()
            self.model = model.eval().requires_grad_(False).to(self.device)
        self.spec, self.precision, self.torch = spec, spec.precision, torch
        self._out: list = []
        layer = model.encoder.layer[spec.block]
        module = layer if spec.facet == "token" else getattr(layer.attention, spec.facet[0] + "_proj")
        module.register_forward_hook(self._capture)

    def _capture(self, _module, _inputs, out):
        self._out.append(out[0] if isinstance(out, tuple) else out)
        raise _Stop

    def _positions(self, embeddings, height: int, width: int):
        return official_pos_embed(self.model.embeddings.position_embeddings, height // PATCH, width // PATCH)

    def __call__(self, images: np.ndarray, l2_norm: bool = True, cls_only: bool = False) -> np.ndarray:
        """(B, 3, H, W) float32 normalised images → (B, 1 + (H/14)(W/14), C) float32 numpy."""
        if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] % PATCH or images.shape[3] % PATCH:
            raise ValueError(f"images must be (B, 3, H, W) with H, W multiples of {PATCH}, got {images.shape}")
        return self._forward(self._to_device(images), l2_norm, cls_only)

    def encode(self, pixels: np.ndarray, mean, std, l2_norm: bool = True, cls_only: bool = False) -> np.ndarray:
        """(B, H, W, 3) uint8 pixels → tokens as :meth:`__call__`, normalised on the device as
        ``images.normalise`` does on the host (``(x/255 − mean)/std`` in float32, bit for bit): a
        quarter of the bytes cross to the device."""
        if pixels.ndim != 4 or pixels.shape[3] != 3 or pixels.dtype != np.uint8 \
                or pixels.shape[1] % PATCH or pixels.shape[2] % PATCH:
            raise ValueError(f"pixels must be (B, H, W, 3) uint8 with H, W multiples of {PATCH}, got "
                             f"{pixels.shape} {pixels.dtype}")
        torch = self.torch
        with torch.inference_mode():
            x = self._to_device(pixels).permute(0, 3, 1, 2).float()
            x = x / torch.tensor(255.0, device=x.device)
            x = (x - torch.tensor(mean, dtype=torch.float32, device=x.device)[:, None, None]) \
                / torch.tensor(std, dtype=torch.float32, device=x.device)[:, None, None]
            return self._forward(x.contiguous(), l2_norm, cls_only)

    def _to_device(self, array: np.ndarray):
        """A host array on the device: through pinned memory and a non-blocking copy on CUDA."""
        x = self.torch.from_numpy(np.ascontiguousarray(array))
        if self.device.startswith("cuda"):
            return x.pin_memory().to(self.device, non_blocking=True)
        return x

    def _forward(self, x, l2_norm: bool, cls_only: bool) -> np.ndarray:
        torch = self.torch
        self._out.clear()
        with torch.inference_mode(), self._precision():
            try:
                self.model(pixel_values=x)
            except _Stop:
                pass
            tokens = self._out[0][:, :1] if cls_only else self._out[0]  # only what is kept comes back
            tokens = tokens.float()
            if l2_norm:
                tokens = torch.nn.functional.normalize(tokens, dim=-1)
        return tokens.cpu().numpy()

    @contextmanager
    def _precision(self):
        """The compute mode of :attr:`precision` around one forward; float32 sets TF32 off on CUDA
        (cuDNN's default is on), so it is float32's exact numbers on every device."""
        torch, cuda = self.torch, self.device.startswith("cuda")
        flags = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
        if cuda:
            torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = self.precision == "tf32"
        half = self.precision in ("bfloat16", "float16")
        try:
            with torch.autocast("cuda" if cuda else "cpu", getattr(torch, self.precision)) if half else nullcontext():
                yield
        finally:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = flags


def load_backbone(spec: Spec) -> Backbone:
    """The backbone of ``spec``, built once per process (workers reuse it across scans, and a
    calibration's model is the run's: only the compute precision differs)."""
    model = _built(replace(spec, precision="float32"))
    model.precision = spec.precision
    return model


@lru_cache(maxsize=1)
def _built(spec: Spec) -> Backbone:
    return Backbone(spec)


def release_backbones() -> None:
    """Drop this process's model (and its GPU memory): workers elsewhere hold their own."""
    _built.cache_clear()
    import gc

    gc.collect()
    import torch

    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def resolve_device(device: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without one is a DataError."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda", "torch sees no CUDA device here", "use --device cpu, or a CUDA build of torch")
    return device


#: where workers of one machine take turns choosing a GPU
GPU_LOCK = Path(os.environ.get("TMPDIR", "/tmp")) / f"sgprep-gpu-{os.getuid() if hasattr(os, 'getuid') else 0}.lock"


@contextmanager
def gpu_lock(device: str):
    """Held while a worker picks a GPU and moves its model there, so the next worker sees it taken."""
    if not device.startswith("cuda"):
        yield
        return
    import fcntl

    with open(GPU_LOCK, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def pick_gpu(free=None) -> str:
    """``cuda:i`` of the visible GPU with the most free memory (``free()``: [bytes per GPU], default
    torch's ``mem_get_info``): with ``--jobs N`` on a node of N GPUs each worker, loading its model
    under :func:`gpu_lock`, takes a GPU no other worker holds. ``cuda`` when there is one."""
    import torch

    count = torch.cuda.device_count() if free is None else None
    if free is None and count <= 1:
        return "cuda"
    memory = free() if free is not None else [torch.cuda.mem_get_info(i)[0] for i in range(count)]
    return f"cuda:{int(np.argmax(memory))}"
