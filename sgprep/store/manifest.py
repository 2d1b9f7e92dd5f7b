"""``OUT/manifest.json``: per dataset and stage, what was written (shards with sha256, per-scan
reports, totals), from which inputs and under which settings; merged per scan across runs and
splits and rewritten atomically after every scan (docs/reliability.md).

Layout::

    {"sgprep_version": …, "datasets": {<dataset>: {"splits": {...},
        <stage>: {"config_hash": …, "config": {...}, "totals": {...}, …extra,
                  "scans": {<scan_id>: {"shards": {<table>: {path, rows, bytes, sha256}},
                                        "report": {...}, "inputs": <fingerprint>}}}}}}
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import defaultdict
from functools import lru_cache
from pathlib import Path
from typing import Iterator

from sgprep import __version__
from sgprep.config import Config
from sgprep.datasets.splits import SPLITS
from sgprep.errors import DataError
from sgprep.io.files import own_folder  # noqa: F401 - the output folder's rule, used from here
from sgprep.store.shards import sha256, write_json_atomic

MANIFEST = "manifest.json"


def settings_hash(settings: dict) -> str:
    """16 hex digits of the settings that shape a stage's products."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def config_hash(cfg: Config) -> str:
    """Hash of every setting that shapes the projection products: the dataset and the ``project``
    section (not the data location, output folder, split selection or executor)."""
    return settings_hash({"dataset": cfg.dataset, **cfg.project.model_dump(mode="json")})


def totals(entries: list[dict]) -> dict[str, int]:
    """Report values summed over scans: counts add up, lists and {reason: [frames]} count their
    items, flags and errors count the scans that have them."""
    out: dict[str, int] = defaultdict(int)
    for entry in entries:
        for key, value in entry["report"].items():
            if isinstance(value, bool) or value is None:
                out[f"{key}_scans"] += bool(value)
            elif isinstance(value, int):
                out[key] += value
            elif isinstance(value, dict):
                out[key] += sum(v if isinstance(v, int) else len(v) for v in value.values())
            elif isinstance(value, list):
                out[key] += len(value)
            elif isinstance(value, str):
                out[f"{key}_scans"] += 1
    return dict(sorted(out.items()))


def shard_entries(data: dict) -> Iterator[tuple[str, str, str, dict]]:
    """(dataset, scan id, table, shard entry) of every shard that any stage of the manifest ``data``
    lists; the entries are the manifest's own dicts (updating one updates the manifest)."""
    for dataset, section in data["datasets"].items():
        for stage in section.values():
            if isinstance(stage, dict):
                for scan_id, entry in stage.get("scans", {}).items():
                    for table, shard in entry.get("shards", {}).items():
                        yield dataset, scan_id, table, shard


def shard_problem(out: Path, shard: dict) -> str | None:
    """Why a listed shard is not as the manifest records it (missing, another size, another sha256,
    another row count in its Parquet footer), in words naming its path under ``out``; None when it
    is intact."""
    path = Path(out) / shard["path"]
    try:
        stat = path.stat()
    except OSError:
        return f"{shard['path']} is missing"
    if stat.st_size != shard["bytes"]:
        return f"{shard['path']} has {stat.st_size} bytes, the manifest records {shard['bytes']}"
    if _sha256(path, stat.st_size, stat.st_mtime_ns) != shard["sha256"]:
        return f"{shard['path']} does not match the sha256 the manifest records"
    rows = _rows(path, stat.st_size, stat.st_mtime_ns, shard.get("row_group"))
    if rows != shard.get("rows"):  # the footer's count: readers size their work by the manifest's
        return f"{shard['path']} holds {rows} rows" + ("" if shard.get("row_group") is None else
                                                       f" in row group {shard['row_group']}") + \
            f", the manifest records {shard.get('rows')}"
    return None


@lru_cache(maxsize=1 << 16)
def _sha256(path: Path, size: int, mtime: int) -> str:
    """sha256 of a shard, once per file version (a packed file holds many scans)."""
    return sha256(path)


