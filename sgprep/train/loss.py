"""The bi-directional N-pair loss between labelled patches and scene-graph nodes, and the positive
pairs of a batch."""

from __future__ import annotations

import torch


def npair_loss(patch_emb, node_emb, labels, tau):
    """Bi-directional N-pair loss between labelled patches and the batch's nodes.

    ``labels`` (M,) are indices into the nodes for M positive patches; every other node of the batch
    (other scans included) is a negative, and for each node every other patch is a negative.
    """
    logits = patch_emb @ node_emb.T / tau
    p2n = torch.nn.functional.cross_entropy(logits, labels)
    # node → patch: each node against all patches, its own patches as (averaged) positives
    logp = torch.log_softmax(logits.T, dim=1)
    pos = torch.zeros_like(logp, dtype=torch.bool)
    pos[labels, torch.arange(len(labels))] = True
    rows = pos.any(1)
    n2p = -(logp * pos)[rows].sum(1).div(pos[rows].sum(1)).mean()
    return (p2n + n2p) / 2


def batch_targets(items, graphs, key: str, scan_key: str, emb_index):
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
