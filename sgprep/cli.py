"""The ``sgprep`` console entry point: one subcommand per pipeline stage."""

from __future__ import annotations

import os
import signal
import sys
from functools import lru_cache, wraps
from pathlib import Path
from typing import Optional, get_args

import typer
from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)
from rich.table import Table
from rich.text import Text

from sgprep import __version__
from sgprep.config import DATASETS, Config, load_config, parse_sets
from sgprep.errors import DataError, environment_fault, missing_extra

app = typer.Typer(help="Ground truth for cross-modal localization on 3D scene graphs (3RScan + 3DSSG, ScanNet).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# no markup: a message is printed as it is (install hints keep their [extra], ids their brackets);
# soft wrap: a line longer than the terminal is never broken, so a path stays one piece to copy
console = Console(stderr=True, markup=False, highlight=False, soft_wrap=True)


def say(message: str, tag: str = "", style: str = "") -> None:
    """Print one line on stderr: ``tag`` (``error:``, ``note:``) in ``style``, then ``message`` verbatim."""
    console.print(Text.assemble((tag, style), " " if tag and message else "", message))


def _field(key: str):
    """The pydantic field of dotted config key ``key``."""
    model, field = Config, None
    for part in key.split("."):
        field = model.model_fields[part]
        model = field.annotation
    return field


@lru_cache(maxsize=1)
def _bundled() -> dict[str, dict]:
    """Each dataset's bundled config as plain data, read once per process."""
    return {d: load_config(d).model_dump(mode="json") for d in DATASETS}


def _cfg_opt(key: str, *names: str, help: str):
    """An option that overrides config field ``key``: ``--help`` shows the field's choices and its
    bundled default (per dataset where they differ); None means "as the config says"."""
    values = {}
    for d, data in _bundled().items():
        for part in key.split("."):
            data = data[part]
        values[d] = "null" if data is None else "x".join(map(str, data)) if isinstance(data, list) else str(data)
    shown = values["3rscan"] if len(set(values.values())) == 1 else ", ".join(f"{d} {v}" for d, v in values.items())
    choices = [a for a in get_args(_field(key).annotation) if isinstance(a, str)]
    text = help + (f" (one of {', '.join(choices)})" if choices else "")
    return typer.Option(None, *names, help=text, show_default=f"config: {shown}")


DatasetOpt = typer.Option(..., "--dataset", "-d", help=f"dataset layout (one of {', '.join(DATASETS)})")
AnyDatasetOpt = typer.Option(None, "--dataset", "-d", help=f"one of {', '.join(DATASETS)}; default: every dataset "
                             "`project` wrote into OUT (3rscan when there is none)")
ConfigOpt = typer.Option(None, "--config", help="YAML config, full or partial, merged over the bundled "
                         "configs/<dataset>.yaml (`sgprep config` prints the result)")
RootOpt = _cfg_opt("root", "--root", "-r", help="dataset root")
OutOpt = _cfg_opt("out", "--out", "-o", help="output root")
SplitOpt = _cfg_opt("split", "--split", help="which split's scans")
SchemeOpt = _cfg_opt("split_scheme", "--split-scheme", help="resplit, official, or a folder of split files")
JobsOpt = _cfg_opt("jobs", "--jobs", "-j", help="scans in parallel (dask/ray without --address: local workers)")
ExecutorOpt = _cfg_opt("executor", "--executor", help="who runs the scans (docs/cluster.md)")
AddressOpt = _cfg_opt("address", "--address", help="cluster to join: tcp://host:8786 (dask), ray://host:10001 or "
                      "auto (ray); null starts a local one")
VerifyOpt = _cfg_opt("verify_inputs", "--verify-inputs/--no-verify-inputs",
                     help="keep a scan only if its inputs' content is unchanged (hashes every input once)")
ForceOpt = typer.Option(False, "--force", help="recompute every scan, and replace outputs of other settings")
SetOpt = typer.Option(None, "--set", help="set any config field, repeatable: --set project.top_k=5 "
                      "(`sgprep config` lists them)")


def _config(dataset: str, config: Path | None, sets, **overrides) -> Config:
    """The run's config (:func:`sgprep.config.load_config`), its default root found wherever the
    command runs: when the root is the bundled sample's relative ``sample_data/<dataset>`` and the
    working directory has none, the checkout's own (an editable install), else a copy generated once
    into the user cache from the same sample settings."""
    cfg = load_config(dataset, config, parse_sets(sets), **overrides)
    if cfg.root != Path(_bundled()[dataset]["root"]) or cfg.root.is_dir():
        return cfg
    import sgprep
    from sgprep.sample import write_sample
    from sgprep.sample.cache import cached, cached_path, ready

    beside = Path(sgprep.__file__).resolve().parents[1] / cfg.root
    if beside.is_dir():
        return cfg.model_copy(update={"root": beside})
    path = cached_path(dataset, cfg.sample, "sample")
    if not ready(path):
        console.print(f"{cfg.root} is not here: generating the bundled sample into {path} (first use only)")
        cached(dataset, lambda folder: write_sample(dataset, folder, cfg.sample), cfg.sample, "sample")
    return cfg.model_copy(update={"root": path})


INTERRUPTED = "interrupted (Ctrl-C): the scans finished so far are kept, and a rerun of the command goes on from them"


def _data_errors(fn):
    """A run-level fault ends the command with one line naming the file or flag and the fix (exit 2),
    never a traceback; an unexpected exception is a bug of sgprep's and says so (exit 3)."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        pressed = []

        def ctrl_c(*_):
            pressed.append(True)  # remembered even where a library swallows the KeyboardInterrupt
            raise KeyboardInterrupt

        signal.signal(signal.SIGINT, ctrl_c)
        try:
            try:
                return fn(*args, **kwargs)
            finally:
                sys.stdout.flush()  # a closed pipe shows here, within the boundary, not at interpreter exit
                # the outputs are complete and the lock released: a Ctrl-C while the interpreter winds
                # down (joining worker pools) stops it at once, rather than a traceback and exit 0
                signal.signal(signal.SIGINT, lambda *_: (say(INTERRUPTED, "stopped:", "bold yellow"), os._exit(130)))
                if pressed:  # interrupted, even if the run went on (an import cut short inside a scan)
                    raise KeyboardInterrupt
        except DataError as err:
            say(str(err), "error:", "bold red")
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            say(INTERRUPTED, "stopped:", "bold yellow")
            raise typer.Exit(130) from None
        except typer.Exit:
            raise
        except Exception as err:  # noqa: BLE001 - the last line of defence against a traceback
            fault = missing_extra(err) or (environment_fault(err, kwargs.get("out") or ".")
                                           if isinstance(err, OSError) else None)
            if fault is not None:
                if fault.problem.endswith("(EPIPE)"):  # nobody reads stdout any more: let the exit be quiet
                    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                say(str(fault), "error:", "bold red")
                raise typer.Exit(2) from None
            if os.environ.get("SGPREP_DEBUG"):
                raise
            say(f"{type(err).__name__}: {err}. This is a bug in sgprep: please report it (SGPREP_DEBUG=1 shows "
                "the traceback)", "internal error:", "bold red")
            raise typer.Exit(3) from None

    return wrapper


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("eta"), TimeRemainingColumn(),
                    console=console, transient=not sys.stderr.isatty())


def _frame_counts(cfg: Config, scan_ids: list[str]) -> dict[str, int]:
    """Frames ``project`` will label per scan, known up front from each scan's frame listing (the
    ``sequence.zip`` index, the ``.sens`` header); 0 for a scan that cannot be opened (it fails)."""
    from sgprep.datasets import open_dataset

    dataset, step, out = open_dataset(cfg.dataset, cfg.root), cfg.project.frame_step, {}
    for scan_id in scan_ids:
        try:
            out[scan_id] = sum(1 for i in dataset.scan(scan_id).frame_indices() if i % step == 0)
        except (DataError, OSError, ValueError):
            out[scan_id] = 0
    return out


#: seconds without a labelled frame after which the run says why it waits
COMPILE_NOTICE_S = 8.0


def _compile_notice(count: dict):
    """A timer saying once, if no frame is done after :data:`COMPILE_NOTICE_S`, that the first run on a
    machine waits for numba to compile the rasterizer (the bars would sit at 0 with no ETA)."""
    import threading

    def check():
        if not count["seen"] and not count["done"]:
            say("no frame done yet: on a machine's first run, numba compiles the rasterizer (once per machine, "
                "about 40 s); later runs start at once", "note:", "yellow")

    timer = threading.Timer(COMPILE_NOTICE_S, check)
    timer.daemon = True
    timer.start()
    return timer


def _run_stage(label: str, run, frames: bool = False, **kwargs) -> tuple:
    """Run a stage with progress bars over scans (and frames) with totals, rate and ETA; print its
    notes, the scans that failed, and off a terminal one summary line."""
    import time

    from sgprep.datasets import select_scans

    failed, start = [], time.perf_counter()
    kwargs["on_note"] = lambda note: say(note, "note:", "yellow")  # at once: a note may say why the run waits
    scan_ids = select_scans(kwargs["cfg"])[1]
    planned = _frame_counts(kwargs["cfg"], scan_ids) if frames else {}
    count = {"seen": 0, "done": 0}  # frames reported one by one (serial), frames of finished scans
    with _progress() as bar:
        scans = bar.add_task(label, total=len(scan_ids))
        frame_task = bar.add_task("frames", total=sum(planned.values())) if frames else None

        def frames_progress():
            bar.update(frame_task, completed=max(count["seen"], count["done"]))

        def scan_done(result):
            bar.advance(scans)
            if result["report"]["error"]:
                failed.append(result)
            if frames:  # workers elsewhere report a scan's frames when it finishes
                count["done"] += planned.get(result["scan_id"], 0)
                frames_progress()

        if frames:
            kwargs["on_frame"] = lambda: (count.__setitem__("seen", count["seen"] + 1), frames_progress())
        notice = _compile_notice(count) if frames and kwargs["cfg"].jobs == 1 else None  # frames reported one by one
        try:
            manifest, results = run(on_scan=scan_done, **kwargs)
        finally:
            if notice:
                notice.cancel()
    for r in failed:
        say(f"{r['scan_id']}: {r['report']['error']}", "failed scan", "yellow")
    # what this run did; the command's last line says what OUT now holds
    reused = sum(bool(r.get("reused")) for r in results)
    kept = {r["scan_id"] for r in results if r.get("reused")}
    computed = sum(n for s, n in planned.items() if s not in kept)
    console.print(f"{label}, this run: {len(results) - reused} scans computed ({len(failed)} failed)"
                  + (f", {computed} frames" if frames else "") + f" in {time.perf_counter() - start:.1f} s"
                  + (f"; {reused} complete already and kept (--force recomputes them)" if reused else ""))
    return manifest, results, failed


@app.callback(invoke_without_command=True)
def main(version: bool = typer.Option(False, "--version", help="print the version and exit")) -> None:
    if version:
        print(__version__)
        raise typer.Exit()


@app.command()
@_data_errors
def sample(dataset: str = DatasetOpt,
           out: Path = typer.Option(..., "--out", "-o", help="folder to write the dataset into"),
           rooms: Optional[int] = typer.Option(None, help="rooms to generate"),
           rescans: Optional[int] = typer.Option(None, help="extra scans per room"),
           frames: Optional[int] = typer.Option(None, help="frames per scan"),
           seed: Optional[int] = typer.Option(None, help="random seed (same seed → identical bytes)"),
           detail: Optional[float] = typer.Option(None, help="mesh grid cells per metre"),
           invalid_pose: Optional[bool] = typer.Option(None, "--invalid-pose/--no-invalid-pose",
                                                       help="ScanNet: one -inf pose per scan"),
           export: Optional[bool] = typer.Option(None, "--export/--no-export",
                                                 help="ScanNet: also write the SensReader export folders"),
           validation: Optional[int] = typer.Option(None, help="rooms marked validation (default: every third)"),
           sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Generate a synthetic dataset in the exact 3RScan(+3DSSG) or ScanNet release layout."""
    from sgprep.sample import write_sample

    cfg = load_config(dataset, config, parse_sets(sets), **{
        "sample.rooms": rooms, "sample.rescans": rescans, "sample.frames": frames, "sample.seed": seed,
        "sample.detail": detail, "sample.invalid_pose": invalid_pose, "sample.export": export,
        "sample.validation": validation}).sample
    total = cfg.rooms * (1 + cfg.rescans) * cfg.frames
    with _progress() as bar:
        task = bar.add_task(f"rendering {dataset} frames", total=total)
        scans = write_sample(dataset, out, cfg, on_frame=lambda: bar.advance(task))
    console.print(f"wrote {len(scans)} {dataset} scans ({total} frames) to {out}")


