"""Randomly initialised DINOv2 checkpoints under the official key names of facebookresearch/dinov2
(``dinov2/models/vision_transformer.py``, ``layers/block.py``, ``layers/attention.py``,
``layers/mlp.py``, ``layers/swiglu_ffn.py``), for the feature tests: no weights can be downloaded."""

from __future__ import annotations

from pathlib import Path

import torch


def official_state(width: int = 384, depth: int = 2, swiglu: bool = False, seed: int = 0) -> dict:
    """{official name: tensor} of a ViT-?/14 with ``depth`` blocks, a 37×37 position grid."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape, scale=0.02):
        return torch.randn(*shape, generator=g) * scale

    c = width
    state = {"cls_token": r(1, 1, c, scale=1.0), "pos_embed": r(1, 1 + 37 * 37, c, scale=0.5),
             "mask_token": torch.zeros(1, c), "patch_embed.proj.weight": r(c, 3, 14, 14, scale=0.05),
             "patch_embed.proj.bias": r(c), "norm.weight": 1 + r(c), "norm.bias": r(c)}
    hidden = (int(4 * c * 2 / 3) + 7) // 8 * 8
    for i in range(depth):
        b = f"blocks.{i}."
        state |= {b + "norm1.weight": 1 + r(c, scale=0.1), b + "norm1.bias": r(c, scale=0.1),
                  b + "attn.qkv.weight": r(3 * c, c, scale=0.1), b + "attn.qkv.bias": r(3 * c, scale=0.1),
                  b + "attn.proj.weight": r(c, c), b + "attn.proj.bias": r(c),
                  b + "ls1.gamma": 1 + r(c), b + "norm2.weight": 1 + r(c), b + "norm2.bias": r(c),
                  b + "ls2.gamma": 1 + r(c)}
        if swiglu:
            state |= {b + "mlp.w12.weight": r(2 * hidden, c), b + "mlp.w12.bias": r(2 * hidden),
                      b + "mlp.w3.weight": r(c, hidden), b + "mlp.w3.bias": r(c)}
        else:
            state |= {b + "mlp.fc1.weight": r(4 * c, c), b + "mlp.fc1.bias": r(4 * c),
                      b + "mlp.fc2.weight": r(c, 4 * c), b + "mlp.fc2.bias": r(c)}
    return state


def save_official(path: Path, **kwargs) -> Path:
    """``torch.save`` the state dict, as torch.hub caches ``dinov2_vit?14_pretrain.pth``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(official_state(**kwargs), path)
    return path