@lru_cache(maxsize=1 << 16)
def _rows(path: Path, size: int, mtime: int, group: int | None) -> int | None:
    """Rows of a shard (or of its row ``group``) from its Parquet footer, once per file version;
    None when the footer cannot be read or has no such group."""
    import pyarrow.parquet as pq

    try:
        meta = pq.ParquetFile(path).metadata
        return meta.num_rows if group is None else meta.row_group(group).num_rows
    except (OSError, ValueError, IndexError, TypeError):
        return None


def damaged_scans(out: Path) -> dict[tuple[str, str], str]:
    """(dataset, scan id) → what is wrong with the first of its shards (of any stage) that is not as
    ``OUT/manifest.json`` records it (:func:`shard_problem`); scans whose shards are all intact are absent."""
    damaged: dict[tuple[str, str], str] = {}
    for dataset, scan_id, table, shard in shard_entries(read_manifest(Path(out) / MANIFEST)):
        problem = None if (dataset, scan_id) in damaged else shard_problem(out, shard)
        if problem:
            damaged[dataset, scan_id] = f"its '{table}' shard {problem}"
    return damaged


def scan_splits(data: dict) -> dict[tuple[str, str], str]:
    """(dataset, scan id) → its split (train, val or test), from the splits the manifest ``data`` records."""
    return {(dataset, scan_id): split for dataset, section in data["datasets"].items() for split in SPLITS
            for scan_id in section.get("splits", {}).get(split, [])}


class Manifest:
    """One stage's section of ``OUT/manifest.json``, updated scan by scan."""

    def __init__(self, out: Path, dataset: str, stage: str):
        self.out, self.dataset, self.stage = Path(out), dataset, stage
        self.path = self.out / MANIFEST
        self.data = read_manifest(self.path) if self.path.is_file() else {"datasets": {}}
        self.section: dict = self.data["datasets"].setdefault(dataset, {}).get(stage, {})
        # shards of another sgprep version may differ in their bytes: recompute them, never reuse
        self.same_version = self.data.get("sgprep_version", __version__) == __version__

    def begin(self, cfg: Config, settings: str, splits: dict, extra: dict | None, force: bool) -> list[str]:
        """Start a run under settings hash ``settings``. Outputs of other settings are refused, or
        with ``force`` removed; returns the shard paths removed."""
        old = self.section.get("config_hash")
        removed = []
        if old is not None and old != settings:
            if not force:
                raise DataError(self.out, f"holds {self.dataset} '{self.stage}' outputs of other settings (hash {old}, "
                                f"this run {settings})", "pass --force to replace them, or pass another --out")
            removed = [p for entry in self.section.get("scans", {}).values() for p in self.shard_paths(entry)]
            self.section = {}
        self.data["datasets"][self.dataset]["splits"] = splits
        # the root absolute: later stages, `report` and `viz` read it from any working directory
        config = {**json.loads(cfg.model_dump_json()), "root": str(Path(cfg.root).resolve())}
        self.section = {**self.section, "config_hash": settings, "config": config,
                        **(extra or {}), "scans": self.section.get("scans", {})}
        self.data["datasets"][self.dataset][self.stage] = self.section
        return removed

    def drop(self, stages: set[str]) -> list[Path]:
        """Remove the sections ``stages`` of the dataset (outputs of settings a forced run replaces,
        this stage's own included); returns their shard paths."""
        sections = self.data["datasets"].setdefault(self.dataset, {})
        paths = [p for name in sorted(stages) for entry in sections.pop(name, {}).get("scans", {}).values()
                 for p in self.shard_paths(entry)]
        if self.stage in stages:
            self.section = {}
        return paths

    def shard_paths(self, entry: dict) -> list[Path]:
        return [self.out / shard["path"] for shard in entry["shards"].values()]

    def reusable(self, scan_id: str, inputs: str | None) -> dict | None:
        """The scan's entry when its shards are complete (present, with the recorded size and sha256)
        and were made from the same inputs under the same settings; else None."""
        entry = self.section["scans"].get(scan_id)
        if entry is None or inputs is None or not self.same_version or entry.get("inputs") != inputs or entry["report"].get("error"):
            return None
        return None if any(shard_problem(self.out, shard) for shard in entry["shards"].values()) else entry

    def record(self, result: dict, inputs: str | None) -> None:
        """Merge one scan's entry and write the manifest (atomically)."""
        self.section["scans"][result["scan_id"]] = {"shards": result["shards"], "report": result["report"],
                                                    "inputs": inputs}
        self.write()

    def forget(self, scan_ids: list[str]) -> list[Path]:
        """Drop the entries of scans the dataset no longer has; returns their shard paths."""
        paths = [p for s in scan_ids for p in self.shard_paths(self.section["scans"].pop(s))]
        self.write()
        return paths

    def listed(self) -> set[Path]:
        """Every shard path the section lists."""
        return {p for entry in self.section["scans"].values() for p in self.shard_paths(entry)}

    def write(self) -> Path:
        scans = dict(sorted(self.section["scans"].items()))
        self.section["scans"] = scans
        self.section["totals"] = totals(list(scans.values()))
        self.data["sgprep_version"] = __version__
        write_json_atomic(self.path, self.data)
        return self.path


