"""The small SceneGraphLoc-style encoders of ``train-minimal``: a patch MLP, and a node encoder
fusing point cloud (PointNet), image views, attribute and relationship bags of words and structure
(translation to the root) with learned softmax modality weights and a fusion MLP. Both output
unit vectors, compared by cosine similarity.
"""

from __future__ import annotations

import torch
from torch import nn

from sgprep.train.settings import MODALITIES, TrainSettings


def mlp(inputs: int, outputs: int) -> nn.Sequential:
    """Two layers, 128 hidden units."""
    return nn.Sequential(nn.Linear(inputs, 128), nn.ReLU(), nn.Linear(128, outputs))


class NodeEncoder(nn.Module):
    """Graph tensors (``P`` (N, n, 3) and ``I``/``A``/``S``/``R`` (N, dims)) → (N, dim) unit embeddings."""

    def __init__(self, dims: dict[str, int], s: TrainSettings):
        super().__init__()
        self.mods = [m for m in MODALITIES if m in s.modalities]
        self.point = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, s.dim))
        self.enc = nn.ModuleDict({m: mlp(dims[m], s.dim) for m in self.mods if m != "P"})
        self.weights = nn.Parameter(torch.zeros(len(self.mods)))  # learned softmax modality weights
        self.fuse = mlp(s.dim, s.dim)

    def forward(self, g):
        feats = []
        for m in self.mods:
            f = self.point(g["P"]).max(1).values if m == "P" else self.enc[m](g[m])
            feats.append(nn.functional.normalize(f, dim=-1))
        w = torch.softmax(self.weights, 0)
        fused = sum(wi * f for wi, f in zip(w, feats))
        return nn.functional.normalize(self.fuse(fused), dim=-1)


class PatchEncoder(nn.Module):
    """(M, feat_dim) patch descriptors → (M, dim) unit embeddings."""

    def __init__(self, feat_dim: int, s: TrainSettings):
        super().__init__()
        self.net = mlp(feat_dim, s.dim)

    def forward(self, x):
        return nn.functional.normalize(self.net(x), dim=-1)


def build_models(feat_dim: int, dims: dict[str, int], s: TrainSettings) -> tuple[PatchEncoder, NodeEncoder]:
    """The two encoders, patch first (parameters created in that order: seeded runs reproduce)."""
    return PatchEncoder(feat_dim, s), NodeEncoder(dims, s)
