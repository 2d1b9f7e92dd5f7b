"""Room retrieval exactly as SceneGraphLoc defines it (paper, "Scene Graph Retrieval" and
"Experiments"), on any model's embeddings; numpy only.

* **Score.** s(G, I) = mean over the query's patches q of the cosine similarity between e_q and its
  nearest node of G (``1 − δ(e_q, NN(q, V_G))`` with δ = 1 − cos).
* **Candidates.** The target plus N − 1 other scenes drawn with a seed from the query's own split,
  never from the query's room; N = 10 and N = 50, or "all" when the split has fewer scenes.
  ``all`` is every scene of the split, reported for every split size (the paper's ScanNet column
  "all scenes (210)"); its candidate count varies from query to query (rooms have different numbers
  of scans), so its row states the range and its chance is the mean of the per-query chance.
* **Static**: the target is the query's own scan. **Temporal**: another scan of the same room;
  ``temporal="reference"`` (default): a rescan's reference, and for a reference (or a ScanNet scan)
  a seeded pick among the room's others; ``temporal="any"``: a seeded pick among all the room's
  other scans, as the original code draws (rescan↔rescan pairs included).
* **Ranking is pessimistic**: a candidate that ties the target ranks above it, so a model whose
  scores do not separate scenes (a constant encoder) scores R@k = 0, never 1; a score that is not
  finite ranks below every finite one, and a non-finite target ranks last.
* **Per split**: rows are kept apart per split of the query (val serves ablations, test the tables).
* **Timing**: scene scoring per candidate count, with BLAS pinned to one thread (threadpoolctl), so
  the numbers do not depend on the machine's load or its BLAS thread pool.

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
from typing import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from sgprep.train.candidates import negatives, stable_seed

KS = (1, 3, 5)
SIZES = (10, 50)
TEMPORAL_PAIRS = ("reference", "any")
SCENARIOS = ("static", "temporal")


#: score(query, scene id, scenario) → s(scene, query), higher is better: a scene score other than the
#: patch–node one (the image database's best-matching frame, :mod:`sgprep.baselines.run`)
Score = Callable[["Query", str, str], float]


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
    """(…, D) rows scaled to unit length, computed in float64 (each row divided by its largest
    magnitude first, so no finite value overflows the norm), returned as float32; zero rows stay
    zero (they match nothing). Non-finite input is refused (ValueError): it has no direction."""
    x = np.asarray(x, np.float64)
    if not np.isfinite(x).all():
        raise ValueError("embeddings hold NaN or inf")
    top = np.abs(x).max(-1, keepdims=True) if x.shape[-1] else np.zeros(x.shape[:-1] + (1,))
    x = np.divide(x, top, out=np.zeros_like(x), where=top > 0)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0).astype(np.float32)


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
    """0-based rank of ``scores[0]`` (the target) when ties rank above it (pessimistic); a non-finite
    score counts as −∞, so a non-finite target ranks last and a non-finite candidate below it."""
    scores = np.where(np.isfinite(scores), scores, -np.inf)
    return int((scores[1:] >= scores[0]).sum())


def temporal_target(scan_id: str, room_of: dict[str, str], rooms: dict[str, list[str]], references: set[str],
                    seed: int, pairs: str = "reference") -> str | None:
    """The other scan of the query's room it is localized against. ``pairs="reference"``: a
    rescan's reference; for a reference (or a dataset without references) a seeded pick among the
    room's other scans. ``pairs="any"``: a seeded pick among all the room's other scans."""
    if pairs not in TEMPORAL_PAIRS:
        raise ValueError(f"temporal pairs must be one of {TEMPORAL_PAIRS}, not {pairs!r}")
    others = [s for s in rooms[room_of[scan_id]] if s != scan_id]
    if not others:
        return None
    reference = [s for s in others if s in references]
    if pairs == "reference" and scan_id not in references and reference:
        return reference[0]
    return others[stable_seed(seed, "temporal", scan_id) % len(others)]


@dataclass(frozen=True)
class Protocol:
    """What a query is ranked against: scan id → split / room, the reference scans, the seed, the
    candidate counts, the temporal pairing (:func:`temporal_target`) and the scenarios scored."""

    split_of: dict[str, str]
    room_of: dict[str, str]
    references: frozenset = frozenset()
    seed: int = 0
    sizes: tuple[int, ...] = SIZES
    temporal: str = "reference"
    scenarios: tuple[str, ...] = SCENARIOS

    def rooms(self) -> dict[str, list[str]]:
        """Room → its scans, sorted."""
        rooms: dict[str, list[str]] = {}
        for s in sorted(self.room_of):
            rooms.setdefault(self.room_of[s], []).append(s)
        return rooms

    def targets(self, scan_id: str, rooms: dict[str, list[str]]) -> dict[str, str | None]:
        """Scenario → the target scan of a query of ``scan_id`` (None: the room has no other scan)."""
        picks = {"static": scan_id,
                 "temporal": temporal_target(scan_id, self.room_of, rooms, set(self.references), self.seed,
                                             self.temporal)}
        return {k: picks[k] for k in self.scenarios}


def retrieval(queries: list[Query], nodes: dict[str, np.ndarray], protocol: Protocol,
              node_classes: dict[str, np.ndarray] | None = None, score: Score | None = None) -> dict:
    """R@1/3/5 with chance levels per split, scenario and candidate count.

    Args:
        queries: the query frames (any split; each is evaluated against its own split's scenes).
        nodes: scan id → (M, D) finite node embeddings (unit length or not: cosine is taken).
        protocol: splits, rooms, seed, candidate counts, temporal pairing, scenarios.
        node_classes: scan id → (M,) node classes; with queries carrying ``classes``, scores are the
            semantic oracle's.
        score: another scene score than the patch–node one (a baseline's, :mod:`sgprep.baselines`);
            then ``nodes`` only names the scenes that have a map, and ``node_classes`` is unused.
    Returns:
        ``{"splits": {split: {scenario: {"N10"|"N50"|"all": row}}}, "unlabelled": int,
        "ms_per_query": {"N10"|…: ms}, "threads": 1}``; a row holds ``R@k``, ``chance_R@k`` (the
        mean over its queries of min(k, n)/n), ``queries``, ``candidates_min``, ``candidates_max``.
    """
    unit = {s: normalized(e) for s, e in nodes.items()} if score is None else {}
    rooms = protocol.rooms()
    pools: dict[str, list[str]] = {}
    for s in sorted(nodes):
        pools.setdefault(protocol.split_of.get(s), []).append(s)
    rows: dict = {}
    timing: dict[str, list[float]] = {}
    labelled = [q for q in queries if np.any(q.labels > 0)]
    with threadpool_limits(limits=1, user_api="blas"):
        for q in labelled:
            split = protocol.split_of.get(q.scan_id)
            patches = normalized(q.patches) if score is None else None
            for scenario, target in protocol.targets(q.scan_id, rooms).items():
                if target is None or target not in nodes:
                    continue
                others = negatives(pools[split], protocol.room_of, protocol.room_of[q.scan_id], len(pools[split]),
                                   stable_seed(protocol.seed, scenario, q.scan_id, q.frame_idx))
                for name, n in _settings(len(others) + 1, protocol.sizes):
                    start = time.perf_counter()
                    scores = np.array([score(q, c, scenario) if score else
                                       scene_score(patches, unit[c], q.classes,
                                                   None if node_classes is None else node_classes[c])
                                       for c in [target] + others[:n - 1]])
                    rank = rank_of_target(scores)
                    clock = timing.setdefault(name, [0.0, 0])
                    clock[0] += time.perf_counter() - start
                    clock[1] += 1
                    _count(rows.setdefault(split, {}).setdefault(scenario, {}).setdefault(name, {}), rank, n)
    splits = {split: {scenario: {name: _row(r) for name, r in sorted(by_name.items())}
                      for scenario, by_name in by_scenario.items()} for split, by_scenario in sorted(rows.items())}
    return {"splits": splits,
            "unlabelled": len(queries) - len(labelled),
            "ms_per_query": {name: 1000 * t / n for name, (t, n) in sorted(timing.items())}, "threads": 1}


def _settings(available: int, sizes: tuple[int, ...]) -> list[tuple[str, int]]:
    """(name, N) of each candidate count the split allows, and "all" (every scene of the split)
    always; nothing when the target has no other scene to be told from."""
    if available < 2:
        return []
    return [(f"N{n}", n) for n in sizes if n <= available] + [("all", available)]


def _count(row: dict, rank: int, n: int) -> None:
    """Add one query ranked ``rank`` among ``n`` candidates to a row's running sums."""
    if not row:
        row.update(queries=0, hits=np.zeros(len(KS)), chance=np.zeros(len(KS)), low=n, high=n)
    row["queries"] += 1
    row["hits"] += [rank < k for k in KS]
    row["chance"] += [min(k, n) / n for k in KS]
    row["low"], row["high"] = min(row["low"], n), max(row["high"], n)


def _row(r: dict) -> dict:
    queries = r["queries"]
    out = {f"R@{k}": float(h / queries) for k, h in zip(KS, r["hits"])}
    out.update({f"chance_R@{k}": float(c / queries) for k, c in zip(KS, r["chance"])})
    out.update(queries=queries, candidates_min=r["low"], candidates_max=r["high"])
    return out


def with_classes(queries: list[Query], class_of: dict[tuple[str, int], int]) -> list[Query]:
    """The queries with each patch's ground-truth class, from ``class_of``: (scan id, instance id) →
    class id (≥ 0); unlabelled patches and unknown instances get −1."""
    out = []
    for q in queries:
        classes = np.array([class_of.get((q.scan_id, int(label)), -1) if label else -1 for label in q.labels.tolist()])
        out.append(Query(q.scan_id, q.frame_idx, q.patches, q.labels, classes))
    return out
