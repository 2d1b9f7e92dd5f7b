"""``sgprep baseline``: AnyLoc-style VLAD image database and OpenMask3D-style object retrieval on
evaluate's protocol, with the controls that must fail (leakage refused, shuffled database → chance,
no exclusion window → static 1.0, constant tokens → 0). Protocol tests on synthetic vectors; the
pipeline tests on a small generated 3RScan set with a random-init 2-block ViT-S/14."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("faiss")  # the baselines extra (faiss-cpu); .ci/run reruns this file once it is installed

from sgprep.baselines.run import best_frame  # noqa: E402
from sgprep.baselines.vlad import fit_vocabulary, vlad  # noqa: E402
from sgprep.train.retrieval import Protocol, Query, normalized, retrieval, scene_score  # noqa: E402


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


def test_the_vocabulary_is_fitted_on_every_token_given():
    """faiss fits on a random 256 points per centre unless told otherwise: the vocabulary of 20,000
    tokens must be the means of all of them (control: faiss's default, a sample, is not)."""
    import faiss

    rng = np.random.default_rng(4)
    k, d = 4, 8
    x = normalized(np.eye(d)[:k][rng.integers(0, k, 20_000)] + 0.1 * rng.normal(size=(20_000, d)))  # 4 clear clusters

    def means_of_all(c):  # each centre the unit mean of the tokens nearest it
        assign = np.argmax(x @ c.T, 1)
        return normalized(np.stack([x[assign == j].mean(0) for j in range(k)]))

    got = fit_vocabulary(x, k, seed=0)
    assert np.abs(got - means_of_all(got)).max() < 1e-5
    km = faiss.Kmeans(d, k, niter=25, seed=0, spherical=True)
    km.train(x)
    sample = normalized(km.centroids)
    assert np.abs(sample - means_of_all(sample)).max() > 1e-3  # measured 0.015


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


def _image_db(database, queries, split_of, room_of, refs, window, scored=None):
    """The test split's rows of the image database on ``database`` (``scored``: the frames scored,
    when they differ from the ones the query vectors come from)."""
    vectors = {(q.scan_id, q.frame_idx): database[q.scan_id][1][q.frame_idx] for q in queries}
    score = best_frame(scored or database, vectors, window)
    return retrieval(queries, database, Protocol(split_of, room_of, frozenset(refs)), score=score)["splits"]["test"]


def test_a_score_passed_in_is_ranked_exactly_as_evaluates_own():
    """The patch–node score passed as ``score=`` gives exactly ``retrieval``'s numbers: same draws,
    seeds, ties; so a baseline's score is ranked on evaluate's protocol."""
    rng = np.random.default_rng(2)
    _, _, split_of, room_of, refs = _rooms(n_rooms=14)
    nodes = {s: rng.normal(size=(4, 8)) for s in room_of}
    queries = [Query(s, f, rng.normal(size=(6, 8)), np.array([0, 1, 1, 0, 2, 1])) for s in room_of for f in range(2)]
    queries.append(Query("ref0", 9, rng.normal(size=(6, 8)), np.zeros(6, int)))  # unlabelled
    unit = {s: normalized(e) for s, e in nodes.items()}
    protocol = Protocol(split_of, room_of, frozenset(refs), seed=7)
    ours = retrieval(queries, nodes, protocol, score=lambda q, c, _: scene_score(normalized(q.patches), unit[c]))
    theirs = retrieval(queries, nodes, protocol)
    assert ours["splits"] == theirs["splits"] and ours["unlabelled"] == theirs["unlabelled"] == 1
    assert set(ours["splits"]["test"]["static"]) == {"N10", "all"}


def test_image_db_finds_the_room_and_shuffled_frames_give_chance():
    database, queries, split_of, room_of, refs = _rooms()
    true = _image_db(database, queries, split_of, room_of, refs, window=1)
    assert true["temporal"]["N10"]["R@1"] > 0.9
    rng = np.random.default_rng(5)  # control: every frame moved to a random scene, its scan's size kept
    scans = sorted(database)
    pool = np.concatenate([database[s][1] for s in scans])[rng.permutation(len(scans) * 5)]
    shuffled = {s: (database[s][0], pool[i * 5:(i + 1) * 5]) for i, s in enumerate(scans)}
    bad = _image_db(database, queries, split_of, room_of, refs, window=1, scored=shuffled)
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


# -- the pipeline: generated rooms, projected, random-init ViT features -------------------------------

@pytest.fixture(scope="module")
def featured(tmp_path_factory) -> Path:
    """6 rooms × (1 + 1 rescan) × 2 frames, 5 rooms held out (val/test), with scene graphs and the
    patch_tokens and object_embeddings of a random 2-block ViT-S/14; returns OUT."""
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from dinov2_files import save_official
    from sgprep.config import load_config
    from sgprep.features import extract
    from sgprep.graphs import build
    from sgprep.products import project
    from sgprep.sample import write_rscan

    top = tmp_path_factory.mktemp("baselines")
    write_rscan(top / "raw", rooms=6, rescans=1, frames=2, seed=5, detail=2.0, validation=5)
    project.run(load_config("3rscan", root=str(top / "raw"), out=str(top / "out")))
    build.run(load_config("3rscan", root=str(top / "raw"), out=str(top / "out")))  # nodes, for `evaluate`
    weights = save_official(top / "w" / "dinov2_vits14_pretrain.pth")
    extract.run(load_config("3rscan", root=str(top / "raw"), out=str(top / "out"), **{
        "features.backbone": "vits14", "features.block": 1, "features.crop_size": 28, "features.device": "cpu",
        "features.weights": str(weights)}))
    return top / "out"


def _small(**kw):
    from sgprep.baselines.run import BaselineSettings

    return BaselineSettings(**{"k": 4, **kw})


def test_report_has_evaluates_layout_for_both_methods(featured, tmp_path):
    from typer.testing import CliRunner

    from sgprep.cli import app

    path = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["baseline", "image-db", "object-retrieval", "--dataset", "3rscan", "--out",
                                   str(featured), "--k", "4", "--report", str(path)])
    assert res.exit_code == 0, res.output
    report = json.loads(path.read_text())
    for method, scenarios in (("image-db", {"static", "temporal"}), ("object-retrieval", {"temporal"})):
        r = report["methods"][method]  # object retrieval's map is made from the query frames: no static rows
        assert set(r["scenarios"]) == scenarios and r["headline"] == "test"
        rows = [row for split in r["retrieval"].values() for sc in split.values() for row in sc.values()]
        assert rows and {sc for split in r["retrieval"].values() for sc in split} == scenarios
        for row in rows:
            assert {"R@1", "R@3", "R@5", "chance_R@1", "queries", "candidates_min", "candidates_max"} <= set(row)
        assert r["storage_mb_per_scene"] > 0 and all(ms > 0 for ms in r["retrieval_ms_per_query"].values())
    # image-db stores K·D float32 numbers per frame, 2 frames per scene
    dims = 384
    assert report["methods"]["image-db"]["storage_mb_per_scene"] == pytest.approx(2 * 4 * dims * 4 / 1e6)


