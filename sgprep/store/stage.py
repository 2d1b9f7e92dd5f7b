"""A resumable stage run: which scans need (re)computing, recording each one in the manifest as it
finishes, and removing shards that no longer belong to the outputs (docs/reliability.md).

A scan is skipped when its manifest entry has no error, its shards are all present with the
recorded size and sha256, and it was made under the same settings hash from the same inputs: the
sizes and modification times of every file the scan reads (:func:`fingerprint`).

OUT's manifest is the one source of truth for the settings its outputs were made with
(:data:`READS`, docs/architecture.md): :func:`recorded_settings` gives them to the config of the
next run, and :func:`run_stage` refuses a run that contradicts them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sgprep.config import Config
from sgprep.datasets import Dataset, open_dataset
from sgprep.errors import DataError
from sgprep.store.card import write_card
from sgprep.store.manifest import MANIFEST, Manifest, own_folder, read_manifest
from sgprep.store.schemas import graph_table_name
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


#: The config fields (dotted prefixes) that shape each stage's outputs, stages in pipeline order.
#: A field's recorded value is the one of the first section of OUT, in this order, that records it:
#: the stage that made it, whose outputs the later ones read. Every ``graphs_<source>`` section is a
#: ``graphs`` one; ``features`` is train-minimal's built-in features, made from project's shards.
READS: dict[str, tuple[str, ...]] = {"project": ("root", "split_scheme", "project"),
                                     "graphs": ("root", "split_scheme", "graphs"),
                                     "dinov2": ("root", "split_scheme", "project", "features"),
                                     "features": ("root", "split_scheme", "project")}
#: fields under those prefixes that shape no output: where the model runs, its batch, and the
#: weights' path (their content does, through the sha256 in the settings hash)
UNSHAPING = ("features.weights", "features.device", "features.batch_size")
#: the section whose shards a stage reads: without it the stage has nothing to do
UPSTREAM = {"dinov2": "project", "features": "project"}
#: the command that writes a section
COMMANDS = {"project": "project", "graphs": "graphs", "dinov2": "features", "features": "train-minimal"}


def _kind(section: str) -> str:
    return "graphs" if section.startswith("graphs") else section


def _reads(section: str, source: str) -> tuple[str, ...]:
    """The fields ``section`` records for a run of graphs source ``source``: a graphs section of
    another source shares only the root and the splits."""
    if _kind(section) == "graphs" and section != graph_table_name("graphs", source):
        return READS["graphs"][:2]
    return READS.get(_kind(section), ())


def _shaping(config: dict, prefixes: tuple[str, ...], prefix: str = "") -> dict[str, object]:
    """{dotted field: value} of the leaves of a config mapping under ``prefixes``, :data:`UNSHAPING` left out."""
    out = {}
    for key, value in config.items():
        name = prefix + key
        if isinstance(value, dict):
            out.update(_shaping(value, prefixes, name + "."))
        elif name not in UNSHAPING and any(name == p or name.startswith(p + ".") for p in prefixes):
            out[name] = value
    return out


def _sections(data: dict, dataset: str, source: str) -> list[tuple[str, dict[str, object]]]:
    """(section, the settings it records) of every stage section of ``dataset``, in stage order."""
    sections = data["datasets"].get(dataset, {})
    named = sorted((s for s in sections if _kind(s) in READS), key=lambda s: list(READS).index(_kind(s)))
    return [(s, _shaping(sections[s]["config"], _reads(s, source))) for s in named
            if isinstance(sections[s], dict) and isinstance(sections[s].get("config"), dict)]


def _records(data: dict, dataset: str, source: str) -> dict[str, tuple[object, str]]:
    """dotted field → (its recorded value, the section it comes from: the first in stage order)."""
    out: dict[str, tuple[object, str]] = {}
    for section, settings in _sections(data, dataset, source):
        for key, value in settings.items():
            out.setdefault(key, (value, section))
    return out


def recorded_settings(out: Path, dataset: str, source: str = "annotations") -> dict:
    """The settings OUT's manifest records for ``dataset`` (:data:`READS`; the root absolute), as a
    nested mapping to lay under a run's own (``load_config(recorded=…)``); empty when OUT records no
    run of it. ``source``: the run's graphs source, which picks the graphs section."""
    path = Path(out) / MANIFEST
    nested: dict = {}
    for key, (value, _) in (_records(read_manifest(path), dataset, source) if path.is_file() else {}).items():
        *parents, leaf = key.split(".")
        node = nested
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def _same(key: str, a, b) -> bool:
    return Path(a).resolve() == Path(b).resolve() if key == "root" else a == b


