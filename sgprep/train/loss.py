"""SceneGraphLoc's bi-directional N-pair loss, per query image, as the paper's equations define it.

For an image I with target graph G_I and N negative graphs G_1..G_N (other rooms of its split):

* **patch → node**: each labelled patch q of object v is pulled to v and pushed from every other
  node of V_I ∪ V_1 ∪ … ∪ V_N (the paper's N^G_v);
* **node → patch**: each node v that the image shows is pulled to its patches (averaged) and pushed
  from the image's other patches (N^P_v).

The temporal term is the same against G^t (another scan of the room) with the patches' labels
against that scan's objects (``labels_reference``), negatives V^t ∪ V_1..V_N. Datasets whose scans
share no instance ids (ScanNet) have no temporal term. L = (1 − α)·static + α·temporal.
"""

from __future__ import annotations

import torch


def image_loss(patches: torch.Tensor, labels: torch.Tensor, target: torch.Tensor, target_ids: torch.Tensor,
               negatives: torch.Tensor, tau: float) -> torch.Tensor | None:
    """The loss of one image against one target graph, or None when no patch shows one of its nodes.

    Args:
        patches: (P, D) unit patch embeddings.  labels: (P,) object id of each patch (0 = none).
        target: (M, D) unit node embeddings of the target graph; target_ids: (M,) their instance ids.
        negatives: (K, D) unit node embeddings of the N negative graphs (K may be 0).
        tau: temperature.
    """
    match = labels[:, None] == target_ids[None, :]  # (P, M)
    rows = match.any(1)
    if not rows.any():
        return None
    cols = match[rows].float().argmax(1)
    nodes = torch.cat([target, negatives])
    p2n = torch.nn.functional.cross_entropy(patches[rows] @ nodes.T / tau, cols)
    shown = torch.unique(cols)
    logp = torch.log_softmax(target[shown] @ patches.T / tau, dim=1)  # each node over all the image's patches
    positive = match[:, shown].T
    n2p = -(logp * positive).sum(1).div(positive.sum(1)).mean()
    return (p2n + n2p) / 2


def batch_loss(items: list[dict], patch_emb: torch.Tensor, node_emb: dict[str, torch.Tensor],
               node_ids: dict[str, torch.Tensor], alpha: float, tau: float) -> torch.Tensor | None:
    """Mean over the batch's images of (1 − α)·static + α·temporal; None when no image has a positive.

    Args:
        items: loader items (``scan_id``, ``candidates``, ``patch_labels``, and for datasets with
            reference scans ``temporal_scan`` and ``labels_reference``).
        patch_emb: (B·P, D) unit patch embeddings, item after item.
        node_emb, node_ids: scan id → (M, D) unit node embeddings and (M,) instance ids.
    """
    terms = []
    per_image = len(patch_emb) // len(items)
    for b, item in enumerate(items):
        patches = patch_emb[b * per_image:(b + 1) * per_image]
        negatives = torch.cat([node_emb[s] for s in item["candidates"][1:]] or [patches[:0]])
        parts = [((1 - alpha) if "labels_reference" in item else 1.0,
                  image_loss(patches, item["patch_labels"], node_emb[item["scan_id"]], node_ids[item["scan_id"]],
                             negatives, tau))]
        temporal = item.get("temporal_scan")
        if "labels_reference" in item and temporal is not None:
            parts.append((alpha, image_loss(patches, item["labels_reference"], node_emb[temporal], node_ids[temporal],
                                            negatives, tau)))
        parts = [(w, t) for w, t in parts if t is not None]
        if parts:
            terms.append(sum(w * t for w, t in parts))
    return torch.stack(terms).mean() if terms else None
