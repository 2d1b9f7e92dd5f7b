"""A resumable stage run: which scans need (re)computing, recording each one in the manifest as it
finishes, and removing shards that no longer belong to the outputs (docs/reliability.md).

A scan is skipped when its manifest entry has no error, its shards are all present with the
recorded size and sha256, and it was made under the same settings hash from the same inputs: the
sizes and modification times of every file the scan reads (:func:`fingerprint`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sgprep.config import Config
from sgprep.datasets import Dataset, open_dataset
from sgprep.errors import DataError
from sgprep.store.card import write_card
from sgprep.store.manifest import Manifest, own_folder
from sgprep.store.shards import sha256
from sgprep.store.runner import run_scans, usable_cpus


@dataclass(frozen=True)
class Stage:
    """What the runner needs of a stage.

    Attributes:
        name: its manifest section (``project``, ``graphs``, ``features``).
        tables: its table folders under ``OUT/<dataset>/``: shards there that the manifest does not
            list are stale and removed.
        settings: hash of the settings that shape its products; other settings' outputs are refused.
        unit: the pure per-scan function ``unit(job, threads=…) -> entry``.
        job: scan id → the job ``unit`` takes.
        inputs: scan id → extra input fingerprint text (e.g. the shards a stage reads), or None.
        extra: extra fields of the manifest section.
        gpus: GPUs each task asks a Ray cluster for (``sgprep features --device cuda``: 1).
    """

    name: str
    tables: tuple[str, ...]
    settings: str
    unit: Callable
    job: Callable[[str], object]
    inputs: Callable[[str], str] | None = None
    extra: dict = field(default_factory=dict)
    gpus: float = 0.0


def fingerprint(paths: list[Path], root: Path, content: bool = False) -> str:
    """sha256 of (path relative to ``root``, size, mtime) of every file: what a scan was made from.
    ``content``: the sha256 of each file's bytes instead of its mtime (``--verify-inputs``: reads
    every input once, and sees an edit that kept the size and the mtime)."""
    h = hashlib.sha256()
    for path in sorted(paths):
        stat = path.stat()
        stamp = sha256(path) if content else stat.st_mtime_ns
        h.update(f"{path.relative_to(root)}\t{stat.st_size}\t{stamp}\n".encode())
    return h.hexdigest()


def scan_inputs(dataset: Dataset, scan_id: str, content: bool = False) -> str | None:
    """The fingerprint of one scan's input files; None when the scan cannot be opened (it is then
    recomputed, and fails with its reason)."""
    try:
        return fingerprint(dataset.scan(scan_id).input_files(), dataset.root, content)
    except (DataError, OSError, ValueError):
        return None


def run_stage(cfg: Config, stage: Stage, splits: dict, scans: list[str], on_scan: Callable[[dict], None] | None = None,
              force: bool = False, on_note: Callable[[str], None] | None = None,
              **serial_kwargs) -> tuple[Path, list[dict]]:
    """Run ``stage`` over ``scans``, resuming: returns (manifest path, one entry per scan, reused ones
    marked ``"reused": True``). The manifest is written after every scan."""
    for table in stage.tables:
        own_folder(cfg.out, Path(cfg.out) / cfg.dataset / table)
    manifest = Manifest(cfg.out, cfg.dataset, stage.name)
    stale = manifest.begin(cfg, stage.settings, splits, stage.extra, force)
    dataset = open_dataset(cfg.dataset, cfg.root)
    present = set(dataset.scan_ids())
    stale += manifest.forget([s for s in manifest.section["scans"] if s not in present])
    ignored = [str(p.relative_to(dataset.root)) for p in dataset.ignored()]
    manifest.section["ignored"] = ignored
    if ignored and on_note:
        on_note(f"ignored {len(ignored)} folder(s) of {cfg.root} that are not scans of the dataset "
                f"(misnamed or unlisted): {', '.join(ignored[:5])}{' …' if len(ignored) > 5 else ''}")
    inputs = {s: _inputs(dataset, stage, s, cfg.verify_inputs) for s in scans}
    results, todo = [], []
    for scan_id in scans:
        entry = None if force else manifest.reusable(scan_id, inputs[scan_id])
        if entry is None:
            todo.append(scan_id)
            continue
        results.append({"scan_id": scan_id, "shards": entry["shards"], "report": entry["report"], "reused": True})
        if on_scan:
            on_scan(results[-1])

    def done(result: dict) -> None:
        manifest.record(result, inputs[result["scan_id"]])
        results.append(result)
        if on_scan:
            on_scan(result)

    run_scans(stage.unit, [stage.job(s) for s in todo], _workers(cfg, len(todo), on_note), done, cfg.executor,
              cfg.address, gpus=stage.gpus,
              no_workers=(cfg.workers_warn_s, cfg.workers_fail_s, on_note or (lambda _: None)), **serial_kwargs)
    stale += _unlisted(Path(cfg.out) / cfg.dataset, stage.tables, manifest.listed())
    removed = _remove(stale, manifest.listed())
    if removed and on_note:
        on_note(f"removed {removed} stale shard(s) of {cfg.dataset} '{stage.name}' (other settings, scans no "
                "longer in the dataset, or left by an interrupted run)")
    order = {s: n for n, s in enumerate(scans)}
    path = manifest.write()
    write_card(cfg.out, on_note)  # the Hugging Face card follows what is on disk
    return path, sorted(results, key=lambda r: order[r["scan_id"]])


def _workers(cfg: Config, scans: int, on_note: Callable[[str], None] | None) -> int:
    """Worker processes for ``scans`` scans: ``cfg.jobs``, never more than there are scans; a local
    run asking for more than the machine's CPUs is told it gains nothing (cluster workers are the
    cluster's)."""
    cores = usable_cpus()
    if cfg.jobs > cores and not cfg.address and on_note:
        on_note(f"--jobs {cfg.jobs} is more than the {cores} CPUs of this machine: the extra processes only share "
                "them (and each takes memory)")
    return max(1, min(cfg.jobs, scans))


def _inputs(dataset: Dataset, stage: Stage, scan_id: str, content: bool) -> str | None:
    own = scan_inputs(dataset, scan_id, content)
    if own is None or stage.inputs is None:
        return own
    extra = stage.inputs(scan_id)
    return None if extra is None else hashlib.sha256(f"{own}\n{extra}".encode()).hexdigest()


def _unlisted(folder: Path, tables: tuple[str, ...], listed: set[Path]) -> list[Path]:
    """Shards (and temporary files of interrupted writes) in the stage's table folders that the
    manifest does not list."""
    out = []
    for table in tables:
        if (folder / table).is_dir():
            out += [p for p in (folder / table).iterdir() if p.is_file() and p not in listed
                    and (p.suffix == ".parquet" or p.name.endswith(".tmp"))]
    return out


def _remove(paths: list[Path], keep: set[Path]) -> int:
    removed = 0
    for path in set(paths) - keep:
        if path.is_file():
            path.unlink()
            removed += 1
    return removed
