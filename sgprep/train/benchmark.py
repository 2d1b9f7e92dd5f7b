"""The paper's retrieval protocol on the shards, for any model: patch embeddings of the held-out
frames and node embeddings of the scene graphs in, the Table 1/2 layout out per split (test is the
headline, val serves ablations), with its reference rows (chance, the semantic oracle, a tie-rule
control, and any baselines the caller adds). ``sgprep evaluate`` and ``sgprep train-minimal`` both
report through :func:`evaluate_embeddings`. Torch-free. Reading and checking the inputs:
:mod:`sgprep.train.inputs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgprep.graphs.io import read_rows
from sgprep.train.index import ShardIndex
from sgprep.train.inputs import HELD_OUT, check_nodes, coverage_of, queries_of
from sgprep.train.retrieval import Protocol, Query, retrieval, with_classes

HEADLINE = "test"
#: Why a report has no static rows, by cause.
NO_STATIC = {"map_images": "the maps use images of the query scans (the I modality): a static target would hold "
                           "its own query frames, so, as in the paper, static rows are not reported",
             "no_references": "the dataset has no reference scans (ScanNet): as in the paper, temporal only"}
#: why temporal rows are absent: every room has one scan (ScanNet++ has no rescans)
NO_TEMPORAL = "no room has a second scan (ScanNet++ has no rescans): there are no temporal pairs"


@dataclass(frozen=True)
class Options:
    """How embeddings are evaluated.

    seed: seeds the candidate draws and temporal picks. temporal: ``"reference"`` or ``"any"``
    (:func:`sgprep.train.retrieval.temporal_target`). map_images: the node embeddings used images
    of the scans (the I modality), so static retrieval would see its own query frames and is not
    reported. partial: score what is embedded when val/test scans or frames lack embeddings
    (warned, with the coverage) instead of refusing. sources: the patch and node inputs' names
    for messages (their files).
    """

    seed: int = 0
    temporal: str = "reference"
    map_images: bool = True
    partial: bool = False
    sources: tuple[str, str] = ("patch embeddings", "node embeddings")


Patches = dict[tuple[str, int], np.ndarray]
Nodes = dict[str, tuple[np.ndarray, np.ndarray]]


def evaluate_embeddings(out: str | Path, dataset: str, patches: Patches, nodes: Nodes, options: Options = Options(),
                        baselines: dict[str, tuple[Patches, Nodes]] | None = None) -> dict:
    """The report (docs/data.md § ``sgprep evaluate``).

    Args:
        patches: (scan id, frame) → flat (P·D,) patch embeddings of held-out frames.
        nodes: scan id → ((M,) node ids, (M, D) node embeddings).
        baselines: name → (patches, nodes) of reference models (e.g. an untrained one), reported
            under ``reference.<name>`` through the same protocol and checks.
    Returns:
        ``retrieval.<split>.<static|temporal>.<N10|N50|all>`` (R@1/3/5, chance_R@k, queries,
        candidates_min/max), ``headline`` (the split of the paper's tables: test),
        ``reference.<semantic_oracle|tie_rule_control|baseline>`` in the same layout, ``scenarios``,
        ``static_omitted`` and ``temporal_omitted`` (why, when), ``protocol``, ``coverage``, ``warnings``, ``unlabelled``,
        ``storage_mb_per_scene``, ``retrieval_ms_per_query`` (per candidate count) and
        ``retrieval_threads``.
    """
    index = ShardIndex(out, dataset)
    classes = {s: {int(r["node_id"]): int(r["nyu40"]) for r in read_rows(out, dataset, "nodes", s)}
               for s in set(nodes) & set(index.scans)}
    width = check_nodes(index, nodes, {s: set(m) for s, m in classes.items()}, options.sources[1])
    queries, coverage = queries_of(index, patches, width, options.sources[0])
    warnings = coverage_of(index, nodes, coverage, options.sources, options.partial)
    protocol, omitted = protocol_of(index, options)
    embeddings = {s: e for s, (_, e) in nodes.items()}
    result = retrieval(queries, embeddings, protocol)
    node_classes = {s: np.array([classes[s][int(i)] for i in ids]) for s, (ids, _) in nodes.items()}
    class_of = {(s, n): c for s, m in classes.items() for n, c in m.items()}
    constant = [Query(q.scan_id, q.frame_idx, np.ones_like(q.patches), q.labels) for q in queries]
    reference = {"semantic_oracle": retrieval(with_classes(queries, class_of), embeddings, protocol, node_classes),
                 "tie_rule_control": retrieval(constant, {s: np.ones_like(e) for s, e in embeddings.items()}, protocol)}
    for name, (p, n) in (baselines or {}).items():
        sources = (f"{name} patch embeddings", f"{name} node embeddings")
        reference[name] = retrieval(queries_of(index, p, check_nodes(index, n, {s: set(m) for s, m in classes.items()},
                                                                     sources[1]), sources[0])[0],
                                    {s: e for s, (_, e) in n.items()}, protocol)
    report = {"retrieval": result["splits"], "headline": HEADLINE,
              "reference": {name: r["splits"] for name, r in reference.items()},
              "scenarios": list(protocol.scenarios), "protocol": {"seed": options.seed, "temporal": options.temporal,
                                                                  "map_images": options.map_images},
              "coverage": coverage, "warnings": warnings, "unlabelled": result["unlabelled"],
              "storage_mb_per_scene": storage_mb(index, embeddings),
              "retrieval_ms_per_query": result["ms_per_query"], "retrieval_threads": result["threads"]}
    return report | ({"static_omitted": omitted} if omitted else {}) | \
        ({} if "temporal" in protocol.scenarios else {"temporal_omitted": NO_TEMPORAL})


def storage_mb(index: ShardIndex, embeddings: dict[str, np.ndarray]) -> float:
    """MB of node embeddings per scene, as the table's split stores them: the mean over the
    :data:`HEADLINE` split's scans (the scenes the table ranks), whatever other scans the nodes
    hold (train-minimal embeds the train split's too); over every scan given when none is of it."""
    scans = [s for s in index.split_scans(HEADLINE) if s in embeddings] or list(embeddings)
    return float(np.mean([embeddings[s].nbytes for s in scans]) / 1e6) if scans else 0.0


#: Decimals of the floats in a JSON report (recalls, chance levels, MB, ms, losses): 1e-6 is far
#: below any difference a table shows, and 0.19999999999999996 reads as 0.2
DECIMALS = 6


def rounded(report):
    """``report`` with every float rounded to :data:`DECIMALS` decimals, for writing as JSON."""
    if isinstance(report, float):
        return round(report, DECIMALS)
    if isinstance(report, dict):
        return {k: rounded(v) for k, v in report.items()}
    if isinstance(report, (list, tuple)):
        return [rounded(v) for v in report]
    return report


def report_json(report: dict, sort_keys: bool = False) -> str:
    """The JSON text of a report (:func:`rounded`), as every command writes it."""
    import json

    return json.dumps(rounded(report), indent=1, sort_keys=sort_keys) + "\n"


def protocol_of(index: ShardIndex, options: Options) -> tuple[Protocol, str | None]:
    """The protocol on OUT's splits and rooms, and why static rows are left out (None: they are not)."""
    split_of = {s: split for split in ("train", *HELD_OUT) for s in index.splits[split]}
    references = frozenset(s for s in index.scans if index.room_of.get(s) == s)  # 3RScan: a room is its reference
    # a static target is a reference scan: none in ScanNet (rooms of rescans), every scene in ScanNet++ (one scan a room)
    omitted = NO_STATIC["no_references"] if not references else NO_STATIC["map_images"] if options.map_images else None
    rescanned = len(set(index.room_of.values())) < len(index.room_of)  # temporal pairs need a room's second scan
    scenarios = (() if omitted else ("static",)) + (("temporal",) if rescanned else ())
    return Protocol(split_of, index.room_of, references, options.seed, temporal=options.temporal,
                    scenarios=scenarios), omitted
