"""Room retrieval: a query frame's patches against candidate scene graphs, with R@k, chance and
the ground-truth oracle."""

from __future__ import annotations

import numpy as np
import torch

from sgprep.errors import DataError
from sgprep.train.candidates import negatives, stable_seed
from sgprep.train.data import FrameMapDataset
from sgprep.train.index import ShardIndex
from sgprep.train.settings import TrainSettings


def evaluate(out, dataset, index: ShardIndex, graphs, patch_enc, node_enc, s: TrainSettings) -> dict:
    """Room retrieval R@1/3/5 among N candidates (static and temporal), chance and the GT oracle.

    Queries: frames of the val and test splits. s(G, I) = mean over patches of the cosine
    similarity to their nearest node of G. Candidates: the correct scan (static: the query's own;
    temporal: another scan of its room) plus N − 1 scans of other rooms, drawn from all scans by a
    hash of (seed, scan, frame). The oracle scores G by the share of patches whose ground-truth
    object (room, instance id) is a node of G.
    """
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
                    room = index.room_of[item["scan_id"]]
                    others = negatives(index.scans, index.room_of, room, n_cand - 1,
                                       stable_seed(s.seed, scenario, item["scan_id"], item["frame_idx"]))
                    if correct is None or len(others) < n_cand - 1:
                        continue
                    cands = [correct] + others
                    with torch.no_grad():
                        q = patch_enc(item["patch_features"])
                        score = [float((q @ node_emb[c].T).max(1).values.mean()) for c in cands]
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
