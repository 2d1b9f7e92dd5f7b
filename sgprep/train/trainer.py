"""``sgprep train-minimal``: a small SceneGraphLoc-style model trained on the shards, end to end.

Patches (built-in descriptors or user features) and scene-graph nodes are embedded into one
space; a query frame retrieves the scan whose graph its patches match best. The models follow the
paper in small: a patch MLP; a node encoder fusing point cloud (PointNet), image views (a
descriptor of the top-K view crops), attribute and relationship bags of words and structure
(relative translation to the root) with learned softmax
modality weights and a fusion MLP; cosine similarity; the bi-directional N-pair loss, static +
temporal (α = 0.5), temperature τ, the paper's form or sgprep's first (``loss``), negatives from
each image's N candidate graphs (:mod:`.loss`).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import torch

from sgprep.store.shards import refuse_link, replacing, write_text_atomic
from sgprep.train.data import FrameDataset
from sgprep.train.index import ShardIndex, load_graphs
from sgprep.train.evaluate import embed, evaluate, held_out_features
from sgprep.train.loss import batch_loss
from sgprep.train.model import build_models
from sgprep.train.settings import MODALITIES, TrainSettings


def train(out: Path, dataset: str, s: TrainSettings, report_path: Path | None = None) -> dict:
    """Train on the ``train`` split, evaluate room retrieval on the rest; returns the report (and
    writes it, with a checkpoint beside it, to ``report_path``).

    torch runs on one thread here, whatever the machine: a multi-threaded sum adds in an order that
    depends on the thread count, and the trained model with it (issue 23: one seed gave R@1 0.600 on 2
    threads, 0.633 on 1). So the same seed, torch build and CPU give the same report on any
    machine's thread count; the models are small enough that one thread costs little."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(out, dataset, s, report_path)
    finally:
        torch.set_num_threads(threads)


def _train(out: Path, dataset: str, s: TrainSettings, report_path: Path | None) -> dict:
    for path in (report_path, report_path.with_suffix(".pt")) if report_path else ():
        refuse_link(path)  # before the training, not after it
    torch.manual_seed(s.seed)
    torch.use_deterministic_algorithms(True)
    out = Path(out)
    index = ShardIndex(out, dataset)
    train_set = FrameDataset(out, dataset, "train", out / dataset / s.patch_table, s.candidates, s.seed, shuffle=True)
    views = out / dataset / s.view_table if "I" in s.modalities else None
    graphs = load_graphs(out, dataset, index.scans, s.resolution, views, s.frame)
    mods = [m for m in MODALITIES if m in s.modalities]
    dims = {m: graphs[index.scans[0]][m].shape[-1] for m in mods}
    patch_enc, node_enc = build_models(train_set.feature_dims(), dims, s)
    opt = torch.optim.Adam(list(patch_enc.parameters()) + list(node_enc.parameters()), lr=s.lr)
    tensors = {k: {m: torch.from_numpy(g[m]) for m in mods} for k, g in graphs.items()}
    features = held_out_features(out, dataset, index, s)
    untrained = embed(features, graphs, patch_enc, node_enc)  # the model at 0 epochs: a reference row
    history = []
    for epoch in range(s.epochs):
        train_set.set_epoch(epoch)
        total, items = 0.0, iter(train_set)
        while batch := list(itertools.islice(items, s.batch)):
            loss = _batch_loss(batch, graphs, tensors, patch_enc, node_enc, s)
            if loss is None:
                continue
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach())
        history.append(round(total, 6))
    trained = embed(features, graphs, patch_enc, node_enc)
    report = {"settings": s.__dict__, "loss": history, **evaluate(out, dataset, features, graphs, trained, untrained, s)}
    if report_path is not None:
        write_text_atomic(report_path, json.dumps(report, indent=1) + "\n")
        with replacing(report_path.with_suffix(".pt")) as fh:
            torch.save({"patch": patch_enc.state_dict(), "node": node_enc.state_dict(), "settings": s.__dict__}, fh)
    return report


def _batch_loss(items: list[dict], graphs: dict, tensors: dict, patch_enc, node_enc, s: TrainSettings):
    """The batch's loss (:func:`sgprep.train.loss.batch_loss`), encoding each scan it needs once."""
    wanted = {it["scan_id"] for it in items} | {c for it in items for c in it["candidates"]}
    if "labels_reference" in items[0]:
        wanted |= {it["temporal_scan"] for it in items} - {None}
    node_emb = {scan: node_enc(tensors[scan]) for scan in sorted(wanted)}
    node_ids = {scan: torch.as_tensor(graphs[scan]["ids"], dtype=torch.int64) for scan in node_emb}
    patch_emb = patch_enc(torch.cat([it["patch_features"] for it in items]))
    return batch_loss(items, patch_emb, node_emb, node_ids, s.alpha, s.tau, s.loss)
