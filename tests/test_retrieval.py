"""The retrieval protocol on embeddings whose answer is known: perfect embeddings find every room,
a constant encoder scores at or below chance, a permutation of rooms scores chance, the semantic
oracle is neither 0 nor 1 where rooms share furniture classes. Each metric has a control that fails."""

from __future__ import annotations

import numpy as np
import pytest

from sgprep.train.retrieval import Protocol, Query, normalized, rank_of_target, retrieval, with_classes

ROOMS, OBJECTS, FRAMES, PATCHES, DIMS = 24, 8, 8, 30, 32


def _world(seed: int = 0):
    """24 rooms of two scans each (reference + rescan, shared instance ids), all in one split."""
    rng = np.random.default_rng(seed)
    objects = rng.normal(size=(ROOMS, OBJECTS + 1, DIMS)).astype(np.float32)  # [room, instance]; 0 unused
    scans = {f"r{r:02d}_{k}": r for r in range(ROOMS) for k in (0, 1)}
    room_of = {s: f"room{r}" for s, r in scans.items()}
    split_of = {s: "test" for s in scans}
    references = {s for s in scans if s.endswith("_0")}
    nodes = {s: objects[r, 1:] for s, r in scans.items()}
    queries = []
    for s, r in scans.items():
        for f in range(FRAMES):
            labels = rng.integers(0, OBJECTS + 1, PATCHES)
            patches = objects[r, labels] + 0.05 * rng.normal(size=(PATCHES, DIMS))
            patches[labels == 0] = rng.normal(size=(int((labels == 0).sum()), DIMS))  # background: noise
            queries.append(Query(s, f, patches.astype(np.float32), labels))
    return queries, nodes, split_of, room_of, references, scans


def _ranked(queries, nodes, split_of, room_of, references, split="test", **kwargs):
    """The rows of one split (all the world's scans are in ``test`` unless a test splits them)."""
    classes = kwargs.pop("node_classes", None)
    report = retrieval(queries, nodes, Protocol(split_of, room_of, frozenset(references), **kwargs), classes)
    return report["splits"][split] | {"unlabelled": report["unlabelled"]}


def test_pessimistic_ranking_counts_ties_against_the_target():
    assert rank_of_target(np.array([0.5, 0.5, 0.5])) == 2
    assert rank_of_target(np.array([0.9, 0.5, 0.5])) == 0
    assert rank_of_target(np.array([0.4, 0.5, 0.3])) == 1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_score_ranks_last(bad):
    assert rank_of_target(np.array([bad, 0.1, -0.5])) == 2  # the target: last, not first
    assert rank_of_target(np.array([0.2, bad, 0.5])) == 1  # a candidate: below every finite score
    assert rank_of_target(np.array([bad, bad])) == 1  # a tie: against the target


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_embeddings_are_refused_and_huge_ones_normalise(bad):
    queries, nodes, split_of, room_of, references, _ = _world()
    poisoned = [Query(q.scan_id, q.frame_idx, q.patches.copy(), q.labels) for q in queries]
    for q in poisoned:  # one patch per frame: once, this made every query a hit
        q.patches[0, 0] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        _ranked(poisoned, nodes, split_of, room_of, references)
    huge = normalized(np.array([[3e30, 4e30], [1e-30, 0.0], [0.0, 0.0]], np.float32))  # float32 norms overflow
    assert np.allclose(huge, [[0.6, 0.8], [1.0, 0.0], [0.0, 0.0]])
    scaled = {s: v * 1e20 for s, v in nodes.items()}  # a scale does not change cosine retrieval
    assert _ranked(queries, scaled, split_of, room_of, references) == _ranked(queries, nodes, split_of, room_of, references)


