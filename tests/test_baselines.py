"""``sgprep baseline``: AnyLoc-style VLAD image database and OpenMask3D-style object retrieval on
evaluate's protocol, with the controls that must fail (leakage refused, shuffled database → chance,
no exclusion window → static 1.0, constant tokens → 0). Protocol tests on synthetic vectors; the
pipeline tests on a small generated 3RScan set with a random-init 2-block ViT-S/14."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sgprep.baselines.protocol import pessimistic_rank, ranked
from sgprep.baselines.run import best_frame
from sgprep.baselines.vlad import fit_vocabulary, vlad
from sgprep.train.retrieval import Query, normalized, retrieval, scene_score


# -- VLAD ---------------------------------------------------------------------------------------------

def _vlad_by_loop(tokens: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """AnyLoc's ``VLAD.generate`` (hard mode) written token by token."""
    k, d = centres.shape
    out = np.zeros((k, d))
    for t in tokens:
        t = t / np.linalg.norm(t)
        c = int(np.argmax(centres @ t))
        out[c] += t - centres[c]
    for c in range(k):
        if np.linalg.norm(out[c]) > 0:
            out[c] /= np.linalg.norm(out[c])
    out = out.reshape(-1)
    return out / np.linalg.norm(out)


def test_vlad_is_anylocs_definition():
    rng = np.random.default_rng(0)
    centres = fit_vocabulary(rng.normal(size=(600, 8)), k=4, seed=1)
    assert np.allclose(np.linalg.norm(centres, axis=1), 1, atol=1e-5)
    tokens = rng.normal(size=(3, 20, 8))
    got = vlad(tokens, centres)
    assert got.shape == (3, 32)
    for f in range(3):
        assert np.allclose(got[f], _vlad_by_loop(tokens[f], centres), atol=1e-5)
    blocks = np.linalg.norm(got.reshape(3, 4, 8), axis=2)  # intra-normalised: each used cluster 1/sqrt(used)
    assert np.allclose(blocks[blocks > 0] ** 2 * (blocks > 0).sum(1, keepdims=True).repeat(4, 1)[blocks > 0], 1,
                       atol=1e-5)


def test_vocabulary_is_seeded_and_refuses_too_few_tokens():
    from sgprep.errors import DataError

    x = np.random.default_rng(1).normal(size=(300, 6))
    assert np.array_equal(fit_vocabulary(x, 5, seed=3), fit_vocabulary(x, 5, seed=3))
    with pytest.raises(DataError, match="training tokens"):
        fit_vocabulary(x[:4], 5)


# -- protocol on synthetic rooms --------------------------------------------------------------------------

def _rooms(n_rooms=30, frames=5, dims=16, seed=0, step=0.25):
    """3RScan-like: each room a reference and a rescan, frames near the room's own direction along a
    smooth path (neighbouring frames alike), all in the test split."""
    rng = np.random.default_rng(seed)
    database, room_of, queries = {}, {}, []
    for r in range(n_rooms):
        centre = rng.normal(size=dims)
        for scan in (f"ref{r}", f"re{r}"):
            room_of[scan] = f"ref{r}"
            path = np.cumsum(rng.normal(scale=step, size=(frames, dims)), axis=0)
            database[scan] = (np.arange(frames), normalized(centre + path))
            queries += [Query(scan, f, np.zeros((1, 1)), np.ones(1, int)) for f in range(frames)]
    split_of = {s: "test" for s in room_of}
    return database, queries, split_of, room_of, {f"ref{r}" for r in range(n_rooms)}


def _image_db(database, queries, split_of, room_of, refs, window):
    vectors = {(q.scan_id, q.frame_idx): database[q.scan_id][1][q.frame_idx] for q in queries}
    return ranked(queries, sorted(database), best_frame(database, vectors, window), split_of, room_of, refs)


def test_same_candidates_and_ranks_as_evaluate():
    """A patch–node score through ``ranked`` gives exactly ``retrieval``'s numbers: same draws, seeds, rule."""
    rng = np.random.default_rng(2)
    _, _, split_of, room_of, refs = _rooms(n_rooms=14)
    nodes = {s: rng.normal(size=(4, 8)) for s in room_of}
    queries = [Query(s, f, rng.normal(size=(6, 8)), np.array([0, 1, 1, 0, 2, 1])) for s in room_of for f in range(2)]
    queries.append(Query("ref0", 9, rng.normal(size=(6, 8)), np.zeros(6, int)))  # unlabelled
    unit = {s: normalized(e) for s, e in nodes.items()}
    ours = ranked(queries, sorted(nodes), lambda q, c, _: scene_score(normalized(q.patches), unit[c]),
                  split_of, room_of, refs, seed=7)
    theirs = retrieval(queries, nodes, split_of, room_of, refs, seed=7)
    for key in ("static", "temporal", "unlabelled"):
        assert ours[key] == theirs[key]
    assert set(ours["static"]) == {"N10", "all"}


def test_image_db_finds_the_room_and_shuffled_frames_give_chance():
    database, queries, split_of, room_of, refs = _rooms()
    true = _image_db(database, queries, split_of, room_of, refs, window=1)
    assert true["temporal"]["N10"]["R@1"] > 0.9
    rng = np.random.default_rng(5)  # control: every frame moved to a random scene, its scan's size kept
    scans = sorted(database)
    pool = np.concatenate([database[s][1] for s in scans])[rng.permutation(len(scans) * 5)]
    shuffled = {s: (database[s][0], pool[i * 5:(i + 1) * 5]) for i, s in enumerate(scans)}
    vectors = {(q.scan_id, q.frame_idx): database[q.scan_id][1][q.frame_idx] for q in queries}
    bad = ranked(queries, scans, best_frame(shuffled, vectors, 1), split_of, room_of, refs)
    row = bad["temporal"]["N10"]
    assert abs(row["R@1"] - row["chance_R@1"]) < 4 * np.sqrt(0.1 * 0.9 / row["queries"]) + 0.02


def test_static_without_exclusion_is_trivially_one():
    """Rooms hard to tell apart from afar (a long walk through each): with the window at 0 (only the
    query itself excluded) its neighbours still match it, and static R@1 is 1.0 — why the window
    exists; window −1 (itself allowed) is 1.0 by construction; a wide window leaves the real task."""
    database, queries, split_of, room_of, refs = _rooms(frames=12, step=1.0)
    recall = {w: _image_db(database, queries, split_of, room_of, refs, window=w)["static"]["N10"]["R@1"]
              for w in (-1, 0, 6)}
    assert recall[-1] == 1.0 and recall[0] == 1.0
    assert recall[6] < 0.8


def test_non_finite_and_tied_scores_rank_pessimistically():
    assert pessimistic_rank(np.array([1.0, 1.0, 0.0])) == 1
    assert pessimistic_rank(np.array([np.nan, 0.0, 0.0])) == 2
    assert pessimistic_rank(np.array([1.0, np.nan, 0.0])) == 1
