"""The ``sgprep`` console entry point: one subcommand per pipeline stage."""

from __future__ import annotations

import os
import sys
from functools import wraps
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from sgprep import __version__
from sgprep.config import load_config
from sgprep.errors import DataError

app = typer.Typer(help="Ground truth for cross-modal localization on 3D scene graphs (3RScan + 3DSSG, ScanNet).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
console = Console(stderr=True)

DatasetOpt = typer.Option(..., "--dataset", "-d", help="3rscan or scannet")
ConfigOpt = typer.Option(None, "--config", help="YAML config (default: the bundled configs/<dataset>.yaml)")
RootOpt = typer.Option(None, "--root", "-r", help="dataset root (default: from the config)")
OutOpt = typer.Option(None, "--out", "-o", help="output root")
SplitOpt = typer.Option(None, help="train, val, test or all")
SchemeOpt = typer.Option(None, help="resplit, official, or a folder of split files")
JobsOpt = typer.Option(None, "--jobs", "-j", help="scans in parallel")
ForceOpt = typer.Option(False, "--force", help="recompute every scan, and replace outputs of other settings")


def _data_errors(fn):
    """A run-level fault ends the command with one line naming the file or flag and the fix (exit 2),
    never a traceback; an unexpected exception is a bug of sgprep's and says so (exit 3)."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DataError as err:
            console.print(f"[bold red]error:[/] {err}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except (typer.Exit, KeyboardInterrupt):
            raise
        except Exception as err:  # noqa: BLE001 - the last line of defence against a traceback
            if os.environ.get("SGPREP_DEBUG"):
                raise
            console.print(f"[bold red]internal error:[/] {type(err).__name__}: {err}. This is a bug in sgprep: "
                          "please report it (SGPREP_DEBUG=1 shows the traceback)", highlight=False, soft_wrap=True)
            raise typer.Exit(3) from None

    return wrapper


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=console, transient=not sys.stderr.isatty())


def _run_stage(label: str, run, frames: bool = False, **kwargs) -> tuple:
    """Run a stage with a progress bar over scans; print its notes and the scans that failed."""
    failed, notes = [], []
    kwargs["on_note"] = notes.append
    with _progress() as bar:
        scans = bar.add_task(label, total=None)

        def scan_done(result):
            bar.advance(scans)
            if result["report"]["error"]:
                failed.append(result)

        if frames:
            frame_task = bar.add_task("frames", total=None)
            kwargs["on_frame"] = lambda: bar.advance(frame_task)
        manifest, results = run(on_scan=scan_done, **kwargs)
    for note in notes:
        console.print(f"[yellow]note:[/] {note}", highlight=False, soft_wrap=True)
    for r in failed:
        console.print(f"[yellow]failed scan[/] {r['scan_id']}: {r['report']['error']}", highlight=False, soft_wrap=True)
    reused = sum(bool(r.get("reused")) for r in results)
    if reused:
        console.print(f"{reused} of {len(results)} scans were complete already and kept (--force recomputes them)",
                      highlight=False)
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
           config: Optional[Path] = ConfigOpt) -> None:
    """Generate a synthetic dataset in the exact 3RScan(+3DSSG) or ScanNet release layout."""
    from sgprep.sample import write_sample

    cfg = load_config(dataset, config, **{"sample.rooms": rooms, "sample.rescans": rescans, "sample.frames": frames,
                                         "sample.seed": seed, "sample.detail": detail,
                                         "sample.invalid_pose": invalid_pose, "sample.export": export,
                                         "sample.validation": validation}).sample
    total = cfg.rooms * (1 + cfg.rescans) * cfg.frames
    with _progress() as bar:
        task = bar.add_task(f"rendering {dataset} frames", total=total)
        scans = write_sample(dataset, out, cfg, on_frame=lambda: bar.advance(task))
    console.print(f"wrote {len(scans)} {dataset} scans ({total} frames) to {out}")


@app.command()
@_data_errors
def check(dataset: str = DatasetOpt, root: Optional[Path] = RootOpt,
          as_json: bool = typer.Option(False, "--json", help="print the report as JSON on stdout"),
          quick: bool = typer.Option(False, "--quick", help="decode only the first and last frame of each scan"),
          strict: bool = typer.Option(False, "--strict", help="count warnings as errors"),
          config: Optional[Path] = ConfigOpt) -> None:
    """Validate a dataset before any long job, decoding every frame. Exit code 0: clean or warnings only
    (quirks the stages handle); 1: errors (or warnings, with --strict); 2: usage."""
    from sgprep.datasets.check import check_dataset

    cfg = load_config(dataset, config, root=str(root) if root else None)
    with _progress() as bar:
        scans, frames = bar.add_task(f"checking {cfg.root}", total=None), bar.add_task("frames", total=None)
        report = check_dataset(dataset, cfg.root, on_scan=lambda _: bar.advance(scans), quick=quick,
                               on_frame=lambda: bar.advance(frames))
    if as_json:
        print(report.to_json())
    else:
        for f in report.findings:
            colour = "red" if f.severity == "error" else "yellow"
            console.print(f"[{colour}]{f.severity}[/] [{f.check}] {f.path}: {f.problem}" + (f". {f.fix}" if f.fix else ""),
                          highlight=False, soft_wrap=True)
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
        console.print("[bold green]clean[/]" if not report.findings else "[bold red]problems found[/]" if code
                      else "[bold yellow]usable, with warnings[/]")
    raise typer.Exit(report.exit_code(strict))


@app.command()
@_data_errors
def project(dataset: str = DatasetOpt,
            root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
            engine: Optional[str] = typer.Option(None, help="zbuffer or embree"),
            split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
            patch_rule: Optional[str] = typer.Option(None, help="sgprep or vlsg"),
            resolution: Optional[str] = typer.Option(None, help="WIDTHxHEIGHT to project at (default: config)"),
            save_id_maps: Optional[bool] = typer.Option(None, "--save-id-maps/--no-id-maps",
                                                        help="also store lossless per-pixel id maps"),
            jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, config: Optional[Path] = ConfigOpt) -> None:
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
    cfg = load_config(dataset, config, root=str(root) if root else None, **{
        "out": str(out) if out else None, "split": split, "split_scheme": split_scheme, "jobs": jobs,
        "project.engine": engine, "project.patch_rule": patch_rule, "project.resolution": size,
        "project.save_id_maps": save_id_maps})
    manifest, results, failed = _run_stage("scans", run, frames=True, cfg=cfg, force=force)
    projected = sum(r["report"]["projected"] for r in results)
    skipped = sum(len(v) for r in results for v in r["report"]["skipped"].values())
    console.print(f"{dataset}: {len(results) - len(failed)} scans, {projected} frames projected, {skipped} frames "
                  f"skipped, {len(failed)} scans failed → {cfg.out / cfg.dataset}; manifest {manifest}")
    raise typer.Exit(1 if failed else 0)


@app.command()
@_data_errors
def graphs(dataset: str = DatasetOpt,
           root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
           split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
           export: Optional[str] = typer.Option(None, help="also write per-scan graphs as 'graphml' or 'json'"),
           rebuild_vocabulary: bool = typer.Option(False, "--rebuild-vocabulary",
                                                   help="rebuild OUT/<dataset>/vocabulary.json from the training split"),
           jobs: Optional[int] = JobsOpt, force: bool = ForceOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Build one 3D scene graph per scan (nodes, edges, multi-resolution node point clouds) as Parquet.
    Resumes and exits like ``project``."""
    from sgprep.graphs.build import run

    if export not in (None, "graphml", "json"):
        raise DataError("--export", f"unknown format '{export}'", "use graphml or json")
    cfg = load_config(dataset, config, root=str(root) if root else None, out=str(out) if out else None,
                      split=split, split_scheme=split_scheme, jobs=jobs)
    manifest, results, failed = _run_stage("scene graphs", run, cfg=cfg, rebuild_vocabulary=rebuild_vocabulary,
                                           export_format=export, force=force)
    nodes = sum(r["report"]["nodes"] for r in results)
    edges = sum(r["report"]["edges"] for r in results)
    console.print(f"{dataset}: {len(results) - len(failed)} graphs, {nodes} nodes, {edges} edges, {len(failed)} scans "
                  f"failed → {cfg.out / cfg.dataset}; manifest {manifest}")
    raise typer.Exit(1 if failed else 0)


@app.command("train-minimal")
@_data_errors
def train_minimal(dataset: str = typer.Option("3rscan", "--dataset", "-d", help="3rscan or scannet"),
                  root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
                  epochs: int = typer.Option(40, help="training epochs"),
                  modalities: str = typer.Option("PIASR", help="node modalities: any of P, I, A, S, R"),
                  seed: int = typer.Option(0, help="random seed (same seed → same metrics)"),
                  frame: str = typer.Option("reference", help="rescan graphs in their reference's frame, or 'scan'"),
                  report: Optional[Path] = typer.Option(None, help="JSON report path (default OUT/<dataset>/train/report.json)"),
                  force: bool = ForceOpt, config: Optional[Path] = ConfigOpt) -> None:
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

    if frame not in ("reference", "scan"):
        raise DataError("--frame", f"'{frame}' is not 'reference' or 'scan'", "see --help")
    if not modalities or set(modalities) - set(MODALITIES):
        raise DataError("--modalities", f"'{modalities}' is not a combination of {''.join(MODALITIES)}", "e.g. PASR")
    if root is None and config is None:
        root, out = _training_set(dataset), out or Path(load_config(dataset).out) / "synthetic"
    cfg = load_config(dataset, config, root=str(root) if root else None, out=str(out) if out else None)
    _run_stage("projecting", project_stage.run, frames=True, cfg=cfg, force=force)
    _run_stage("scene graphs", graphs_stage.run, cfg=cfg, force=force)
    _run_stage("features", features_stage.run, cfg=cfg, force=force)
    report_path = report or cfg.out / dataset / "train" / "report.json"
    result = train(cfg.out, dataset, TrainSettings(epochs=epochs, modalities=modalities, seed=seed, frame=frame), report_path)
    _retrieval_table(result, f"room retrieval ({dataset}, modalities {modalities})")
    console.print(f"report {report_path}, checkpoint {report_path.with_suffix('.pt')}")


def _training_set(dataset: str) -> Path:
    """The generated 12-room set train-minimal uses without --root (:mod:`sgprep.sample.cache`)."""
    from sgprep.sample import write_sample
    from sgprep.sample.cache import TRAINING_SET as c, ready, training_set, training_set_path

    path = training_set_path(dataset)
    console.print(f"no --root given: training on a synthetic {dataset} set of {c.rooms} rooms × {1 + c.rescans} scans "
                  f"× {c.frames} frames ({c.validation} rooms held out) in {path} (pass --root DIR for real data)",
                  highlight=False)
    if ready(path):
        console.print("  generated on an earlier run and kept (delete the folder to regenerate)")
        return path
    total = c.rooms * (1 + c.rescans) * c.frames
    with _progress() as bar:
        task = bar.add_task("first use: generating it", total=total)
        path, _ = training_set(dataset, lambda folder: write_sample(dataset, folder, c, lambda: bar.advance(task)))
    return path


def _retrieval_table(report: dict, title: str) -> None:
    """The paper's layout: R@1/3/5 per scenario and candidate count, with the reference rows."""
    if not any(report["retrieval"].values()):
        console.print("[yellow]no held-out query has a scene of another room in its split to be told from[/]: "
                      "nothing to rank (generate more rooms)", highlight=False)
        return
    table = Table(title=title)
    for col in ("method", "scenario", "scenes", "queries", "R@1", "R@3", "R@5"):
        table.add_column(col)
    rows = [("model", report["retrieval"]), *((name, r) for name, r in report["reference"].items())]
    for method, section in rows:
        for scenario, settings in section.items():
            for name, r in settings.items():
                table.add_row(method, scenario, f"{name} ({r['candidates']})", str(r["queries"]),
                              *(f"{r[f'R@{k}']:.3f}" for k in (1, 3, 5)))
                if method == "model":
                    table.add_row("chance", scenario, f"{name} ({r['candidates']})", str(r["queries"]),
                                  *(f"{r[f'chance_R@{k}']:.3f}" for k in (1, 3, 5)))
    console.print(table)
    console.print(f"{report['storage_mb_per_scene']:.4f} MB per scene, {report['retrieval_ms_per_query']:.2f} ms per "
                  f"query, {report['unlabelled']} frames without a labelled patch not scored", highlight=False)


@app.command()
@_data_errors
def evaluate(dataset: str = DatasetOpt, out: Optional[Path] = OutOpt,
             patches: Path = typer.Option(..., help="Parquet (file or folder): scan_id, frame_idx, embeddings"),
             nodes: Path = typer.Option(..., help="Parquet (file or folder): scan_id, node_id, embedding"),
             seed: int = typer.Option(0, help="seed of the candidate draws"),
             report: Optional[Path] = typer.Option(None, help="write the JSON report here"),
             config: Optional[Path] = ConfigOpt) -> None:
    """Room retrieval on any model's embeddings, as SceneGraphLoc defines it: static and temporal
    R@1/3/5 among 10, 50 (or all) scenes of the query's split, pessimistic ties, with chance, the
    semantic oracle and a constant-encoder control. Queries: the val and test frames embedded."""
    import json

    from sgprep.train.benchmark import evaluate_embeddings, read_node_embeddings, read_patch_embeddings

    cfg = load_config(dataset, config, out=str(out) if out else None)
    result = evaluate_embeddings(cfg.out, dataset, read_patch_embeddings(patches), read_node_embeddings(nodes), seed)
    _retrieval_table(result, f"room retrieval ({dataset})")
    if report:
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(json.dumps(result, indent=1) + "\n")
        console.print(f"report {report}")