def read_manifest(path: Path) -> dict:
    """``OUT/manifest.json``; a corrupt one is a one-line error that says how to recover. So is one
    that lists a shard outside ``OUT/<dataset>/`` (:func:`check_paths`): a manifest is never trusted
    to name a file that sgprep will hash, read or remove."""
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("datasets"), dict):
            raise ValueError("no 'datasets' object")
        check_shape(data)
    except (ValueError, AttributeError, UnicodeDecodeError) as err:
        raise DataError(path, f"is corrupt ({err})", "move it aside and rerun: the stages then recompute every scan "
                        "(pass --force to overwrite the shards in place)") from None
    try:
        check_paths(data, path.parent)
    except (ValueError, AttributeError, TypeError, KeyError) as err:
        raise DataError(path, f"is corrupt ({err})", "nothing was removed; move it aside and rerun: the stages then "
                        "recompute every scan") from None
    return data


def check_shape(data: dict) -> None:
    """Raise ValueError naming the first section or entry of the manifest ``data`` that is not of
    the type the layout (module docstring) gives it: every key of a dataset's section but
    ``splits`` (lists of scan ids) is a stage's object. Every reader then indexes them as such."""
    def expect(value, kind, where: str) -> None:
        if not isinstance(value, kind):
            raise ValueError(  # noqa: TRY004 - a corrupt manifest, as read_manifest reports every one
                f"{where} is {type(value).__name__}, not {'an object' if kind is dict else 'a list'}")

    for dataset, section in data["datasets"].items():
        expect(section, dict, f"datasets.{dataset}")
        for stage, body in section.items():
            where = f"datasets.{dataset}.{stage}"
            if stage == "splits":
                expect(body, dict, where)
                for split, ids in body.items():
                    expect(ids, list, f"{where}.{split}")
                continue
            expect(body, dict, where)
            for key in ("config", "totals", "scans"):
                expect(body.get(key, {}), dict, f"{where}.{key}")
            for scan_id, entry in body.get("scans", {}).items():
                expect(entry, dict, f"{where}.scans.{scan_id}")
                for key in ("shards", "report"):
                    expect(entry.get(key, {}), dict, f"{where}.scans.{scan_id}.{key}")
                for table, shard in entry.get("shards", {}).items():
                    expect(shard, dict, f"{where}.scans.{scan_id}.shards.{table}")


def check_paths(data: dict, out: Path) -> None:
    """Raise ValueError naming the entry when a shard path of the manifest ``data`` is not a relative
    ``.parquet`` path that resolves (symbolic links followed) to a file inside ``out/<dataset>/``
    (an absolute path resolves to itself)."""
    top, folders = Path(out).resolve(), {}
    for dataset, scan_id, table, shard in shard_entries(data):
        rel = shard["path"]
        inside = isinstance(rel, str) and rel.endswith(".parquet") and ".." not in rel.split(os.sep)
        if inside:  # os.path, not pathlib: 9k shards are checked at every manifest read
            path = os.path.join(top, rel)
            folder = os.path.dirname(path)  # resolved once per folder (a few); a shard itself is no link
            if folder not in folders:
                folders[folder] = Path(folder).resolve().is_relative_to(top / str(dataset))
            inside = folders[folder] and not os.path.islink(path)
        if not inside:
            raise ValueError(f"{dataset} scan '{scan_id}' table '{table}' lists the shard {rel!r}, which resolves "
                             f"outside {top / str(dataset)}")