def _shown(key: str, value) -> str:
    return str(Path(value).resolve()) if key == "root" else value if isinstance(value, str) else json.dumps(value)


def check_settings(cfg: Config, stage: str | None, force: bool = False) -> set[str]:
    """Refuse a run of ``stage`` whose settings contradict what OUT records, in one line naming both
    values: before a command reads anything (``run_config``), and again as the stage starts. A field
    an earlier stage made is that stage's to change; one that ``stage`` makes changes with ``force``:
    returns the sections recorded with its old value (this one's included), whose outputs are then
    replaced. ``stage`` None: a command that only reads OUT (``viz``), which may change nothing."""
    path = Path(cfg.out) / MANIFEST
    data = read_manifest(path) if path.is_file() else {"datasets": {}}
    source, order = cfg.graphs.source, list(READS)
    stage = graph_table_name("graphs", source) if stage and _kind(stage) == "graphs" else stage
    sections, records = _sections(data, cfg.dataset, source), _records(data, cfg.dataset, source)
    reads = _reads(stage, source) if stage else tuple(dict.fromkeys(p for v in READS.values() for p in v))
    replaced: set[str] = set()
    for key, value in _shaping(json.loads(cfg.model_dump_json()), reads).items():
        if key not in records or _same(key, value, records[key][0]):
            continue
        was, section = records[key]
        upstream = stage is None or order.index(_kind(section)) < order.index(_kind(stage))
        if upstream or not force:
            fix = (f"leave it out (OUT gives it), or rerun `sgprep {COMMANDS[_kind(section)]}` with it and --force"
                   if upstream else "leave it out to go on with the recorded value, pass --force to replace "
                   "those outputs, or pass another --out")
            raise DataError("--" + key.replace("_", "-") if "." not in key else key,
                            f"{_shown(key, value)} contradicts the {_shown(key, was)} that {path} records for its "
                            f"{cfg.dataset} '{section}' outputs", fix)
        replaced |= {s for s, settings in sections if key in settings and not _same(key, value, settings[key])}
    return replaced


def _upstream(cfg: Config, stage: str, manifest: Manifest, scans: list[str]) -> None:
    """A stage that reads another's shards, with none of them to read, says so (run-level)."""
    needs = UPSTREAM.get(stage)
    if needs is None or scans:
        return
    where = f"--out {cfg.out}"
    if needs not in manifest.data["datasets"].get(cfg.dataset, {}):
        raise DataError(manifest.path, f"records no `{needs}` run of {cfg.dataset}, so `sgprep {COMMANDS[stage]}` has "
                        "nothing to do",
                        f"run `sgprep {needs} --dataset {cfg.dataset} --root DIR {where}` first")
    raise DataError(manifest.path, f"lists no {cfg.dataset} scan of --split {cfg.split} that `{needs}` wrote "
                    f"without error, so `sgprep {COMMANDS[stage]}` has nothing to do",
                    f"run `sgprep {needs} --dataset {cfg.dataset} {where}` on them first (its failed scans say why)")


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
    _upstream(cfg, stage.name, manifest, scans)
    stale = manifest.drop(check_settings(cfg, stage.name, force))
    stale += manifest.begin(cfg, stage.settings, splits, stage.extra, force)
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
