"""``features.precision: auto``: measure, do not guess. How far a faster compute mode strays from
float32 depends on the weights (random ViT-S: bfloat16 keeps every token within cosine 0.99998; a
high-gain ViT-g init: bfloat16 0.79, float16 0.98), so the choice is made on the user's own
checkpoint and frames: a calibration batch (frames and crops of the first scan) in float32 and in
each faster mode, timed; the fastest mode whose worst token cosine against float32 is at least
``min_cosine`` wins, float32 when none does (docs/features.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

#: modes tried against float32, on each device (TF32 is float32 on a CPU)
CANDIDATES = {"cuda": ("tf32", "bfloat16", "float16"), "cpu": ("bfloat16", "float16")}


@dataclass(frozen=True)
class Measured:
    """One mode on the calibration batch: seconds per forward and the worst token cosine vs float32."""

    mode: str
    seconds: float
    worst_cosine: float


def worst_cosine(a: np.ndarray, b: np.ndarray) -> float:
    """The smallest cosine between matching rows of (N, D) ``a`` and ``b`` (a zero row counts as 0)."""
    dot = (a.astype(np.float64) * b).sum(1)
    norm = np.linalg.norm(a.astype(np.float64), axis=1) * np.linalg.norm(b.astype(np.float64), axis=1)
    cos = np.where(norm > 0, dot / np.where(norm > 0, norm, 1), 0.0)
    cos = np.where(np.isfinite(cos), np.minimum(cos, 1.0), -1.0)  # an overflow (inf, NaN) is the worst agreement
    return float(cos.min()) if cos.size else 1.0


def _tokens(model, frames: np.ndarray, crops: np.ndarray, mean, std) -> np.ndarray:
    """(N, D): every frame token and every crop's CLS token of the batch, not L2-normalised."""
    out = []
    if len(frames):
        out.append(model.encode(frames, mean, std, l2_norm=False).reshape(-1, model.model.config.hidden_size))
    if len(crops):
        out.append(model.encode(crops, mean, std, l2_norm=False, cls_only=True)[:, 0])
    return np.concatenate(out)


def measure(model, frames: np.ndarray, crops: np.ndarray, mean, std, modes) -> list[Measured]:
    """float32 and each of ``modes`` on (F, H, W, 3) ``frames`` and (C, S, S, 3) ``crops`` uint8
    pixels: each run once to warm up, then timed; ``model`` is left in float32."""
    found, reference = [], None
    try:
        for mode in ("float32", *modes):
            model.precision = mode
            _tokens(model, frames, crops, mean, std)  # warm-up: kernels chosen, caches filled
            start = time.perf_counter()
            tokens = _tokens(model, frames, crops, mean, std)
            seconds = time.perf_counter() - start
            reference = tokens if reference is None else reference
            found.append(Measured(mode, seconds, 1.0 if mode == "float32" else worst_cosine(reference, tokens)))
    finally:
        model.precision = "float32"
    return found


def choose(measured: list[Measured], min_cosine: float) -> tuple[Measured, str]:
    """The fastest measured mode whose worst cosine is at least ``min_cosine`` (float32 always is),
    and one sentence saying why."""
    table = ", ".join(f"{m.mode} {m.seconds * 1e3:.0f} ms worst cosine {m.worst_cosine:.5f}" for m in measured)
    chosen = min((m for m in measured if m.worst_cosine >= min_cosine), key=lambda m: m.seconds)
    if chosen.mode == "float32":
        why = f"no faster mode keeps every token within cosine {min_cosine} of float32" \
            if any(m.seconds < chosen.seconds for m in measured) else "it was the fastest"
    else:
        why = f"the fastest mode whose worst token cosine vs float32 is at least {min_cosine}"
    return chosen, f"precision auto: {chosen.mode}, {why} (calibration batch: {table})"
