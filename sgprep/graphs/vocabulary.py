"""The attribute words and predicates of a dataset's graphs, built once from the training split and
saved to ``OUT/<dataset>/vocabulary.json``, so that feature widths never change between splits or runs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from sgprep.config import Config
from sgprep.datasets import open_dataset
from sgprep.errors import DataError
from sgprep.store.shards import write_json_atomic

VOCAB_FILE = "vocabulary.json"


def build_vocabulary(cfg: Config, splits: dict[str, list[str]]) -> dict:
    """Attribute words of the training split's objects, the dataset's predicates, and the optional
    coarse predicate map."""
    ds = open_dataset(cfg.dataset, cfg.root)
    train = sorted(splits["train"])
    predicates = list(ds.predicates)
    attributes = sorted(ds.attribute_words(train))
    coarse = None
    if cfg.graphs.predicate_map is not None:
        path = Path(cfg.graphs.predicate_map)
        if not path.is_file():
            raise DataError(path, "is missing", "pass graphs.predicate_map a JSON {predicate: coarse predicate}")
        mapping = json.loads(path.read_text())
        unknown = sorted(set(mapping) - set(predicates))
        if unknown:
            raise DataError(path, f"maps unknown predicates {unknown[:3]}", "use names of relationships.txt")
        coarse = {"map": mapping, "names": sorted(set(mapping.values()))}
    return {"attributes": attributes, "predicates": predicates, "coarse": coarse,
            "built_from": {"split": "train", "scans_sha256": hashlib.sha256("\n".join(train).encode()).hexdigest()}}


def vocabulary(cfg: Config, splits: dict, rebuild: bool = False) -> dict:
    """The saved vocabulary of ``OUT/<dataset>/``, built (and saved) on first use or with ``rebuild``."""
    path = Path(cfg.out) / cfg.dataset / VOCAB_FILE
    fresh = build_vocabulary(cfg, splits)
    if path.is_file() and not rebuild:
        saved = json.loads(path.read_text())
        if saved["built_from"] != fresh["built_from"]:
            raise DataError(path, "was built from another training split", "pass --rebuild-vocabulary to replace it")
        if saved.get("coarse") != fresh["coarse"]:
            raise DataError(path, "was built with another predicate_map", "pass --rebuild-vocabulary to replace it")
        return saved
    write_json_atomic(path, fresh)
    return fresh
