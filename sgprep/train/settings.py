"""Hyper-parameters of ``sgprep train-minimal`` and the node modalities it knows."""

from __future__ import annotations

from dataclasses import dataclass

#: Node modalities: Points (PointNet), Image views, Attributes, Structure, Relationships.
MODALITIES = ("P", "I", "A", "S", "R")


@dataclass
class TrainSettings:
    """Hyper-parameters of ``train-minimal`` (defaults suit the synthetic data)."""

    epochs: int = 40
    dim: int = 128
    batch: int = 8
    lr: float = 3e-3
    tau: float = 0.035  # the paper's τ in f = exp(−δ/τ), δ = (1 − cos)/2: exp(cos/0.07) up to a constant
    alpha: float = 0.5  # weight of the static loss: L = α·static + (1 − α)·temporal
    loss: str = "paper"  # the loss form, "paper" or "v1" (sgprep.train.loss)
    modalities: str = "PIASR"
    resolution: int = 64
    candidates: int = 10
    frame: str = "reference"  # rescan graphs in their reference scan's frame ("scan": their own)
    seed: int = 0
    patch_table: str = "patch_features"  # patch features read (`sgprep features`: patch_tokens)
    view_table: str = "object_view_features"  # object image features read (`sgprep features`: object_embeddings)
