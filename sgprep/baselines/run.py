"""`sgprep baseline`: load the frozen features of one dataset's OUT, build each baseline's map and
rank the held-out frames on evaluate's protocol, through :func:`sgprep.train.retrieval.retrieval`
itself with the baseline's scene score (docs/baselines.md). One report, evaluate's layout per method
under ``methods``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sgprep.baselines.vlad import fit_vocabulary, vlad
from sgprep.errors import DataError
from sgprep.store.shards import write_text_atomic
from sgprep.train.benchmark import HEADLINE, NO_TEMPORAL, Options, protocol_of, report_json
from sgprep.train.candidates import stable_seed
from sgprep.train.index import ShardIndex
from sgprep.train.inputs import HELD_OUT, coverage_of, queries_of, refuse_non_finite
from sgprep.train.retrieval import Query, Score, retrieval

METHODS = ("image-db", "object-retrieval")
#: Where `sgprep baseline` and `sgprep evaluate --with-baselines` keep their last report in OUT, for
#: `sgprep report` (relative to ``OUT/<dataset>``)
REPORT = Path("evaluation") / "methods.json"


class BaselineSettings(BaseModel):
    """``k``: VLAD clusters (AnyLoc: 8, 16 or 32); ``exclude_window``: in the static setting a query
    never matches a frame of its own scan within ±window frame indices (itself included at 0; -1
    would let a query match itself); ``vocabulary_split``: the split whose tokens fit the vocabulary
    (only ``train``: the held-out scenes are what is evaluated); ``max_tokens``: tokens drawn
    (seeded) to fit it; ``seed`` and ``temporal``: the candidate draws' seed and the temporal
    pairing, as ``sgprep evaluate --seed --temporal``; ``partial``: score the held-out scans that
    have features when some lack them (warned, with the coverage), as ``sgprep evaluate --partial``,
    instead of refusing. Bounds are declared here once (``sgprep.config.from_flags`` names the flag)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    k: int = Field(32, ge=1)
    exclude_window: int = Field(10, ge=0)
    vocabulary_split: str = "train"
    max_tokens: int = Field(100_000, ge=1)
    seed: int = 0
    temporal: str = "reference"
    partial: bool = False


@dataclass
class Features:
    """Per scan (frame_idx (F,), tokens (F, P, D) float32) of ``patch_tokens``, the queries, per
    held-out scan its (M, D) object embeddings (:func:`load_objects`), the index, and per held-out
    split the frames with tokens ``{"frames": [with tokens, projected]}``."""

    index: ShardIndex
    tokens: dict[str, tuple[np.ndarray, np.ndarray]]
    queries: list[Query]
    objects: dict[str, np.ndarray]
    coverage: dict = field(default_factory=dict)


#: What makes two feature shards comparable: the same network, layer, facet, width and weights
ORIGIN = ("backbone", "block", "facet", "dims", "weights_sha256")


def origin_of(table) -> dict:
    """The :data:`ORIGIN` of a feature shard (``patch_tokens`` or ``object_embeddings``), from its
    ``sgprep`` schema metadata (:func:`sgprep.features.extract.table_metadata`)."""
    import json

    meta = json.loads((table.schema.metadata or {}).get(b"sgprep", b"{}"))
    return {k: meta.get(k) for k in ORIGIN}


#: what to do about a feature shard holding NaN or inf (a baseline scored on it would rank at random)
_RERUN_FEATURES = "rerun `sgprep features --dataset {} --force` (it checks every batch now)"


