"""``train-minimal``'s evaluation: embed the held-out frames and every scene graph with the trained
encoders, then report through the same protocol as ``sgprep evaluate``
(:func:`sgprep.train.benchmark.evaluate_embeddings`).
"""

from __future__ import annotations

import torch

from sgprep.train.benchmark import HELD_OUT, evaluate_embeddings
from sgprep.train.data import FrameMapDataset
from sgprep.train.index import ShardIndex
from sgprep.train.settings import TrainSettings


def evaluate(out, dataset, index: ShardIndex, graphs, patch_enc, node_enc, s: TrainSettings) -> dict:
    """Room retrieval of the trained encoders on the val and test frames (docs/data.md)."""
    with torch.no_grad():
        nodes = {k: (g["ids"], node_enc({m: torch.from_numpy(g[m]) for m in node_enc.mods}).numpy())
                 for k, g in graphs.items()}
        patches = {}
        for split in HELD_OUT:
            if index.split_scans(split):
                for item in FrameMapDataset(out, dataset, split, out / dataset / s.patch_table, 1, s.seed):
                    patches[(item["scan_id"], item["frame_idx"])] = patch_enc(item["patch_features"]).numpy().reshape(-1)
    return evaluate_embeddings(out, dataset, patches, nodes, s.seed)
