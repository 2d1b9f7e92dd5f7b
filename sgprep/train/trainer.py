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
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from sgprep.store.shards import refuse_link, replacing, write_text_atomic
from sgprep.train.benchmark import Options, protocol_of, report_json
from sgprep.train.data import FrameDataset
from sgprep.train.index import ShardIndex, load_graphs
from sgprep.train.evaluate import embed, evaluate, held_out_features
from sgprep.train.inputs import queries_of
from sgprep.train.retrieval import retrieval
from sgprep.train.loss import batch_loss
from sgprep.train.model import build_models
from sgprep.train.settings import MODALITIES, TrainSettings


#: The held-out score shown per epoch: R@1 of the val split (test stays unseen until the end) in
#: its first scenario, among 10 scenes (all of them when fewer)
EPOCH_SCORE = ("val", "N10")


@dataclass
class Trained:
    """A finished run: its report (:func:`train`'s), the encoders, and their embeddings of the
    held-out frames and of every scene graph (:func:`sgprep.train.evaluate.embed`)."""

    report: dict
    patch_enc: torch.nn.Module
    node_enc: torch.nn.Module
    patches: dict
    nodes: dict


def train(out: Path, dataset: str, s: TrainSettings, report_path: Path | None = None,
          on_epoch: Callable[[int, float, float | None], None] | None = None) -> dict:
    """Train on the ``train`` split, evaluate room retrieval on the rest; returns the report (and
    writes it, with a checkpoint beside it, to ``report_path``: docs/data.md § report.pt).
    ``on_epoch(epoch, loss, held-out R@1 or None)`` is called after each epoch (:data:`EPOCH_SCORE`)."""
    for path in (report_path, report_path.with_suffix(".pt")) if report_path else ():
        refuse_link(path)  # before the training, not after it
    run = fit(out, dataset, s, on_epoch)
    if report_path is not None:
        save(run, report_path)
    return run.report


def fit(out: Path, dataset: str, s: TrainSettings,
        on_epoch: Callable[[int, float, float | None], None] | None = None) -> Trained:
    """The training run of :func:`train`, nothing written.

    torch runs on one thread here, whatever the machine: a multi-threaded sum adds in an order that
    depends on the thread count, and the trained model with it (issue 23: one seed gave R@1 0.600 on 2
    threads, 0.633 on 1). So the same seed, torch build and CPU give the same report on any
    machine's thread count; the models are small enough that one thread costs little."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _fit(Path(out), dataset, s, on_epoch or (lambda *_: None))
    finally:
        torch.set_num_threads(threads)


def save(run: Trained, report_path: Path) -> None:
    """The report as JSON at ``report_path`` and the checkpoint beside it (``.pt``), both atomically."""
    write_text_atomic(report_path, report_json(run.report))
    with replacing(report_path.with_suffix(".pt")) as fh:
        torch.save({"patch": run.patch_enc.state_dict(), "node": run.node_enc.state_dict(),
                    "settings": run.report["settings"]}, fh)


def _fit(out: Path, dataset: str, s: TrainSettings, on_epoch) -> Trained:
    torch.manual_seed(s.seed)
    torch.use_deterministic_algorithms(True)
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
    score = EpochScore(index, features, graphs, s)
    history, held_out = [], []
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
        held_out.append(score(patch_enc, node_enc))
        on_epoch(epoch, history[-1], held_out[-1])
    trained = embed(features, graphs, patch_enc, node_enc)
    report = {"settings": s.__dict__, "loss": history, "epoch_R@1": held_out,
              "epoch_R@1_of": score.what, **evaluate(out, dataset, features, graphs, trained, untrained, s)}
    return Trained(report, patch_enc, node_enc, *trained)


class EpochScore:
    """Held-out R@1 of the encoders as they are, on :data:`EPOCH_SCORE` (None when that split has no
    query with a scene of another room to tell it from): the same protocol as the final report,
    on fewer rows. No gradient, no random draw: the training is the same with it as without."""

    def __init__(self, index: ShardIndex, features: dict, graphs: dict, s: TrainSettings):
        split, self.size = EPOCH_SCORE
        scans = set(index.split_scans(split))
        self.features = {k: f for k, f in features.items() if k[0] in scans}
        self.graphs = {k: g for k, g in graphs.items() if k in scans}
        self.index, self.protocol = index, protocol_of(index, Options(s.seed, map_images="I" in s.modalities))[0]
        # a set with no scenario to score (no rescan, and maps with images: no static rows) shows loss only
        self.scenario = next(iter(self.protocol.scenarios), None)
        self.what = f"{split} {self.scenario} {self.size}, else among all" if self.scenario else "no scenario to score"

    def __call__(self, patch_enc, node_enc) -> float | None:
        if not self.features or not self.graphs or self.scenario is None:
            return None
        patches, nodes = embed(self.features, self.graphs, patch_enc, node_enc)
        width = next(iter(nodes.values()))[1].shape[1]
        queries = queries_of(self.index, patches, width, "train-minimal", splits=(EPOCH_SCORE[0],))[0]
        rows = retrieval(queries, {k: e for k, (_, e) in nodes.items()}, self.protocol)["splits"]
        rows = rows.get(EPOCH_SCORE[0], {}).get(self.scenario, {})
        row = rows.get(self.size) or rows.get("all")
        return None if row is None else round(row["R@1"], 6)


def _batch_loss(items: list[dict], graphs: dict, tensors: dict, patch_enc, node_enc, s: TrainSettings):
    """The batch's loss (:func:`sgprep.train.loss.batch_loss`), encoding each scan it needs once."""
    wanted = {it["scan_id"] for it in items} | {c for it in items for c in it["candidates"]}
    if "labels_reference" in items[0]:
        wanted |= {it["temporal_scan"] for it in items} - {None}
    node_emb = {scan: node_enc(tensors[scan]) for scan in sorted(wanted)}
    node_ids = {scan: torch.as_tensor(graphs[scan]["ids"], dtype=torch.int64) for scan in node_emb}
    patch_emb = patch_enc(torch.cat([it["patch_features"] for it in items]))
    return batch_loss(items, patch_emb, node_emb, node_ids, s.alpha, s.tau, s.loss)
