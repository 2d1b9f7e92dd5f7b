"""SceneGraphLoc's bi-directional N-pair loss, per query image (paper, "Contrastive Learning").

For an image I with target graph G_I and N negative graphs G_1..G_N (other rooms of its split),
over the pairs (q, v) of a labelled patch q and the node v of its object:

* N^I_q: the image's labelled patches that show an object other than v;
* N^G_v: every node of V_I ∪ V_1 ∪ … ∪ V_N but v;
* f(a, b) = exp(−δ(a, b)/τ) with δ = (1 − cos)/2 ∈ [0, 1], the inverse cosine similarity;
* p(q, v) = f(q, v) / (f(q, v) + Σ_{N^I_q} f(q, q') + Σ_{N^G_v} f(q, v')), and p(v, q) the same
  anchored at v: f(v, q) / (f(v, q) + Σ_{N^I_q} f(v, q') + Σ_{N^G_v} f(v, v'));
* the image's loss: the mean over its pairs of −log(½ p(q, v) + ½ p(v, q)).

The temporal term is the same against G^t (another scan of the room) with the patches' labels
against that scan's objects (``labels_reference``), negatives V^t ∪ V_1..V_N. Datasets whose scans
share no instance ids (ScanNet) have no temporal term. L = α·static + (1 − α)·temporal (α = 0.5).

``form="paper"`` (default) is the above. ``form="v1"``, sgprep's first form, is kept to compare
(docs/data.md): the mean of two cross-entropies, −½ log p₁ − ½ log p₂, where p₁ is patch → node
against the nodes only, p₂ node → patch against all the image's patches, f = exp(cos/(2τ)): the
same effective temperature on cosine as the paper's f at the same τ (its first default, τ = 0.07 on
cosine, is τ = 0.035 here).
"""

from __future__ import annotations

import math

import torch

FORMS = ("paper", "v1")


def image_loss(patches: torch.Tensor, labels: torch.Tensor, target: torch.Tensor, target_ids: torch.Tensor,
               negatives: torch.Tensor, tau: float, form: str = "paper") -> torch.Tensor | None:
    """The loss of one image against one target graph, or None when no patch shows one of its nodes.

    Args:
        patches: (P, D) unit patch embeddings.  labels: (P,) object id of each patch (0 = none).
        target: (M, D) unit node embeddings of the target graph; target_ids: (M,) their instance ids.
        negatives: (K, D) unit node embeddings of the N negative graphs (K may be 0).
        tau: temperature.  form: ``"paper"`` or ``"v1"`` (module docstring).
    """
    match = labels[:, None] == target_ids[None, :]  # (P, M)
    rows = match.any(1)
    if not rows.any():
        return None
    cols = match[rows].float().argmax(1)
    nodes = torch.cat([target, negatives])
    if form == "v1":
        return _v1(patches, rows, cols, match, target, nodes, tau)
    if form != "paper":
        raise ValueError(f"loss form must be one of {FORMS}, not {form!r}")
    # log f = −(1 − cos)/(2τ); the constant −1/(2τ) cancels in every ratio
    scale = 1 / (2 * tau)
    anchors = {"q": patches[rows], "v": target[cols]}  # (R, D) each: the pair's patch, the pair's node
    seen = labels > 0
    other = labels[rows][:, None] != labels[seen][None, :]  # (R, L): N^I_q, the labelled patches of other objects
    logp = []
    positive = (anchors["q"] * anchors["v"]).sum(1) * scale  # (R,): log f(q, v) = log f(v, q)
    for anchor in anchors.values():
        # (R, K): N^G_v, and at v's own column the positive (for the v anchor, f(v, q), not f(v, v))
        to_nodes = (anchor @ nodes.T * scale).scatter(1, cols[:, None], positive[:, None])
        to_patches = (anchor @ patches[seen].T * scale).masked_fill(~other, -math.inf)
        logp.append(positive - torch.logsumexp(torch.cat([to_nodes, to_patches], 1), 1))
    return -(torch.logaddexp(*logp) - math.log(2)).mean()


def _v1(patches, rows, cols, match, target, nodes, tau):
    """sgprep's first form (module docstring)."""
    scale = 1 / (2 * tau)
    p2n = torch.nn.functional.cross_entropy(patches[rows] @ nodes.T * scale, cols)
    shown = torch.unique(cols)
    logp = torch.log_softmax(target[shown] @ patches.T * scale, dim=1)  # each node over all the image's patches
    positive = match[:, shown].T
    n2p = -(logp * positive).sum(1).div(positive.sum(1)).mean()
    return (p2n + n2p) / 2


def batch_loss(items: list[dict], patch_emb: torch.Tensor, node_emb: dict[str, torch.Tensor],
               node_ids: dict[str, torch.Tensor], alpha: float, tau: float, form: str = "paper") -> torch.Tensor | None:
    """Mean over the batch's images of α·static + (1 − α)·temporal; None when no image has a positive.

    Args:
        items: loader items (``scan_id``, ``candidates``, ``patch_labels``, and for datasets with
            reference scans ``temporal_scan`` and ``labels_reference``).
        patch_emb: (B·P, D) unit patch embeddings, item after item.
        node_emb, node_ids: scan id → (M, D) unit node embeddings and (M,) instance ids.
        alpha: weight of the static term (datasets without a temporal term: the static term alone).
    """
    terms = []
    per_image = len(patch_emb) // len(items)
    for b, item in enumerate(items):
        patches = patch_emb[b * per_image:(b + 1) * per_image]
        negatives = torch.cat([node_emb[s] for s in item["candidates"][1:]] or [patches[:0]])
        parts = [(alpha if "labels_reference" in item else 1.0,
                  image_loss(patches, item["patch_labels"], node_emb[item["scan_id"]], node_ids[item["scan_id"]],
                             negatives, tau, form))]
        temporal = item.get("temporal_scan")
        if "labels_reference" in item and temporal is not None:
            parts.append((1 - alpha, image_loss(patches, item["labels_reference"], node_emb[temporal],
                                                node_ids[temporal], negatives, tau, form)))
        parts = [(w, t) for w, t in parts if t is not None]
        if parts:
            terms.append(sum(w * t for w, t in parts))
    return torch.stack(terms).mean() if terms else None