@app.command("config")
@_data_errors
def show_config(dataset: str = DatasetOpt, sets: Optional[list[str]] = SetOpt,
                config: Optional[Path] = ConfigOpt) -> None:
    """Print the effective config as YAML: the bundled defaults, then --config FILE (full or partial),
    then --set pairs. Every field is documented in sgprep/config.py; save it to edit and pass back."""
    import yaml

    cfg = load_config(dataset, config, parse_sets(sets))
    print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False, default_flow_style=None), end="")


@app.command()
@_data_errors
def check(dataset: str = DatasetOpt, root: Optional[Path] = RootOpt,
          as_json: bool = typer.Option(False, "--json", help="print the report as JSON on stdout"),
          quick: bool = typer.Option(False, "--quick", help="decode only the first and last frame of each scan"),
          strict: bool = typer.Option(False, "--strict", help="count warnings as errors"),
          sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Validate a dataset before any long job, decoding every frame. Exit code 0: clean or warnings only
    (quirks the stages handle); 1: errors (or warnings, with --strict); 2: usage."""
    from sgprep.datasets.check import check_dataset

    cfg = _config(dataset, config, sets, root=str(root) if root else None)
    with _progress() as bar:
        scans, frames = bar.add_task(f"checking {cfg.root}", total=None), bar.add_task("frames", total=None)
        report = check_dataset(dataset, cfg.root, on_scan=lambda _: bar.advance(scans), quick=quick,
                               on_frame=lambda: bar.advance(frames))
    if as_json:
        print(report.to_json())
    else:
        for f in report.findings:
            colour = "red" if f.severity == "error" else "yellow"
            say(f"[{f.check}] {f.path}: {f.problem}" + (f". {f.fix}" if f.fix else ""), f.severity, colour)
        table = Table(title=f"check {dataset}", show_header=False)
        table.add_row("root", str(cfg.root))
        table.add_row("scans checked", str(report.scans))
        table.add_row("frames decoded", str(report.frames))
        table.add_row("errors", str(len(report.errors)))
        table.add_row("warnings", str(len(report.warnings)))
        for name, n in report.counts().items():
            table.add_row(f"  {name}", str(n))
        console.print(table)
        code = report.exit_code(strict)
        say("", *(("clean", "bold green") if not report.findings else ("problems found", "bold red") if code
                  else ("usable, with warnings", "bold yellow")))
    raise typer.Exit(report.exit_code(strict))


@app.command()
@_data_errors
def project(dataset: str = DatasetOpt,
            root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
            engine: Optional[str] = _cfg_opt("project.engine", "--engine", help="projection engine"),
            split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
            patch_rule: Optional[str] = _cfg_opt("project.patch_rule", "--patch-rule", help="patch label rule"),
            resolution: Optional[str] = _cfg_opt("project.resolution", "--resolution",
                                                 help="WIDTHxHEIGHT to project at (null: native)"),
            save_id_maps: Optional[bool] = _cfg_opt("project.save_id_maps", "--save-id-maps/--no-id-maps",
                                                    help="also store lossless per-pixel id maps"),
            jobs: Optional[int] = JobsOpt, executor: Optional[str] = ExecutorOpt, address: Optional[str] = AddressOpt,
            verify_inputs: Optional[bool] = VerifyOpt, force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt,
            config: Optional[Path] = ConfigOpt) -> None:
    """Project instance meshes into every frame: patch labels, visibility, top-K views, temporal
    correspondences and pose QA, as Parquet shards with a manifest. A rerun keeps the scans that are
    complete. Exit code 0: every scan done; 1: some scans failed (see the manifest); 2: run-level fault."""
    from sgprep.products.project import run

    size = None
    if resolution:
        try:
            size = [int(v) for v in resolution.lower().split("x")]
        except ValueError:
            raise DataError("--resolution", f"'{resolution}' is not WIDTHxHEIGHT", "e.g. --resolution 480x270") from None
    cfg = _config(dataset, config, sets, root=str(root) if root else None, **{
        "out": str(out) if out else None, "split": split, "split_scheme": split_scheme, "jobs": jobs,
        "executor": executor, "address": address, "verify_inputs": verify_inputs, "project.engine": engine, "project.patch_rule": patch_rule,
        "project.resolution": size, "project.save_id_maps": save_id_maps})
    manifest, results, failed = _run_stage(f"projecting {dataset}", run, frames=True, cfg=cfg, force=force)
    projected = sum(r["report"]["projected"] for r in results)
    skipped = sum(len(v) for r in results for v in r["report"]["skipped"].values())
    console.print(f"now in {cfg.out / cfg.dataset}: {len(results) - len(failed)} scans, {projected} frames projected, "
                  f"{skipped} frames skipped, {len(failed)} scans failed; manifest {manifest}")
    raise typer.Exit(1 if failed else 0)


@app.command()
@_data_errors
def graphs(dataset: Optional[str] = AnyDatasetOpt,
           root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
           split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
           export: Optional[str] = typer.Option(None, help="also write per-scan graphs as 'graphml' or 'json'"),
           rebuild_vocabulary: bool = typer.Option(False, "--rebuild-vocabulary",
                                                   help="rebuild OUT/<dataset>/vocabulary.json from the training split"),
           jobs: Optional[int] = JobsOpt, executor: Optional[str] = ExecutorOpt, address: Optional[str] = AddressOpt,
           verify_inputs: Optional[bool] = VerifyOpt, force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt,
           config: Optional[Path] = ConfigOpt) -> None:
    """Build one 3D scene graph per scan (nodes, edges, multi-resolution node point clouds) as Parquet.
    Without --dataset: every dataset `project` wrote into OUT (3RScan when there is none). Resumes
    and exits like ``project``."""
    from sgprep.graphs.build import run

    if export not in (None, "graphml", "json"):
        raise DataError("--export", f"unknown format '{export}'", "use graphml or json")
    code = 0
    for name in _datasets(dataset, out, config, sets):
        cfg = _config(name, config, sets, root=str(root) if root else None, out=str(out) if out else None,
                      split=split, split_scheme=split_scheme, jobs=jobs, executor=executor, address=address,
                      verify_inputs=verify_inputs)
        manifest, results, failed = _run_stage(f"scene graphs ({name})", run, cfg=cfg,
                                               rebuild_vocabulary=rebuild_vocabulary, export_format=export, force=force)
        nodes = sum(r["report"]["nodes"] for r in results)
        edges = sum(r["report"]["edges"] for r in results)
        console.print(f"now in {cfg.out / cfg.dataset}: {len(results) - len(failed)} graphs, {nodes} nodes, {edges} "
                      f"edges, {len(failed)} scans failed; manifest {manifest}")
        code = max(code, 1 if failed else 0)
    raise typer.Exit(code)


@app.command()
@_data_errors
def features(dataset: str = DatasetOpt, root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
             weights: Optional[Path] = typer.Option(None, help="DINOv2 checkpoint: official .pth or timm/HF "
                                                    ".safetensors (default: the torch-hub / HF cache; never downloaded)"),
             backbone: Optional[str] = _cfg_opt("features.backbone", "--backbone", help="DINOv2 size"),
             device: Optional[str] = _cfg_opt("features.device", "--device", help="where the model runs"),
             dtype: Optional[str] = _cfg_opt("features.dtype", "--dtype", help="storage type of the tokens"),
             split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
             jobs: Optional[int] = JobsOpt, executor: Optional[str] = ExecutorOpt, address: Optional[str] = AddressOpt,
             force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Frozen DINOv2 features of every projected scan (docs/features.md): patch tokens per frame in
    patch-label order, and top-K multi-level object embeddings. Resumes and exits like ``project``."""
    from sgprep.features.extract import run

    cfg = _config(dataset, config, sets, root=str(root) if root else None, **{
        "out": str(out) if out else None, "split": split, "split_scheme": split_scheme, "jobs": jobs,
        "executor": executor, "address": address, "features.weights": str(weights) if weights else None,
        "features.backbone": backbone, "features.device": device, "features.dtype": dtype})
    manifest, results, failed = _run_stage(f"features ({dataset})", run, cfg=cfg, force=force)
    frames = sum(r["report"]["frames"] for r in results)
    objects = sum(r["report"]["objects"] for r in results)
    console.print(f"{dataset}: {len(results) - len(failed)} scans, {frames} frames with tokens, {objects} objects "
                  f"with embeddings, {len(failed)} scans failed → {cfg.out / cfg.dataset}; manifest {manifest}")
    raise typer.Exit(1 if failed else 0)


def _datasets(dataset: str | None, out: Path | None, config: Path | None, sets) -> list[str]:
    """``[dataset]`` when given, else every dataset ``project`` wrote into OUT, else ``["3rscan"]``."""
    if dataset is not None:
        return [dataset]
    import json

    folder = out or load_config("3rscan", config, parse_sets(sets)).out
    manifest = Path(folder) / "manifest.json"
    try:
        sections = json.loads(manifest.read_text())["datasets"] if manifest.is_file() else {}
    except (ValueError, KeyError, TypeError):
        raise DataError(manifest, "is not an sgprep manifest", "remove it, or pass --dataset") from None
    return [d for d in DATASETS if "project" in sections.get(d, {})] or ["3rscan"]


@app.command()
@_data_errors
def pack(out: Path = typer.Argument(..., help="output root to pack (holds manifest.json)"),
         target_mb: float = typer.Option(256.0, min=1, help="about how large each packed file grows")) -> None:
    """Merge each table's per-scan shards into a few Parquet files (one row group per scan, split by
    train/val/test) and update the manifest; loaders, evaluate and reruns read both layouts. A scan
    whose shard is missing or damaged stays as it is (exit 1: rerun its stage, then pack again)."""
    from sgprep.store.layout import pack as pack_out
    from sgprep.store.manifest import MANIFEST
    from sgprep.store.output import locked

    if not (out / MANIFEST).is_file():
        raise DataError(out / MANIFEST, "is missing", "pack the OUT folder a stage wrote")
    with locked(out):
        done = pack_out(out, target_mb)
    for why in done["left"]:
        say(f"{why}: rerun the stage that wrote it, then pack again", "not packed", "yellow")
    console.print(f"packed {done['shards']} shards into {done['files']} files under {out}", highlight=False)
    raise typer.Exit(1 if done["left"] else 0)


VIZ_KINDS = ("frame", "object", "graph", "changes", "pose-qa", "stats", "glb")


@app.command()
@_data_errors
def viz(kind: str = typer.Argument(..., help=", ".join(VIZ_KINDS)),
        dataset: str = DatasetOpt, scan: Optional[str] = typer.Option(None, help="scan id (all kinds but stats)"),
        frame: int = typer.Option(0, help="frame index (frame)"),
        object_id: Optional[int] = typer.Option(None, "--object",
                                                help="instance id (object; default: the most seen non-structural)"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="dataset root (default: the one `project` "
                                            "wrote OUT from, as its manifest says)"),
        out: Optional[Path] = OutOpt, to: Path = typer.Option(Path("viz"), help="folder for the PNG"),
        sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Draw one picture of the ground truth as PNG: a frame's label overlay and patch grid, an object's
    top-K views with crops, a scene-graph floor plan, a rescan's changes, a scan's pose QA, or a
    dataset's statistics; or a scan's instance-coloured mesh with its camera frustums as .glb
    (glb). Colours are stable per (room, object)."""
    from sgprep.datasets import open_dataset
    from sgprep.viz import pictures, plans, plots

    if kind not in VIZ_KINDS:
        raise DataError("KIND", f"'{kind}' is not a picture sgprep draws", f"use one of {', '.join(VIZ_KINDS)}")
    out = out or load_config(dataset, config, parse_sets(sets)).out
    if root is None and config is None and "root" not in parse_sets(sets):
        root = _written_root(out, dataset)
    cfg = _config(dataset, config, sets, out=str(out), root=str(root) if root else None)
    if kind == "stats":
        console.print(f"wrote {pictures.save_picture(plots.stats_plot(cfg.out, dataset), to / f'{dataset}-stats.png')}")
        return
    data = open_dataset(dataset, cfg.root)
    s, p = data.scan(_one_scan(data, scan, cfg.root, kind)), cfg.project
    if kind == "glb":
        from sgprep.viz.export import scan_glb

        console.print(f"wrote {scan_glb(s, to / f'{scan}.glb')}")
        return
    if kind == "changes" and not data.has_reference:
        raise DataError("--scan", f"{dataset} has no reference scans to compare a scan with (its rescans are not "
                        "registered to one another)", "`viz changes` needs a dataset with rescans, e.g. 3rscan")
    if kind == "frame":
        _one_frame(cfg.out, dataset, scan, frame)
    if kind == "object" and object_id is None:
        object_id = pictures.most_seen(cfg.out, dataset, s)
        if object_id is None:
            raise DataError("--scan", f"{scan} has no object with a view", "project it first, or pass --object")
    image = {"frame": lambda: pictures.frame_picture(cfg.out, dataset, s, frame, p.resolution, p.patch_grid),
             "object": lambda: pictures.object_sheet(cfg.out, dataset, s, object_id, p.resolution),
             "graph": lambda: plans.graph_picture(cfg.out, dataset, s),
             "changes": lambda: plans.changes_picture(cfg.out, dataset, s),
             "pose-qa": lambda: plots.pose_qa_picture(cfg.out, dataset, s, p.resolution, p.depth_tolerance_m)}[kind]()
    if image is None:
        raise DataError("--scan", f"{scan} is a reference scan: it has nothing to be compared with",
                        "pass one of its rescans")
    console.print(f"wrote {pictures.save_picture(image, to / f'{scan}-{kind}.png')}")


def _written_root(out: Path, dataset: str) -> Path | None:
    """The dataset root ``project`` wrote ``out`` from (its manifest's config), None when unknown."""
    from sgprep.store.manifest import MANIFEST, read_manifest

    try:
        return Path(read_manifest(Path(out) / MANIFEST)["datasets"][dataset]["project"]["config"]["root"])
    except (OSError, DataError, KeyError, TypeError):
        return None


def _one_scan(data, scan: str | None, root: Path, kind: str) -> str:
    """``scan`` when it is a scan of ``data``; else one line listing (the first of) its ids."""
    ids = data.scan_ids()
    shown = ", ".join(ids[:10]) + (f" … ({len(ids)} scans)" if len(ids) > 10 else "")
    if scan is None:
        raise DataError("--scan", f"is required for `viz {kind}`", f"pass one of the scans of {root}: {shown}")
    if scan not in ids:
        raise DataError("--scan", f"'{scan}' is not a scan of {root}", f"pass one of {shown}")
    return scan


def _one_frame(out: Path, dataset: str, scan: str, frame: int) -> None:
    """Nothing when ``frame`` was projected; else one line giving the projected frames as ranges."""
    from sgprep.store.layout import read_scan
    from sgprep.viz.text import spans

    table = read_scan(out, dataset, "patches", scan, columns=["frame_idx"])
    if table is None:
        raise DataError(Path(out) / dataset, f"holds no frames of {scan}", f"run `sgprep project -d {dataset}` first")
    done = table.column("frame_idx").to_pylist()
    if frame not in done:
        raise DataError("--frame", f"{scan} has no projected frame {frame}", f"pass one of {spans(done)}")


@app.command()
@_data_errors
def report(out: Path = typer.Argument(..., help="output root a stage wrote (holds manifest.json)")) -> None:
    """Write a static HTML report into OUT/report/: an index of datasets and scans, and a page per
    scan with its pictures and manifest report. Opens from the file system (no server)."""
    from sgprep.store.manifest import MANIFEST, damaged_scans
    from sgprep.store.output import locked
    from sgprep.viz.report import write_report

    if not (out / MANIFEST).is_file():
        raise DataError(out / MANIFEST, "is missing", "run `sgprep project` into that folder first")

    def progress(done: int, total: int) -> None:
        if not done:
            console.print(f"writing the report of {total} scans into {out / 'report'}", highlight=False, soft_wrap=True)
        bar.update(task, completed=done, total=total)

    with locked(out):  # never while a stage or pack rewrites the shards
        damaged = damaged_scans(out)
        with _progress() as bar:
            task = bar.add_task("report", total=None)
            index = write_report(out, on_progress=progress, damaged=damaged,
                                 on_note=lambda note: say(note, "warning:", "yellow"))
    console.print(f"wrote {index}", highlight=False, soft_wrap=True)
    for (dataset, scan_id), why in sorted(damaged.items()):
        say(f"{dataset} scan {scan_id}: {why}; rerun its stage", "left out", "yellow")
    raise typer.Exit(1 if damaged else 0)


@app.command("train-minimal")
@_data_errors
def train_minimal(dataset: str = typer.Option("3rscan", "--dataset", "-d", help=f"one of {', '.join(DATASETS)}"),
                  root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
                  epochs: int = typer.Option(40, help="training epochs"),
                  modalities: str = typer.Option("PIASR", help="node modalities: any of P, I, A, S, R"),
                  seed: int = typer.Option(0, help="random seed (same seed, torch build and CPU → same "
                                           "metrics, on any thread count: docs/data.md)"),
                  loss: str = typer.Option("paper", help="loss form: 'paper' (its equations) or 'v1' (sgprep's first)"),
                  frame: str = typer.Option("reference", help="rescan graphs in their reference's frame, or 'scan'"),
                  report: Optional[Path] = typer.Option(None, help="JSON report path (default OUT/<dataset>/train/report.json)"),
                  features: str = typer.Option("builtin", help="patch and view features: 'builtin' descriptors, or "
                                               "'dinov2' (runs `sgprep features`; docs/features.md)"),
                  weights: Optional[Path] = typer.Option(None, help="DINOv2 checkpoint for --features dinov2"),
                  force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Train a small SceneGraphLoc-style model on the shards and report room retrieval. Runs the
    project, graphs and feature stages first; they keep what is complete and made from the same
    inputs under the same settings, and refuse outputs of other settings unless --force."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise DataError("torch", "is not installed", "pip install 'sgprep[train]' (a CPU build of torch is enough)") \
            from None
    from sgprep.graphs import build as graphs_stage
    from sgprep.products import project as project_stage
    from sgprep.train import features as features_stage
    from sgprep.train.settings import MODALITIES, TrainSettings
    from sgprep.train.trainer import train

    if features not in ("builtin", "dinov2"):
        raise DataError("--features", f"'{features}' is not 'builtin' or 'dinov2'", "see --help")
    if frame not in ("reference", "scan"):
        raise DataError("--frame", f"'{frame}' is not 'reference' or 'scan'", "see --help")
    if loss not in ("paper", "v1"):
        raise DataError("--loss", f"'{loss}' is not 'paper' or 'v1'", "see --help")
    if not modalities or set(modalities) - set(MODALITIES):
        raise DataError("--modalities", f"'{modalities}' is not a combination of {''.join(MODALITIES)}", "e.g. PASR")
    if root is None and config is None and "root" not in parse_sets(sets):
        root, out = _training_set(dataset), out or Path(load_config(dataset).out) / "synthetic"
    cfg = _config(dataset, config, sets, root=str(root) if root else None, out=str(out) if out else None,
                  **{"features.weights": str(weights) if weights else None})
    _run_stage("projecting", project_stage.run, frames=True, cfg=cfg, force=force)
    _run_stage("scene graphs", graphs_stage.run, cfg=cfg, force=force)
    tables = {}
    if features == "dinov2":
        from sgprep.features import extract as dinov2_stage

        _run_stage("features (DINOv2)", dinov2_stage.run, cfg=cfg, force=force)
        tables = {"patch_table": "patch_tokens", "view_table": "object_embeddings"}
    else:
        _run_stage("features", features_stage.run, cfg=cfg, force=force)
    report_path = report or cfg.out / dataset / "train" / "report.json"
    result = train(cfg.out, dataset, TrainSettings(epochs=epochs, modalities=modalities, seed=seed, frame=frame,
                                                         loss=loss, **tables), report_path)
    _retrieval_table(result, f"room retrieval ({dataset}, modalities {modalities})")
    console.print(f"report {report_path}, checkpoint {report_path.with_suffix('.pt')}")


def _training_set(dataset: str) -> Path:
    """The generated 12-room set train-minimal uses without --root (:mod:`sgprep.sample.cache`)."""
    from sgprep.sample import write_sample
    from sgprep.sample.cache import TRAINING_SET as c, cached, cached_path, ready

    path = cached_path(dataset)
    console.print(f"no --root given: training on a synthetic {dataset} set of {c.rooms} rooms × {1 + c.rescans} scans "
                  f"× {c.frames} frames ({c.validation} rooms held out) in {path} (pass --root DIR for real data)")
    if ready(path):
        console.print("  generated on an earlier run and kept (delete the folder to regenerate)")
        return path
    total = c.rooms * (1 + c.rescans) * c.frames
    with _progress() as bar:
        task = bar.add_task("first use: generating it", total=total)
        path, _ = cached(dataset, lambda folder: write_sample(dataset, folder, c, lambda: bar.advance(task)))
    return path


def _retrieval_table(report: dict, title: str) -> None:
    """The paper's layout for the headline split (test): R@1/3/5 per scenario and candidate count,
    with chance and the reference rows; the other splits are in the JSON report."""
    for warning in report["warnings"]:
        say(warning, "warning:", "yellow")
    split = report["headline"]
    if not any(report["retrieval"].get(split, {}).values()):
        say("nothing to rank (generate more rooms)", f"no {split} query has a scene of another room in its "
            "split to be told from:", "yellow")
        return
    table = Table(title=f"{title}, {split} split")
    for col in ("method", "scenario", "scenes", "queries", "R@1", "R@3", "R@5"):
        table.add_column(col)
    rows = [("model", report["retrieval"]), *((name, r) for name, r in report["reference"].items())]
    for method, section in rows:
        for scenario, settings in section.get(split, {}).items():
            for name, r in settings.items():
                low, high = r["candidates_min"], r["candidates_max"]
                scenes = f"{name} ({low})" if low == high else f"{name} ({low}–{high})"
                table.add_row(method, scenario, scenes, str(r["queries"]), *(f"{r[f'R@{k}']:.3f}" for k in (1, 3, 5)))
                if method == "model":
                    table.add_row("chance", scenario, scenes, str(r["queries"]),
                                  *(f"{r[f'chance_R@{k}']:.3f}" for k in (1, 3, 5)))
    console.print(table)
    if "static_omitted" in report:
        console.print(f"no static rows: {report['static_omitted']}", highlight=False)
    times = ", ".join(f"{name} {ms:.2f} ms" for name, ms in report["retrieval_ms_per_query"].items())
    console.print(f"{report['storage_mb_per_scene']:.4f} MB per scene; retrieval per query ({times}, BLAS on "
                  f"{report['retrieval_threads']} thread); {report['unlabelled']} frames without a labelled patch "
                  "not scored", highlight=False)


def _check_temporal(temporal: str) -> None:
    from sgprep.train.retrieval import TEMPORAL_PAIRS

    if temporal not in TEMPORAL_PAIRS:
        raise DataError("--temporal", f"'{temporal}' is not {' or '.join(map(repr, TEMPORAL_PAIRS))}", "see --help")


@app.command()
@_data_errors
def evaluate(dataset: str = DatasetOpt, out: Optional[Path] = OutOpt,
             patches: Path = typer.Option(..., help="Parquet (file or folder): scan_id, frame_idx, embeddings"),
             nodes: Path = typer.Option(..., help="Parquet (file or folder): scan_id, node_id, embedding"),
             seed: int = typer.Option(0, help="seed of the candidate draws"),
             temporal: str = typer.Option("reference", help="temporal target: a rescan's 'reference', or 'any' "
                                          "other scan of the room (as the original code)"),
             map_images: bool = typer.Option(True, help="the node embeddings used images of the scans (modality I): "
                                             "static rows are then not reported (they would see their own queries)"),
             partial: bool = typer.Option(False, help="score what is embedded when val/test scans or frames lack "
                                          "embeddings (warns with the coverage) instead of refusing"),
             with_baselines: bool = typer.Option(False, help="also run `sgprep baseline image-db object-retrieval` "
                                                 "(default settings) on the same candidate sets and seed, and print "
                                                 "the paper's table: one row per method (docs/baselines.md)"),
             report: Optional[Path] = typer.Option(None, help="write the JSON report here"),
             sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Room retrieval on any model's embeddings, as SceneGraphLoc defines it: static and temporal
    R@1/3/5 among 10, 50 and all scenes of the query's split, per split (test shown, val in the
    report), pessimistic ties, with chance, the semantic oracle and a tie-rule control."""
    from sgprep.train.benchmark import Options, evaluate_embeddings
    from sgprep.train.inputs import read_node_embeddings, read_patch_embeddings

    _check_temporal(temporal)
    cfg = load_config(dataset, config, parse_sets(sets), out=str(out) if out else None)
    options = Options(seed, temporal, map_images, partial, (str(patches), str(nodes)))
    result = evaluate_embeddings(cfg.out, dataset, read_patch_embeddings(patches), read_node_embeddings(nodes), options)
    _retrieval_table(result, f"room retrieval ({dataset})")
    if with_baselines:
        from sgprep.baselines.run import BaselineSettings, run

        baselines = run(cfg.out, dataset, s=BaselineSettings(seed=seed, temporal=temporal))
        result = baselines | {"methods": {"model": result, **baselines["methods"]}}
        _methods_table(result, f"methods ({dataset})")
        _keep_methods(cfg.out, dataset, result)
    _write_report(result, report)


def _methods_table(report: dict, title: str) -> None:
    """The paper's Table 1 on the headline split (test), one row per method of ``report["methods"]``
    (:func:`sgprep.baselines.table.methods_table`); the other splits are in the JSON report."""
    from rich.measure import Measurement

    from sgprep.baselines.table import methods_table

    header, rows, notes = methods_table(report)
    table = Table(title=f"{title}, test split: R@1/R@3/R@5 in % among N scenes, ms per query, MB per scene")
    for col in header:
        table.add_column(col, no_wrap=True)
    for row in rows:
        table.add_row(*row)
    # as wide as it needs (a console never prints wider than itself): a cell is never cut, a wide
    # table runs past a narrow terminal
    width = Measurement.get(console, console.options.update_width(10_000), table).maximum
    Console(stderr=True, markup=False, highlight=False, width=max(console.width, width)).print(table)
    for note in notes:
        say(note, "note:", "yellow")


def _keep_methods(out: Path, dataset: str, result: dict) -> None:
    """Keep the methods report in OUT for `sgprep report` (:data:`sgprep.baselines.run.REPORT`)."""
    from sgprep.baselines.run import save_report

    console.print(f"methods table kept in {save_report(out, dataset, result)} (for `sgprep report`)")


def _write_report(result: dict, report: Path | None) -> None:
    """The JSON report at ``--report``, when given."""
    import json

    from sgprep.store.shards import write_text_atomic

    if report:
        write_text_atomic(report, json.dumps(result, indent=1) + "\n")
        console.print(f"report {report}")


@app.command()
@_data_errors
def baseline(methods: list[str] = typer.Argument(..., help="image-db and/or object-retrieval"),
             dataset: str = DatasetOpt, out: Optional[Path] = OutOpt,
             k: int = typer.Option(32, "--k", help="VLAD clusters (AnyLoc: 8, 16 or 32)"),
             exclude_window: int = typer.Option(10, help="static image-db: frames within ± this many of the query "
                                                "in its own scan never match it (itself included at 0)"),
             vocabulary_split: str = typer.Option("train", help="split the VLAD vocabulary is fitted on (held-out "
                                                  "splits are refused: leakage)"),
             seed: int = typer.Option(0, help="seed of the candidate draws, as `sgprep evaluate --seed`"),
             temporal: str = typer.Option("reference", help="temporal target, as `sgprep evaluate --temporal`"),
             report: Optional[Path] = typer.Option(None, help="also write the JSON report here"),
             sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """The paper's Table 1 baselines from sgprep's frozen features, on evaluate's protocol
    (docs/baselines.md): image-db (AnyLoc-style VLAD image database) and object-retrieval
    (OpenMask3D-style nearest object per patch). Run `sgprep features` first."""
    from sgprep.baselines.run import BaselineSettings, run

    _check_temporal(temporal)
    cfg = load_config(dataset, config, parse_sets(sets), out=str(out) if out else None)
    settings = BaselineSettings(k=k, exclude_window=exclude_window, vocabulary_split=vocabulary_split, seed=seed,
                                temporal=temporal)
    result = run(cfg.out, dataset, tuple(methods), settings)
    _methods_table(result, f"baselines ({dataset})")
    _keep_methods(cfg.out, dataset, result)
    _write_report(result, report)