def test_a_window_longer_than_the_scans_is_said_not_scored_silently(featured):
    """2 frames per scan: the default window (10) leaves no static target a frame to match, so every
    static query ranks its own scan last. The table says so, naming the count and the flag; with the
    window at 0 (the query itself excluded, the other frame left) it says nothing. A negative window
    (a query matching itself) is refused."""
    from typer.testing import CliRunner

    from sgprep.baselines.run import load_features
    from sgprep.cli import app

    def run(*args):
        return CliRunner().invoke(app, ["baseline", "image-db", "--dataset", "3rscan", "--out", str(featured), "--k",
                                        "4", *args])

    wide, zero, negative = run(), run("--exclude-window", "0"), run("--exclude-window", "-1")
    queries = len(load_features(featured, "3rscan").queries)
    assert wide.exit_code == zero.exit_code == 0, wide.output + zero.output
    said = " ".join(wide.output.split())  # the notes are wrapped at 100 columns
    assert (f"image-db: {queries} of {queries} held-out queries (val and test) have no frame of their own scan outside the ±10 exclusion "
            "window") in said and "--exclude-window" in said
    assert "exclusion window" not in zero.output
    assert negative.exit_code == 2 and "error: --exclude-window: is -1: input should be greater than or equal to 0" in negative.output, negative.output


@pytest.mark.parametrize("split", ["val", "test"])
def test_a_vocabulary_of_held_out_scenes_is_refused(featured, split):
    from sgprep.baselines.run import image_db, load_features
    from sgprep.errors import DataError

    with pytest.raises(DataError, match="leaks"):
        image_db(load_features(featured, "3rscan"), _small(vocabulary_split=split))