def load_tokens(index: ShardIndex, scan_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(F,) frame indices and (F, P, D) float32 tokens of one scan's ``patch_tokens`` shard."""
    import json

    table = index.read("patch_tokens", scan_id)
    meta = json.loads(table.schema.metadata[b"sgprep"])
    col = table.column("tokens").combine_chunks()
    values = np.asarray(col.flatten(), np.float32)
    frames = np.asarray(table.column("frame_idx"), np.int64)
    refuse_non_finite(index.shard_path("patch_tokens", scan_id), values.reshape(len(table), -1), "frame", frames,
                      _RERUN_FEATURES.format(index.dataset))
    return frames, values.reshape(len(table), meta["rows"] * meta["cols"], meta["dims"])


def one_origin(index: ShardIndex, shards: list[tuple[str, str]]) -> None:
    """Refuse features of more than one origin among the (table, scan) ``shards``: a VLAD vocabulary,
    a database and queries, or patches and objects, of two networks do not compare (and their widths
    may differ); one line naming the first shard that differs and the one it differs from."""
    first = None
    for table, scan_id in shards:
        origin = origin_of(index.read(table, scan_id, columns=[]))
        if first is None:
            first = (table, scan_id, origin)
        elif origin != first[2]:
            wrong = {k: v for k, v in origin.items() if v != first[2][k]}
            said = ", ".join(f"{k} {v}" for k, v in wrong.items())
            was = ", ".join(f"{k} {first[2][k]}" for k in wrong)
            raise DataError(index.shard_path(table, scan_id), f"holds features of {said}, but "
                            f"{index.shard_path(*first[:2])} holds {was}",
                            f"rerun `sgprep features --dataset {index.dataset} --force` so that every scan's "
                            "features come from one network")


def load_features(out: str | Path, dataset: str) -> Features:
    """The tokens of every scan with a ``patch_tokens`` shard, the held-out frames as queries and the
    held-out scans' object embeddings."""
    out = Path(out)
    index = ShardIndex(out, dataset)
    folder = out / dataset / "patch_tokens"  # the manifest may still list shards of a removed folder
    scans = [s for s in index.scans if index.rows("patch_tokens", s)] if folder.is_dir() else []
    if not scans:
        raise DataError(folder, "is missing or empty",
                        f"run `sgprep features --dataset {dataset}`")
    held = {sc for split in HELD_OUT for sc in index.split_scans(split)}
    one_origin(index, [("patch_tokens", s) for s in scans] +
               [("object_embeddings", s) for s in sorted(held) if index.rows("object_embeddings", s)])
    tokens = {s: load_tokens(index, s) for s in scans}
    flat = {(s, int(f)): t.reshape(-1) for s, (fi, ts) in tokens.items() if s in held for f, t in zip(fi, ts)}
    width = next(iter(tokens.values()))[1].shape[2]
    queries, coverage = queries_of(index, flat, width, str(folder), splits=HELD_OUT)
    return Features(index, tokens, queries, load_objects(index, sorted(held)), coverage)


def vocabulary(features: Features, s: BaselineSettings) -> np.ndarray:
    """(K, D) VLAD centres from a seeded draw of the vocabulary split's tokens; a held-out split is refused."""
    if s.vocabulary_split in HELD_OUT:
        raise DataError(f"vocabulary split '{s.vocabulary_split}'", "is a held-out split: a vocabulary fitted on the "
                        "scenes it ranks leaks them", "fit it on 'train' (the default)")
    scans = [sc for sc in features.index.split_scans(s.vocabulary_split) if sc in features.tokens]
    if not scans:
        raise DataError(f"vocabulary split '{s.vocabulary_split}'", "has no scan with patch_tokens",
                        f"run `sgprep features` on the {s.vocabulary_split} split too")
    pool = np.concatenate([features.tokens[sc][1].reshape(-1, features.tokens[sc][1].shape[2]) for sc in scans])
    rng = np.random.default_rng(stable_seed(s.seed, "vocabulary"))
    pick = np.sort(rng.permutation(len(pool))[:s.max_tokens])
    return fit_vocabulary(pool[pick], s.k, s.seed)


def image_db(features: Features, s: BaselineSettings, database: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
             ) -> dict:
    """AnyLoc-style: each scene is its frames' VLAD vectors; s(scene, query) = the best cosine
    between the query's VLAD and a database frame's. ``database`` (scan → (frame_idx, (F, K·D)))
    replaces the VLADs computed from the tokens (the shuffle control uses it)."""
    centres = vocabulary(features, s)
    held = {sc for split in HELD_OUT for sc in features.index.split_scans(split)}
    if database is None:
        database = {sc: (fi, vlad(t, centres)) for sc, (fi, t) in features.tokens.items() if sc in held}
    start = time.perf_counter()
    query_vlad = {(q.scan_id, q.frame_idx): vlad(q.patches[None], centres)[0] for q in features.queries}
    embed_ms = 1000 * (time.perf_counter() - start) / max(1, len(query_vlad))

    score = best_frame(database, query_vlad, s.exclude_window)
    # the window keeps a static query's own frames out of its map, so static rows are scored
    protocol, omitted = protocol_of(features.index, Options(s.seed, s.temporal, map_images=False))
    result = retrieval(features.queries, database, protocol, score=score)
    storage = np.mean([v.size * 4 for _, v in database.values()]) / 1e6  # float32, as AnyLoc stores them
    report = _report(result, protocol, omitted, storage, embed_ms)
    blind = sum(not (np.abs(database[q.scan_id][0] - q.frame_idx) > s.exclude_window).any() for q in features.queries)
    if blind and "static" in protocol.scenarios:
        report["static_no_frame_outside_window"] = [int(blind), len(features.queries), s.exclude_window]
    return report


def best_frame(database: dict[str, tuple[np.ndarray, np.ndarray]], queries: dict[tuple[str, int], np.ndarray],
               exclude_window: int) -> Score:
    """The image database's scene score: the best cosine between the query's unit vector
    (``queries[(scan, frame)]``, (K·D,)) and a frame of the scene (``database[scan]`` = (F,) frame
    indices, (F, K·D) unit vectors). In the query's own scan (the static target) frames within
    ±``exclude_window`` of the query never match; a scene with no frame left scores −1."""

    def score(q: Query, scene: str, scenario: str) -> float:
        frames, vectors = database[scene]
        if scene == q.scan_id:
            vectors = vectors[np.abs(frames - q.frame_idx) > exclude_window]
        return float((vectors @ queries[(q.scan_id, q.frame_idx)]).max()) if len(vectors) else -1.0

    return score


def load_objects(index: ShardIndex, scans: list[str]) -> dict[str, np.ndarray]:
    """scan → (M, D) float32: each object's ``object_embeddings`` averaged over its top-K views
    (OpenMask3D's per-object feature); scans without a shard are left out."""
    out = {}
    for sc in scans:
        if not index.rows("object_embeddings", sc):
            continue
        table = index.read("object_embeddings", sc, ["object_id", "embeddings"])
        rows = table.column("embeddings").to_pylist()
        out[sc] = np.array([np.mean(np.asarray(views, np.float32), axis=0) for views in rows], np.float32)
        refuse_non_finite(index.shard_path("object_embeddings", sc), out[sc], "object",
                          table.column("object_id").to_numpy(), _RERUN_FEATURES.format(index.dataset))
    return out


def object_retrieval(features: Features, s: BaselineSettings) -> dict:
    """OpenMask3D-style: each scene is its objects' embeddings; each query patch takes its nearest
    object by cosine and the scene score is evaluate's patch–node rule (paper eq. 4), through
    :func:`sgprep.train.retrieval.retrieval` itself. No training."""
    objects = features.objects
    if not objects:
        raise DataError(features.index.out / features.index.dataset / "object_embeddings", "has no held-out scan",
                        "run `sgprep features` on the val and test splits")
    # the objects' embeddings come from their top-K views, the query frames among them: a map with
    # images, so static rows are left out as `sgprep evaluate` leaves them out (docs/data.md)
    protocol, omitted = protocol_of(features.index, Options(s.seed, s.temporal, map_images=True))
    result = retrieval(features.queries, objects, protocol)
    storage = np.mean([e.size * 4 for e in objects.values()]) / 1e6
    return _report(result, protocol, omitted, storage, 0.0)


def _report(result: dict, protocol, omitted: str | None, storage_mb: float, embed_ms: float) -> dict:
    """evaluate's layout (``retrieval.<split>.<scenario>.<N>``, test the headline)."""
    report = {"retrieval": result["splits"], "headline": HEADLINE, "scenarios": list(protocol.scenarios),
              "unlabelled": result["unlabelled"], "storage_mb_per_scene": float(storage_mb),
              "retrieval_ms_per_query": result["ms_per_query"], "retrieval_threads": result["threads"],
              "embed_ms_per_query": embed_ms}
    return report | ({"static_omitted": omitted} if omitted else {}) | \
        ({} if "temporal" in protocol.scenarios else {"temporal_omitted": NO_TEMPORAL})


def run(out: str | Path, dataset: str, methods: tuple[str, ...] = METHODS, s: BaselineSettings | None = None
        ) -> dict:
    """The report of the chosen methods: ``{"methods": {name: evaluate's layout}, "settings": …,
    "warnings": [coverage warnings of --partial]}`` (``s``: the defaults when None)."""
    s = s or BaselineSettings()
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise DataError("baseline", f"{unknown} is not a method", f"choose from {list(METHODS)}")
    features = load_features(out, dataset)
    warnings = held_out_coverage(features, methods, s.partial)
    build = {"image-db": image_db, "object-retrieval": object_retrieval}
    return {"methods": {m: build[m](features, s) for m in methods}, "settings": s.model_dump(),
            "dataset": dataset, "warnings": warnings}


def held_out_coverage(features: Features, methods: tuple[str, ...], partial: bool) -> list[str]:
    """evaluate's coverage rule (:func:`sgprep.train.inputs.coverage_of`) on each method's map: the
    val/test scans with ``object_embeddings`` (object-retrieval) or ``patch_tokens`` (image-db), and
    the frames with ``patch_tokens``. A short split is refused, or with ``partial`` warned about."""
    folder = features.index.out / features.index.dataset
    warnings = []
    for method in methods:
        table = "object_embeddings" if method == "object-retrieval" else "patch_tokens"
        maps = features.objects if method == "object-retrieval" else features.tokens
        coverage = {split: dict(row) for split, row in features.coverage.items()}
        warnings += coverage_of(features.index, maps, coverage, (str(folder / "patch_tokens"), str(folder / table)),
                                partial, maps=table)
    return warnings


def save_report(out: str | Path, dataset: str, report: dict) -> Path:
    """Write ``report`` to ``OUT/<dataset>/`` :data:`REPORT` atomically (it replaces the last one),
    its floats rounded (:func:`sgprep.train.benchmark.report_json`); returns the path."""
    path = Path(out) / dataset / REPORT
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, report_json(report, sort_keys=True))
    return path
