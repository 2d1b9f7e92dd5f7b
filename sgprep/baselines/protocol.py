"""``sgprep evaluate``'s ranking protocol for a scene score that is not patch–node matching (the
image database): the same queries, targets, candidate draws and seeds as
:func:`sgprep.train.retrieval.retrieval` (its public :func:`temporal_target`, :func:`negatives`,
:func:`stable_seed`, :func:`rank_of_target`), with the score given as a function.

Non-finite scores rank pessimistically: a non-finite target score ranks below every candidate, a
non-finite candidate above the target.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from sgprep.train.candidates import negatives, stable_seed
from sgprep.train.retrieval import KS, SIZES, Query, rank_of_target, temporal_target

#: score(query, scene id, scenario) → s(scene, query); higher is better.
Score = Callable[[Query, str, str], float]


def ranked(queries: list[Query], scenes: list[str], score: Score, split_of: dict[str, str], room_of: dict[str, str],
           references: set[str] = frozenset(), seed: int = 0, sizes: tuple[int, ...] = SIZES) -> dict:
    """R@1/3/5 with chance for static and temporal retrieval, in ``retrieval``'s layout.

    Args:
        queries: the query frames; those with no labelled patch are counted as ``unlabelled``.
        scenes: the scan ids that can be ranked (a map exists for them).
        score: the scene score; timed, per query and scenario, as ``retrieval_ms_per_query``.
    """
    rooms: dict[str, list[str]] = {}
    for s in sorted(room_of):
        rooms.setdefault(room_of[s], []).append(s)
    known, hits, seconds, timed = set(scenes), {}, 0.0, 0
    labelled = [q for q in queries if np.any(q.labels > 0)]
    for q in labelled:
        pool = [s for s in sorted(known) if split_of.get(s) == split_of.get(q.scan_id)]
        targets = {"static": q.scan_id, "temporal": temporal_target(q.scan_id, room_of, rooms, references, seed)}
        for scenario, target in targets.items():
            if target is None or target not in known:
                continue
            others = negatives(pool, room_of, room_of[q.scan_id], len(pool),
                               stable_seed(seed, scenario, q.scan_id, q.frame_idx))
            start = time.perf_counter()
            for name, n in candidate_counts(len(others) + 1, sizes):
                scores = np.array([score(q, c, scenario) for c in [target] + others[:n - 1]], np.float64)
                row = hits.setdefault(scenario, {}).setdefault(name, {"n": n, "queries": 0, "hits": np.zeros(len(KS))})
                rank = pessimistic_rank(scores)
                row["queries"] += 1
                row["hits"] += [rank < k for k in KS]
            seconds += time.perf_counter() - start
            timed += 1
    out: dict = {scenario: {name: recall_row(r) for name, r in sorted(rows.items())} for scenario, rows in hits.items()}
    out["unlabelled"] = len(queries) - len(labelled)
    out["retrieval_ms_per_query"] = 1000 * seconds / max(1, timed)
    return out


def pessimistic_rank(scores: np.ndarray) -> int:
    """0-based rank of ``scores[0]``: ties and non-finite candidates above it; a non-finite target last."""
    if not np.isfinite(scores[0]):
        return len(scores) - 1
    return rank_of_target(np.where(np.isfinite(scores), scores, np.inf))


def candidate_counts(available: int, sizes: tuple[int, ...]) -> list[tuple[str, int]]:
    """(name, N) of each candidate count: N10/N50 where the split has that many scenes, "all" when it
    has fewer than the largest, nothing when the target has no other scene to be told from."""
    if available < 2:
        return []
    out = [(f"N{n}", n) for n in sizes if n <= available]
    if available < max(sizes):
        out.append(("all", available))
    return out


def recall_row(r: dict) -> dict:
    """R@k over the queries, chance min(k, N)/N, queries and candidates."""
    n, queries = r["n"], r["queries"]
    out = {f"R@{k}": float(h / queries) for k, h in zip(KS, r["hits"])}
    out.update({f"chance_R@{k}": min(k, n) / n for k in KS})
    out.update(queries=queries, candidates=n)
    return out