def test_constant_tokens_rank_pessimistically_to_zero(featured):
    from sgprep.baselines.run import Features, image_db, load_features, object_retrieval

    def one_hot(a: np.ndarray) -> np.ndarray:
        # a constant whose unit vector is exact: every cosine is exactly 1.0 under any BLAS kernel, so the
        # ties are real ties (a constant of ones normalises to 1/sqrt(D), whose dot products can differ in
        # the last bit between rows of one matrix product, and break ties by rounding)
        out = np.zeros_like(a)
        out[..., 0] = 1
        return out

    real = load_features(featured, "3rscan")
    const = Features(real.index, {s: (f, one_hot(t)) for s, (f, t) in real.tokens.items()},
                     [Query(q.scan_id, q.frame_idx, one_hot(q.patches), q.labels) for q in real.queries],
                     {s: one_hot(e) for s, e in real.objects.items()})
    for method in (image_db, object_retrieval):
        r = method(const, _small())
        rows = [row for split in r["retrieval"].values() for sc in split.values() for row in sc.values()]
        assert rows and all(row[f"R@{k}"] == 0.0 for row in rows for k in (1, 3, 5) if k < row["candidates_min"])


@pytest.mark.parametrize("args, text", [
    (["image-db", "--vocabulary-split", "val"], "leaks"),                 # leakage
    (["image-db", "--k", "100000"], "training tokens"),                   # a vocabulary larger than its data
    (["nearest-neighbour"], "is not a method"),                           # a method sgprep does not have
])
def test_bad_runs_end_in_one_line_and_exit_2(featured, args, text):
    from typer.testing import CliRunner

    from sgprep.cli import app

    res = CliRunner().invoke(app, ["baseline", *args, "--dataset", "3rscan", "--out", str(featured)])
    assert res.exit_code == 2 and text in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) <= 2


