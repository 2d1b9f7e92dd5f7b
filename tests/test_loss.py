"""The N-pair loss as the paper's equations: per image, against its target and negative graphs only."""

import math

import pytest

torch = pytest.importorskip("torch")

from sgprep.train.loss import batch_loss, image_loss  # noqa: E402


def _unit(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)


def _f(a, b, tau):
    """The paper's f = exp(−δ/τ), δ = (1 − cos)/2, on unit vectors."""
    return math.exp(-(1 - float(a @ b)) / 2 / tau)


def test_the_paper_form_matches_the_equations_written_out():
    """Pairs (q, v), negatives N^I_q (labelled patches of other objects) and N^G_v (all other nodes),
    −log(½ p(q, v) + ½ p(v, q)), computed term by term."""
    patches, target, negatives = _unit(5, 4, seed=11), _unit(3, 4, seed=12), _unit(2, 4, seed=13)
    labels, ids, tau = torch.tensor([5, 0, 7, 5, 9]), torch.tensor([5, 7, 8]), 0.3  # 9: an object not in the graph
    nodes = torch.cat([target, negatives])
    losses = []
    for q in (0, 2, 3):
        v = int((ids == labels[q]).nonzero())
        others_q = [k for k in range(5) if labels[k] > 0 and labels[k] != labels[q]]
        others_v = [n for n in range(len(nodes)) if n != v]
        positive = _f(patches[q], target[v], tau)  # f(q, v) = f(v, q)
        p = [positive / (positive + sum(_f(anchor, patches[k], tau) for k in others_q)
                         + sum(_f(anchor, nodes[n], tau) for n in others_v))
             for anchor in (patches[q], target[v])]  # p(q, v), then p(v, q)
        losses.append(-math.log(p[0] / 2 + p[1] / 2))
    got = float(image_loss(patches, labels, target, ids, negatives, tau))
    assert math.isclose(got, sum(losses) / 3, rel_tol=1e-5), (got, losses)
    # a control: the first form (v1) is another function of the same inputs
    assert not math.isclose(float(image_loss(patches, labels, target, ids, negatives, tau, "v1")), got, rel_tol=1e-3)


def test_the_v1_form_matches_its_equations_on_a_small_case():
    patches, target, negatives = _unit(3, 4, seed=1), _unit(2, 4, seed=2), _unit(1, 4, seed=3)
    labels, ids, tau = torch.tensor([5, 0, 7]), torch.tensor([5, 7]), 0.25  # f = exp(cos/(2τ)) = exp(2 cos)
    nodes = torch.cat([target, negatives])
    p2n = -(torch.log_softmax(patches[0] @ nodes.T * 2, 0)[0] + torch.log_softmax(patches[2] @ nodes.T * 2, 0)[1]) / 2
    n2p = -(torch.log_softmax(target[0] @ patches.T * 2, 0)[0] + torch.log_softmax(target[1] @ patches.T * 2, 0)[2]) / 2
    assert math.isclose(float(image_loss(patches, labels, target, ids, negatives, tau, "v1")),
                        float((p2n + n2p) / 2), rel_tol=1e-6)
    assert image_loss(patches, torch.tensor([0, 0, 9]), target, ids, negatives, tau) is None


def _item(scan, temporal, candidates):
    return {"scan_id": scan, "temporal_scan": temporal, "candidates": [scan] + candidates,
            "patch_labels": torch.tensor([1, 2, 0, 3]), "labels_reference": torch.tensor([1, 2, 0, 0])}


def test_the_static_term_does_not_see_the_temporal_scan():
    """The same object in the rescan must not be a static negative (it is the temporal positive)."""
    patches = _unit(4, 8, seed=4)
    ids = {s: torch.tensor([1, 2, 3]) for s in ("ref", "rescan", "other")}
    emb = {"ref": _unit(3, 8, seed=5), "rescan": _unit(3, 8, seed=6), "other": _unit(3, 8, seed=7)}
    item = _item("ref", "rescan", ["other"])
    static = batch_loss([item], patches, emb, ids, alpha=1.0, tau=0.1)  # α weights the static term
    moved = {**emb, "rescan": patches[:3].clone()}  # the rescan's nodes now match the patches exactly
    assert torch.allclose(static, batch_loss([item], patches, moved, ids, alpha=1.0, tau=0.1))
    # α = 0: the temporal term alone, which the rescan's nodes do change
    assert not torch.allclose(batch_loss([item], patches, emb, ids, alpha=0.0, tau=0.1),
                              batch_loss([item], patches, moved, ids, alpha=0.0, tau=0.1))
    # a control: had the rescan's nodes been static negatives, the static term would change
    leaky = image_loss(patches, item["patch_labels"], emb["ref"], ids["ref"], torch.cat([emb["other"], moved["rescan"]]),
                       0.1)
    assert not torch.allclose(static, leaky)


def test_negative_graphs_push_and_datasets_without_references_have_no_temporal_term():
    patches = _unit(4, 8, seed=8)
    ids = {s: torch.tensor([1, 2, 3]) for s in ("a", "b", "c")}
    emb = {"a": patches[[0, 1, 3]].clone(), "b": _unit(3, 8, seed=9), "c": patches[[0, 1, 3]].clone()}
    easy = batch_loss([_item("a", "b", ["b"])], patches, emb, ids, alpha=1.0, tau=0.1)
    hard = batch_loss([_item("a", "b", ["c"])], patches, emb, ids, alpha=1.0, tau=0.1)  # a twin of the target
    assert hard > easy
    scannet = {k: v for k, v in _item("a", "b", ["b"]).items() if k != "labels_reference"}
    assert torch.allclose(batch_loss([scannet], patches, emb, ids, alpha=0.5, tau=0.1),
                          batch_loss([_item("a", "b", ["b"])], patches, emb, ids, alpha=1.0, tau=0.1))
