"""``train-minimal``'s evaluation: embed the held-out frames and every scene graph with the trained
encoders, then report through the same protocol as ``sgprep evaluate``
(:func:`sgprep.train.benchmark.evaluate_embeddings`), beside two untrained reference rows: the
same model at 0 epochs, and the raw-descriptor matcher (below).

**Raw-descriptor matcher.** Each patch's input descriptor compared with each node's image-view
descriptor as they are, no learning: the first W numbers of the patch descriptor against the view
descriptor of width W. For the built-in descriptors (:mod:`sgprep.train.features`) both begin with
the same 4×4 grid of mean RGB, so it is a colour matcher; it exists only when the graphs carry
view descriptors (modality I) no wider than the patch descriptors.
"""

from __future__ import annotations

import torch

from sgprep.train.benchmark import Options, evaluate_embeddings
from sgprep.train.data import FrameMapDataset
from sgprep.train.index import ShardIndex
from sgprep.train.inputs import HELD_OUT
from sgprep.train.settings import TrainSettings


def held_out_features(out, dataset: str, index: ShardIndex, s: TrainSettings) -> dict:
    """(scan id, frame) → (P, dims) patch descriptors of every val and test frame."""
    features = {}
    for split in HELD_OUT:
        if index.split_scans(split):
            for item in FrameMapDataset(out, dataset, split, out / dataset / s.patch_table, 1, s.seed):
                features[(item["scan_id"], item["frame_idx"])] = item["patch_features"]
    return features


def embed(features: dict, graphs: dict, patch_enc, node_enc) -> tuple[dict, dict]:
    """Patch embeddings (flat, per held-out frame) and node embeddings (ids, (M, D)) of the encoders."""
    with torch.no_grad():
        nodes = {k: (g["ids"], node_enc({m: torch.from_numpy(g[m]) for m in node_enc.mods}).numpy())
                 for k, g in graphs.items()}
        patches = {k: patch_enc(f).numpy().reshape(-1) for k, f in features.items()}
    return patches, nodes


def raw_matcher(features: dict, graphs: dict) -> tuple[dict, dict] | None:
    """The raw-descriptor matcher's embeddings (module docstring), or None without view descriptors."""
    first = next(iter(graphs.values()))
    if "I" not in first or first["I"].shape[1] > next(iter(features.values())).shape[1]:
        return None
    width = first["I"].shape[1]
    patches = {k: f[:, :width].numpy().reshape(-1) for k, f in features.items()}
    return patches, {k: (g["ids"], g["I"]) for k, g in graphs.items()}


def evaluate(out, dataset: str, features: dict, graphs: dict, trained: tuple, untrained: tuple,
             s: TrainSettings) -> dict:
    """Room retrieval of the trained encoders on the val and test frames (docs/data.md), with the
    untrained model and the raw-descriptor matcher as reference rows; ``trained``/``untrained``:
    (patch embeddings, node embeddings) from :func:`embed`."""
    baselines = {"untrained_model": untrained}
    raw = raw_matcher(features, graphs)
    if raw is not None:
        baselines["raw_descriptor_matcher"] = raw
    options = Options(s.seed, map_images="I" in s.modalities, sources=("train-minimal's patch encoder",
                                                                       "train-minimal's node encoder"))
    return evaluate_embeddings(out, dataset, *trained, options, baselines)
