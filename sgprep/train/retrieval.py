"""Room retrieval exactly as SceneGraphLoc defines it (paper, "Scene Graph Retrieval" and
"Experiments"), on any model's embeddings; numpy only.

* **Score.** s(G, I) = mean over the query's patches q of the cosine similarity between e_q and its
  nearest node of G (``1 − δ(e_q, NN(q, V_G))`` with δ = 1 − cos).
* **Candidates.** The target plus N − 1 other scenes drawn with a seed from the query's own split,
  never from the query's room; N = 10 and N = 50, or "all" when the split has fewer scenes.
* **Static**: the target is the query's own scan. **Temporal**: another scan of the same room (a
  rescan's reference; for a reference, or a ScanNet scan, a seeded pick among the room's others).
* **Ranking is pessimistic**: a candidate that ties the target ranks above it, so a model whose
  scores do not separate scenes (a constant encoder) scores R@k = 0, never 1.

Queries are the frames given; a frame is a query when at least one of its patches carries an object
label (an unlabelled frame cannot be told from any room, and is counted as ``unlabelled``).

**Semantic oracle.** Given each patch's ground-truth class (:func:`with_classes`) and each node's,
a patch is matched to the best-scoring node *of its class* (a scene without that class matches it
at −1, the least cosine); unlabelled patches match as the model does. It is the model with perfect
class knowledge: the ceiling of a class-level matcher, 1 only when the embeddings already tell
instances apart, and for a constant encoder no better than what class sets alone tell apart.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sgprep.train.candidates import negatives, stable_seed

KS = (1, 3, 5)
SIZES = (10, 50)


@dataclass(frozen=True)
class Query:
    """One query frame: its scan, frame index, (P, D) patch embeddings, (P,) patch labels and,
    for the semantic oracle, (P,) ground-truth classes of the patches (−1: unlabelled)."""

    scan_id: str
    frame_idx: int
    patches: np.ndarray
    labels: np.ndarray
    classes: np.ndarray | None = None


def normalized(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero: they match nothing)."""
    x = np.asarray(x, np.float32)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)


def scene_score(patches: np.ndarray, nodes: np.ndarray, patch_classes: np.ndarray | None = None,
                node_classes: np.ndarray | None = None) -> float:
    """s(G, I) for (P, D) unit patch embeddings and (M, D) unit node embeddings of G; with (P,)
    ``patch_classes`` and (M,) ``node_classes``, the semantic oracle's class-restricted score."""
    if len(nodes) == 0:
        return -1.0  # a scene without nodes matches no patch
    sims = patches @ nodes.T
    best = sims.max(1)
    if patch_classes is not None:
        same = patch_classes[:, None] == node_classes[None, :]
        best = np.where(patch_classes >= 0, np.where(same, sims, -1.0).max(1), best)
    return float(best.mean())


def rank_of_target(scores: np.ndarray) -> int:
    """0-based rank of ``scores[0]`` (the target) when ties rank above it (pessimistic)."""
    return int((scores[1:] >= scores[0]).sum())


def temporal_target(scan_id: str, room_of: dict[str, str], rooms: dict[str, list[str]], references: set[str],
                    seed: int) -> str | None:
    """The other scan of the query's room it is localized against: a rescan's reference; for a
    reference (or a dataset without references) a seeded pick among the room's other scans."""
    others = [s for s in rooms[room_of[scan_id]] if s != scan_id]
    if not others:
        return None
    reference = [s for s in others if s in references]
    if scan_id not in references and reference:
        return reference[0]
    return others[stable_seed(seed, "temporal", scan_id) % len(others)]


def retrieval(queries: list[Query], nodes: dict[str, np.ndarray], split_of: dict[str, str],
              room_of: dict[str, str], references: set[str] = frozenset(), seed: int = 0,
              sizes: tuple[int, ...] = SIZES, node_classes: dict[str, np.ndarray] | None = None) -> dict:
    """R@1/3/5 with chance levels for static and temporal retrieval at each candidate count.

    Args:
        queries: the query frames (any split; each is evaluated against its own split's scenes).
        nodes: scan id → (M, D) node embeddings (unit length or not: cosine is taken).
        split_of, room_of: scan id → split / room; ``references``: scan ids of reference scans.
        node_classes: scan id → (M,) node classes; with queries carrying ``classes``, scores are the
            semantic oracle's.
    Returns:
        ``{"static"|"temporal": {"N10"|"N50"|"all": {R@k, chance_R@k, queries, candidates}}, …}``
        plus ``unlabelled`` (frames with no labelled patch) and ``retrieval_ms_per_query``.
    """
    unit = {s: normalized(e) for s, e in nodes.items()}
    rooms: dict[str, list[str]] = {}
    for s in sorted(room_of):
        rooms.setdefault(room_of[s], []).append(s)
    hits: dict = {}
    counted = {"queries": 0, "seconds": 0.0}
    labelled = [q for q in queries if np.any(q.labels > 0)]
    for q in labelled:
        pool = [s for s in sorted(unit) if split_of.get(s) == split_of.get(q.scan_id)]
        targets = {"static": q.scan_id, "temporal": temporal_target(q.scan_id, room_of, rooms, references, seed)}
        patches = normalized(q.patches)
        for scenario, target in targets.items():
            if target is None or target not in unit:
                continue
            others = negatives(pool, room_of, room_of[q.scan_id], len(pool), stable_seed(seed, scenario, q.scan_id,
                                                                                       q.frame_idx))
            start = time.perf_counter()
            for name, n in _settings(len(others) + 1, sizes):
                scores = np.array([scene_score(patches, unit[c], q.classes,
                                               None if node_classes is None else node_classes[c])
                                   for c in [target] + others[:n - 1]])
                rank = rank_of_target(scores)
                row = hits.setdefault(scenario, {}).setdefault(name, {"n": n, "queries": 0, "hits": np.zeros(len(KS))})
                row["queries"] += 1
                row["hits"] += [rank < k for k in KS]
            counted["seconds"] += time.perf_counter() - start
            counted["queries"] += 1
    out: dict = {scenario: {name: _row(r) for name, r in sorted(rows.items())} for scenario, rows in hits.items()}
    out["unlabelled"] = len(queries) - len(labelled)
    out["retrieval_ms_per_query"] = 1000 * counted["seconds"] / max(1, counted["queries"])
    return out


def _settings(available: int, sizes: tuple[int, ...]) -> list[tuple[str, int]]:
    """(name, N) of each candidate count the split allows; "all" when it is smaller than the largest;
    nothing when the target has no other scene to be told from."""
    if available < 2:
        return []
    out = [(f"N{n}", n) for n in sizes if n <= available]
    if available < max(sizes):
        out.append(("all", available))
    return out


def _row(r: dict) -> dict:
    n, queries = r["n"], r["queries"]
    out = {f"R@{k}": float(h / queries) for k, h in zip(KS, r["hits"])}
    out.update({f"chance_R@{k}": min(k, n) / n for k in KS})
    out.update(queries=queries, candidates=n)
    return out


def with_classes(queries: list[Query], class_of: dict[tuple[str, int], int]) -> list[Query]:
    """The queries with each patch's ground-truth class, from ``class_of``: (scan id, instance id) →
    class id (≥ 0); unlabelled patches and unknown instances get −1."""
    out = []
    for q in queries:
        classes = np.array([class_of.get((q.scan_id, int(label)), -1) if label else -1 for label in q.labels.tolist()])
        out.append(Query(q.scan_id, q.frame_idx, q.patches, q.labels, classes))
    return out
