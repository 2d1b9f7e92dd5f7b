"""``sgprep train-minimal``: a small SceneGraphLoc-style model trained on the shards, end to end.

Patches (built-in descriptors or user features) and scene-graph nodes are embedded into one
space; a query frame retrieves the scan whose graph its patches match best. The models follow the
paper in small: a patch MLP; a node encoder fusing point cloud (PointNet), image views (a
descriptor of the top-K view crops), attribute and relationship bags of words and structure
(relative translation to the root) with learned softmax
modality weights and a fusion MLP; cosine similarity; the bi-directional N-pair loss, static +
temporal (α = 0.5), temperature τ, negatives from the other scans of the batch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgprep.data import FrameMapDataset, ShardIndex, _stable_int, load_graphs
from sgprep.errors import DataError

MODALITIES = ("P", "I", "A", "S", "R")


@dataclass
class TrainSettings:
    """Hyper-parameters of ``train-minimal`` (defaults suit the synthetic data)."""

    epochs: int = 40
    dim: int = 128
    batch: int = 8
    lr: float = 3e-3
    tau: float = 0.07
    alpha: float = 0.5  # weight of the temporal loss
    modalities: str = "PIASR"
    resolution: int = 64
    candidates: int = 10
    seed: int = 0


def _models(feat_dim: int, dims: dict[str, int], s: TrainSettings):
    import torch
    from torch import nn

    def mlp(i, o):
        return nn.Sequential(nn.Linear(i, 128), nn.ReLU(), nn.Linear(128, o))

    class NodeEncoder(nn.Module):
        def __init__(self):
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
        def __init__(self):
            super().__init__()
            self.net = mlp(feat_dim, s.dim)

        def forward(self, x):
            return nn.functional.normalize(self.net(x), dim=-1)

    return PatchEncoder(), NodeEncoder()


def _npair(patch_emb, node_emb, labels, tau):
    """Bi-directional N-pair loss between labelled patches and the batch's nodes.

    ``labels`` (M,) are indices into the nodes for M positive patches; every other node of the batch
    (other scans included) is a negative, and for each node every other patch is a negative.
    """
    import torch

    logits = patch_emb @ node_emb.T / tau
    p2n = torch.nn.functional.cross_entropy(logits, labels)
    # node → patch: each node against all patches, its own patches as (averaged) positives
    logp = torch.log_softmax(logits.T, dim=1)
    pos = torch.zeros_like(logp, dtype=torch.bool)
    pos[labels, torch.arange(len(labels))] = True
    rows = pos.any(1)
    n2p = -(logp * pos)[rows].sum(1).div(pos[rows].sum(1)).mean()
    return (p2n + n2p) / 2


def _batch_targets(items, graphs, key: str, scan_key: str, emb_index):
    """Positive (patch row, node index) pairs of labelled patches whose object is a node of the scan."""
    rows, nodes = [], []
    for b, it in enumerate(items):
        scan = it[scan_key]
        if scan is None:
            continue
        start, ids = emb_index[scan]
        lookup = {int(i): start + k for k, i in enumerate(ids)}
        for p, label in enumerate(it[key].tolist()):
            if label in lookup:
                rows.append(b * len(it[key]) + p)
                nodes.append(lookup[label])
    return rows, nodes


def train(out: Path, dataset: str, s: TrainSettings, report_path: Path | None = None) -> dict:
    """Train on the ``train`` split, evaluate room retrieval on the rest; returns the report."""
    import torch

    torch.manual_seed(s.seed)
    torch.use_deterministic_algorithms(True)
    out = Path(out)
    index = ShardIndex(out, dataset)
    features = out / dataset / "patch_features"
    train_set = FrameMapDataset(out, dataset, "train", features, s.candidates, s.seed)
    views = out / dataset / "object_view_features" if "I" in s.modalities else None
    graphs = load_graphs(out, dataset, index.scans, s.resolution, views)
    first = train_set[0]
    mods = [m for m in MODALITIES if m in s.modalities]
    dims = {m: graphs[index.scans[0]][m].shape[-1] for m in mods}
    patch_enc, node_enc = _models(first["patch_features"].shape[1], dims, s)
    params = list(patch_enc.parameters()) + list(node_enc.parameters())
    opt = torch.optim.Adam(params, lr=s.lr)
    tensors = {k: {m: torch.from_numpy(g[m]) for m in mods} for k, g in graphs.items()}
    rng = np.random.default_rng(s.seed)
    history = []
    for _ in range(s.epochs):
        order = rng.permutation(len(train_set))
        total = 0.0
        for start in range(0, len(order), s.batch):
            items = [train_set[int(i)] for i in order[start:start + s.batch]]
            scans = sorted({it["scan_id"] for it in items} | {it["temporal_scan"] for it in items} - {None})
            embs, emb_index, n = [], {}, 0
            for scan in scans:
                e = node_enc(tensors[scan])
                emb_index[scan] = (n, graphs[scan]["ids"])
                embs.append(e)
                n += len(e)
            node_emb = torch.cat(embs)
            patch_emb = patch_enc(torch.cat([it["patch_features"] for it in items]))
            loss = 0.0
            for weight, key, scan_key in ((1 - s.alpha, "patch_labels", "scan_id"),
                                          (s.alpha, "labels_reference" if "labels_reference" in items[0]
                                           else "patch_labels", "temporal_scan")):
                rows, nodes = _batch_targets(items, graphs, key, scan_key, emb_index)
                if rows:
                    loss = loss + weight * _npair(patch_emb[rows], node_emb, torch.tensor(nodes), s.tau)
            if not torch.is_tensor(loss):
                continue
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach())
        history.append(round(total, 6))
    report = {"settings": s.__dict__, "loss": history, **evaluate(out, dataset, index, graphs, patch_enc, node_enc, s)}
    if report_path is not None:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=1) + "\n")
        torch.save({"patch": patch_enc.state_dict(), "node": node_enc.state_dict(), "settings": s.__dict__},
                   report_path.with_suffix(".pt"))
    return report


def evaluate(out, dataset, index: ShardIndex, graphs, patch_enc, node_enc, s: TrainSettings) -> dict:
    """Room retrieval R@1/3/5 among N candidates (static and temporal), chance and the GT oracle.

    Queries: frames of the val and test splits. s(G, I) = mean over patches of the cosine
    similarity to their nearest node of G. Candidates: the correct scan (static: the query's own;
    temporal: another scan of its room) plus N − 1 scans of other rooms, drawn from all scans by a
    hash of (seed, scan, frame). The oracle scores G by the share of patches whose ground-truth
    object (room, instance id) is a node of G.
    """
    import torch

    held_out = [sp for sp in ("val", "test") if index.split_scans(sp)]
    if not held_out:
        raise DataError(index.out / "manifest.json", "has no val/test scans to evaluate on", "use more rooms")
    with torch.no_grad():
        node_emb = {k: node_enc({m: torch.from_numpy(g[m]) for m in node_enc.mods}) for k, g in graphs.items()}
    node_sets = {k: {(index.room_of[k], int(i)) for i in g["ids"]} for k, g in graphs.items()}
    results = {}
    # N candidates need N − 1 scans of other rooms; a small dataset falls back to what it has
    fewest = min(sum(index.room_of[x] != index.room_of[q] for x in index.scans) for q in index.scans) + 1
    for n_cand in sorted({min(s.candidates, fewest)} | ({50} if fewest >= 50 else set())):
        for scenario in ("static", "temporal"):
            hits, oracle, queries = np.zeros(3), np.zeros(3), 0
            for split in held_out:
                for item in FrameMapDataset(out, dataset, split, out / dataset / "patch_features", 1, s.seed):
                    correct = item["scan_id"] if scenario == "static" else item["temporal_scan"]
                    foreign = [x for x in index.scans if index.room_of[x] != index.room_of[item["scan_id"]]]
                    if correct is None or len(foreign) < n_cand - 1:
                        continue
                    rng = np.random.default_rng(_stable_int(s.seed, scenario, item["scan_id"], item["frame_idx"]))
                    cands = [correct] + [foreign[i] for i in rng.permutation(len(foreign))[: n_cand - 1]]
                    with torch.no_grad():
                        q = patch_enc(item["patch_features"])
                        score = [float((q @ node_emb[c].T).max(1).values.mean()) for c in cands]
                    room = index.room_of[item["scan_id"]]
                    labels = item["patch_labels"].tolist()
                    oscore = [np.mean([(room, lab) in node_sets[c] for lab in labels]) for c in cands]
                    for arr, sc in ((hits, score), (oracle, oscore)):
                        rank = int((np.array(sc) > sc[0]).sum())  # ties count in the query's favour
                        arr += [rank < k for k in (1, 3, 5)]
                    queries += 1
            if queries:
                results[f"N{n_cand}_{scenario}"] = {
                    "queries": queries, "R@1": hits[0] / queries, "R@3": hits[1] / queries, "R@5": hits[2] / queries,
                    "oracle_R@1": oracle[0] / queries, "chance_R@1": 1 / n_cand}
    return {"retrieval": results}