def test_features_missing_is_one_line(featured, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from sgprep.cli import app

    out = tmp_path / "out"
    shutil.copytree(featured, out)
    shutil.rmtree(out / "3rscan" / "patch_tokens")
    res = CliRunner().invoke(app, ["baseline", "image-db", "--dataset", "3rscan", "--out", str(out)])
    assert res.exit_code == 2 and "sgprep features" in res.output


# -- `sgprep evaluate --with-baselines`: the model's row beside the baselines' -------------------------

def _model_files(out: Path, tmp_path: Path, constant: bool = False) -> tuple[Path, Path]:
    """Parquet embeddings of a model that tells every (room, instance) apart (one-hot), or of a
    constant one (every vector the same)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from sgprep.store.schemas import node_embedding_schema, patch_embedding_schema
    from sgprep.train.index import ShardIndex

    room_of = ShardIndex(out, "3rscan").room_of
    nodes = pq.read_table(out / "3rscan" / "nodes", columns=["scan_id", "node_id"]).to_pylist()
    slot = {p: i for i, p in enumerate(sorted({(room_of[n["scan_id"]], n["node_id"]) for n in nodes}))}

    def vector(room, label):
        return np.ones(len(slot)) if constant else np.eye(len(slot))[slot[(room, label)]] \
            if (room, label) in slot else np.zeros(len(slot))

    pq.write_table(pa.Table.from_pylist([{**n, "embedding": vector(room_of[n["scan_id"]], n["node_id"]).tolist()}
                                         for n in nodes], node_embedding_schema()), tmp_path / "nodes.parquet")
    rows = [{"scan_id": r["scan_id"], "frame_idx": r["frame_idx"], "embeddings": np.concatenate(
        [vector(room_of[r["scan_id"]], lab) for lab in r["labels"]]).tolist()}
        for r in pq.read_table(out / "3rscan" / "patches", columns=["scan_id", "frame_idx", "labels"]).to_pylist()]
    pq.write_table(pa.Table.from_pylist(rows, patch_embedding_schema()), tmp_path / "patches.parquet")
    return tmp_path / "patches.parquet", tmp_path / "nodes.parquet"


def _evaluate(out: Path, files: tuple[Path, Path], report: Path, *args: str):
    from typer.testing import CliRunner

    from sgprep.cli import app

    res = CliRunner().invoke(app, ["evaluate", "--dataset", "3rscan", "--out", str(out), "--patches", str(files[0]),
                                   "--nodes", str(files[1]), "--no-map-images", "--report", str(report), *args],
                             terminal_width=100)
    assert res.exit_code == 0, res.output
    return json.loads(report.read_text()), res.output


def _cells(report: dict) -> dict[str, dict[str, str]]:
    """method → header → cell of the printed table."""
    from sgprep.baselines.table import methods_table

    header, rows, _ = methods_table(report)
    return {row[0]: dict(zip(header, row)) for row in rows}


def test_evaluate_with_baselines_puts_every_method_in_one_table_and_report(featured, tmp_path):
    from sgprep.baselines.run import REPORT

    files = _model_files(featured, tmp_path)
    alone, _ = _evaluate(featured, files, tmp_path / "alone.json")
    report, printed = _evaluate(featured, files, tmp_path / "r.json", "--with-baselines")
    methods = report["methods"]
    assert set(methods) == {"model", "image-db", "object-retrieval"}
    timed = "retrieval_ms_per_query"  # the model's part is `evaluate`'s own report, unchanged but for the clock
    assert {k: v for k, v in methods["model"].items() if k != timed} == {k: v for k, v in alone.items() if k != timed}
    assert json.loads((featured / "3rscan" / REPORT).read_text()) == report  # kept in OUT for `sgprep report`
    assert report["settings"]["seed"] == 0 and report["settings"]["temporal"] == "reference"
    # same candidate sets: every method's temporal rows have the same queries, scene counts and chance
    keys = ("queries", "candidates_min", "candidates_max", "chance_R@1", "chance_R@3", "chance_R@5")
    temporal = {m: {split: {n: tuple(row[k] for k in keys) for n, row in r["retrieval"][split]["temporal"].items()}
                    for split in r["retrieval"]} for m, r in methods.items()}
    assert temporal["model"] and temporal["model"] == temporal["image-db"] == temporal["object-retrieval"]

    cells = _cells(report)
    assert list(cells) == ["model", "image-db", "object-retrieval", "chance"]
    header = list(cells["model"])
    assert header[0] == "method" and header[-1] == "MB/scene" and len(header) == 2 + 3 * 3
    assert [h.split()[0] for h in header[1:-1]] == ["10"] * 3 + ["50"] * 3 + ["all"] * 3
    test = methods["model"]["retrieval"]["test"]
    assert set(test["temporal"]) == {"all"}  # too few test scenes for N = 10 and 50: their cells say so
    all_temporal = next(h for h in header if h.startswith("all") and "temporal" in h)
    assert cells["model"][all_temporal] == "100.0/100.0/100.0"  # one-hot embeddings: perfect
    assert cells["model"]["10 temporal"] == cells["model"]["50 temporal"] == "—"
    chance = test["temporal"]["all"]
    assert cells["chance"][all_temporal] == "/".join(f"{100 * chance[f'chance_R@{k}']:.1f}" for k in (1, 3, 5))
    assert cells["image-db"]["MB/scene"] == f"{methods['image-db']['storage_mb_per_scene']:.3f}"
    for name in cells:
        assert name in printed
    assert "100.0/100.0/100.0" in printed  # a cell is never folded, even on a narrow terminal


def test_a_methods_row_is_its_own_method_and_a_constant_model_is_zero(featured, tmp_path):
    """Controls: a baseline's row changes when the baseline does (it is not the model's copied), and a
    constant model's row is the pessimistic 0 while the baselines' are not."""
    report, _ = _evaluate(featured, _model_files(featured, tmp_path, constant=True), tmp_path / "r.json",
                          "--with-baselines")
    cells = _cells(report)
    all_temporal = next(h for h in cells["model"] if h.startswith("all") and "temporal" in h)
    n = report["methods"]["model"]["retrieval"]["test"]["temporal"]["all"]["candidates_max"]
    assert n == 5 and cells["model"][all_temporal] == "0.0/0.0/100.0"  # R@5 among 5 scenes is 1 for any model
    assert cells["chance"][all_temporal] == "20.0/60.0/100.0" and not cells["image-db"][all_temporal].startswith("0.0/")
    changed = json.loads(json.dumps(report))
    row = changed["methods"]["image-db"]["retrieval"]["test"]["temporal"]["all"]
    row["R@1"] = 1 - row["R@1"]
    assert _cells(changed)["image-db"][all_temporal] != cells["image-db"][all_temporal]
    assert _cells(changed)["model"] == cells["model"]