def test_all_rows_state_the_candidate_range_and_the_mean_chance():
    """Rooms of 2 and 3 scans: 'all' ranks some queries among more scenes than others."""
    queries, nodes, split_of, room_of, references, _ = _world()
    extra = {f"r{r:02d}_2": r for r in range(ROOMS // 2)}  # half the rooms get a second rescan
    rng = np.random.default_rng(3)
    nodes = {**nodes, **{s: nodes[f"r{r:02d}_0"] for s, r in extra.items()}}
    room_of = {**room_of, **{s: f"room{r}" for s, r in extra.items()}}
    split_of = {**split_of, **{s: "test" for s in extra}}
    queries = queries + [Query(s, 0, rng.normal(size=(PATCHES, DIMS)), np.ones(PATCHES, int)) for s in extra]
    row = _ranked(queries, nodes, split_of, room_of, references)["static"]["all"]
    # 60 scans: a query of a 2-scan room ranks its target among 59, of a 3-scan room among 58
    sizes = [len(nodes) - len([s for s in nodes if room_of[s] == room_of[q.scan_id]]) + 1 for q in queries]
    assert (row["candidates_min"], row["candidates_max"]) == (min(sizes), max(sizes)) == (58, 59)
    assert row["chance_R@1"] == pytest.approx(np.mean([1 / n for n in sizes]))
    assert row["chance_R@1"] != pytest.approx(1 / sizes[0])  # the first query's chance is not the row's
    assert "N50" in _ranked(queries, nodes, split_of, room_of, references)["static"]  # and 'all' beside N50


@pytest.mark.parametrize("pairs", ["reference", "any"])
def test_temporal_pairs_reference_or_any_other_scan(pairs):
    from sgprep.train.retrieval import temporal_target

    room_of = {s: "room" for s in ("a", "b", "c")} | {"x": "other"}
    rooms = {"room": ["a", "b", "c"], "other": ["x"]}
    targets = {temporal_target(s, room_of, rooms, {"a"}, seed, pairs) for s in ("b", "c") for seed in range(20)}
    assert targets == ({"a"} if pairs == "reference" else {"a", "b", "c"})  # rescan↔rescan only with 'any'
    assert temporal_target("x", room_of, rooms, {"a"}, 0, pairs) is None
    with pytest.raises(ValueError):
        temporal_target("b", room_of, rooms, {"a"}, 0, "nearest")


def test_perfect_embeddings_find_every_room():
    queries, nodes, split_of, room_of, references, _ = _world()
    report = _ranked(queries, nodes, split_of, room_of, references)
    for scenario in ("static", "temporal"):
        for n in ("N10", "all"):
            row = report[scenario][n]
            assert row["R@1"] == 1.0 and row["queries"] == len(queries), (scenario, n, row)
    # the target and every scan of the 23 other rooms: 47 candidates, fewer than 50, so 'all'
    assert report["static"]["all"]["candidates_min"] == report["static"]["all"]["candidates_max"] == 2 * (ROOMS - 1) + 1
    assert "N50" not in report["static"]


def test_a_constant_encoder_scores_at_or_below_chance():
    queries, nodes, split_of, room_of, references, _ = _world()
    constant = [Query(q.scan_id, q.frame_idx, np.ones_like(q.patches), q.labels) for q in queries]
    report = _ranked(constant, {s: np.ones_like(v) for s, v in nodes.items()}, split_of, room_of, references)
    for scenario in ("static", "temporal"):
        for row in report[scenario].values():
            assert all(row[f"R@{k}"] <= row[f"chance_R@{k}"] for k in (1, 3, 5)), row
            assert row["R@1"] == 0.0  # every candidate ties the target: it ranks last


def test_a_permutation_of_rooms_scores_chance():
    queries, nodes, split_of, room_of, references, scans = _world()
    rng = np.random.default_rng(5)
    order = rng.permutation(ROOMS)
    while (order == np.arange(ROOMS)).any():  # a derangement: no room keeps its own graph
        order = rng.permutation(ROOMS)
    shuffled = {s: nodes[f"r{order[r]:02d}_{s[-1]}"] for s, r in scans.items()}
    report = _ranked(queries, shuffled, split_of, room_of, references)
    n10 = report["static"]["N10"]
    # 384 queries, chance 0.1: a binomial's 3 σ is 0.046; the tolerance is 0.06
    assert abs(n10["R@1"] - 0.1) < 0.06 and abs(n10["R@5"] - 0.5) < 0.12, n10


def test_queries_without_a_labelled_patch_are_counted_not_scored():
    queries, nodes, split_of, room_of, references, _ = _world()
    blank = [Query(q.scan_id, q.frame_idx, q.patches, np.zeros_like(q.labels)) for q in queries[:5]]
    report = _ranked(blank + queries[5:], nodes, split_of, room_of, references)
    assert report["unlabelled"] == 5 and report["static"]["N10"]["queries"] == len(queries) - 5


def test_candidates_come_from_the_query_split_only():
    queries, nodes, split_of, room_of, references, scans = _world()
    halves = {s: ("val" if r < ROOMS // 2 else "test") for s, r in scans.items()}
    for split in ("val", "test"):
        row = _ranked(queries, nodes, halves, room_of, references, split)["static"]["all"]
        assert row["candidates_max"] == 2 * (ROOMS // 2 - 1) + 1 and row["queries"] == len(queries) // 2
    # a control: a pool drawn across splits would offer the 46 scans of every other room
    assert _ranked(queries, nodes, split_of, room_of, references)["static"]["all"]["candidates_max"] == 47


def _classes(scans, shared: int):
    """Each room's objects take ``shared`` common classes (wall, floor, chair…) and the rest its own."""
    room_classes = {r: np.concatenate([np.arange(shared), 100 + r * OBJECTS + np.arange(OBJECTS - shared)])
                    for r in range(ROOMS)}
    node_classes = {s: room_classes[r] for s, r in scans.items()}
    class_of = {(s, i + 1): int(room_classes[r][i]) for s, r in scans.items() for i in range(OBJECTS)}
    return node_classes, class_of


def _seen(queries, nodes, shared: int, noise: float, seed: int = 2):
    """Frames again, the odd ones showing only objects of the shared classes (a view of the floor
    and a chair), patches at ``noise`` around their object (a weaker model as it grows)."""
    rng = np.random.default_rng(seed)
    out = []
    for q in queries:
        labels = q.labels if q.frame_idx % 2 == 0 else np.where(q.labels > shared, 1 + q.labels % shared, q.labels)
        patches = nodes[q.scan_id][np.maximum(labels, 1) - 1] + noise * rng.normal(size=q.patches.shape)
        patches[labels == 0] = rng.normal(size=(int((labels == 0).sum()), DIMS))
        out.append(Query(q.scan_id, q.frame_idx, patches.astype(np.float32), labels))
    return out


@pytest.mark.parametrize("shared", [3, OBJECTS])
def test_the_semantic_oracle_adds_class_knowledge_not_answers(shared):
    queries, nodes, split_of, room_of, references, scans = _world()
    node_classes, class_of = _classes(scans, shared)
    seen = _seen(queries, nodes, shared, 0.05)
    constant = with_classes([Query(q.scan_id, q.frame_idx, np.ones_like(q.patches), q.labels) for q in seen], class_of)
    flat = {s: np.ones_like(v) for s, v in nodes.items()}
    row = _ranked(constant, flat, split_of, room_of, references, node_classes=node_classes)["static"]["N10"]
    if shared == OBJECTS:  # every room has the same classes: class knowledge alone tells no room apart
        assert row["R@1"] == 0.0
    else:  # class sets alone find the rooms of the frames that see a room's own classes, and only those
        assert row["chance_R@1"] < row["R@1"] < 1.0 and abs(row["R@1"] - 0.5) < 0.05, row
    perfect = _ranked(with_classes(seen, class_of), nodes, split_of, room_of, references, node_classes=node_classes)
    assert perfect["static"]["N10"]["R@1"] == 1.0  # embeddings that tell instances apart need no class help


def test_the_semantic_oracle_is_not_one_by_construction():
    queries, nodes, split_of, room_of, references, scans = _world()
    node_classes, class_of = _classes(scans, 3)
    noisy = _seen(queries, nodes, 3, 10.0)  # a weak model
    model = _ranked(noisy, nodes, split_of, room_of, references)["static"]["N10"]
    oracle = _ranked(with_classes(noisy, class_of), nodes, split_of, room_of, references,
                       node_classes=node_classes)["static"]["N10"]
    assert model["chance_R@1"] < model["R@1"] < oracle["R@1"] < 1.0, (model, oracle)
    wiped = [Query(q.scan_id, q.frame_idx, q.patches, q.labels, np.full(len(q.labels), -1))
             for q in with_classes(noisy, class_of)]  # no class known: the oracle is the model
    assert _ranked(wiped, nodes, split_of, room_of, references, node_classes=node_classes)["static"]["N10"] == model


def test_knowing_only_which_scans_are_references_beats_chance_temporally():
    """Why a model that cannot localise still scores ~2× chance at N = 10 (docs/data.md): in the
    temporal scenario a rescan's target is its reference, while most distractors are rescans, so a
    score that only prefers reference scans (a prior a model can learn from node features) ranks the
    target first among about a quarter of the candidates. 24 rooms of a reference and two rescans, as
    train-minimal's set; ties broken by seeded noise. Control: the noise alone scores chance."""
    from sgprep.train.candidates import stable_seed

    scans = {f"r{r:02d}_{k}": r for r in range(ROOMS) for k in (0, 1, 2)}
    room_of, split_of = {s: f"room{r}" for s, r in scans.items()}, dict.fromkeys(scans, "test")
    references = frozenset(s for s in scans if s.endswith("_0"))
    queries = [Query(s, f, np.zeros((1, 1), np.float32), np.ones(1, np.int64)) for s in scans for f in range(4)]

    def scorer(prior: float):
        def score(q, scene, scenario):
            return prior * (scene in references) + stable_seed(0, q.scan_id, q.frame_idx, scene) / 2**64
        return score

    protocol = Protocol(split_of, room_of, references, scenarios=("temporal",))
    rows = {p: retrieval(queries, dict.fromkeys(scans), protocol, score=scorer(p))["splits"]["test"]["temporal"]["N10"]
            for p in (1.0, 0.0)}
    assert rows[1.0]["R@1"] >= 1.6 * rows[1.0]["chance_R@1"], rows  # measured 0.247 (chance 0.10)
    assert abs(rows[0.0]["R@1"] - 0.1) < 0.06, rows  # measured 0.111; 288 queries: 3 σ of a binomial is 0.053
