"""The data commands: sample, config, check, project, graphs, features and pack."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from sgprep.cli.common import (AddressOpt, AnyDatasetOpt, ConfigOpt, DatasetOpt, ExecutorOpt, ForceOpt, JobsOpt,
                               OutOpt, RootOpt, SchemeOpt, SetOpt, SplitOpt, VerifyOpt, cfg_opt, run_config,
                               data_errors, progress_bar, run_with_progress, app, console, say)
from sgprep.config import DATASETS, load_config, parse_sets
from sgprep.errors import DataError


@app.command()
@data_errors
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
    with progress_bar() as bar:
        task = bar.add_task(f"rendering {dataset} frames", total=total)
        scans = write_sample(dataset, out, cfg, on_frame=lambda: bar.advance(task))
    console.print(f"wrote {len(scans)} {dataset} scans ({total} frames) to {out}")


@app.command("config")
@data_errors
def show_config(dataset: str = DatasetOpt, sets: Optional[list[str]] = SetOpt,
                config: Optional[Path] = ConfigOpt) -> None:
    """Print the effective config as YAML: the bundled defaults, then --config FILE (full or partial),
    then --set pairs. Every field is documented in sgprep/config.py; save it to edit and pass back."""
    import yaml

    cfg = load_config(dataset, config, parse_sets(sets))
    print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False, default_flow_style=None), end="")


@app.command()
@data_errors
def check(dataset: str = DatasetOpt, root: Optional[Path] = RootOpt,
          as_json: bool = typer.Option(False, "--json", help="print the report as JSON on stdout"),
          quick: bool = typer.Option(False, "--quick", help="decode only the first and last frame of each scan"),
          strict: bool = typer.Option(False, "--strict", help="count warnings as errors"),
          sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Validate a dataset before any long job, decoding every frame. Exit code 0: clean or warnings only
    (quirks the stages handle); 1: errors (or warnings, with --strict); 2: usage."""
    from sgprep.datasets.check import check_dataset

    cfg = run_config(dataset, config, sets, from_out=False, root=str(root) if root else None)
    with progress_bar() as bar:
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
@data_errors
def project(dataset: str = DatasetOpt,
            root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
            engine: Optional[str] = cfg_opt("project.engine", "--engine", help="projection engine"),
            split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
            patch_rule: Optional[str] = cfg_opt("project.patch_rule", "--patch-rule", help="patch label rule"),
            resolution: Optional[str] = cfg_opt("project.resolution", "--resolution",
                                                 help="WIDTHxHEIGHT to project at (null: native)"),
            save_id_maps: Optional[bool] = cfg_opt("project.save_id_maps", "--save-id-maps/--no-id-maps",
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
    cfg = run_config(dataset, config, sets, "project", force, root=str(root) if root else None, **{
        "out": str(out) if out else None, "split": split, "split_scheme": split_scheme, "jobs": jobs,
        "executor": executor, "address": address, "verify_inputs": verify_inputs, "project.engine": engine, "project.patch_rule": patch_rule,
        "project.resolution": size, "project.save_id_maps": save_id_maps})
    manifest, results, failed = run_with_progress(f"projecting {dataset}", run, frames=True, cfg=cfg, force=force)
    projected = sum(r["report"]["projected"] for r in results)
    skipped = sum(len(v) for r in results for v in r["report"]["skipped"].values())
    console.print(f"now in {cfg.out / cfg.dataset}: {len(results) - len(failed)} scans, {projected} frames projected, "
                  f"{skipped} frames skipped, {len(failed)} scans failed; manifest {manifest}")
    raise typer.Exit(1 if failed else 0)


@app.command()
@data_errors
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
        cfg = run_config(name, config, sets, "graphs", force, root=str(root) if root else None,
                         out=str(out) if out else None, split=split, split_scheme=split_scheme, jobs=jobs,
                         executor=executor, address=address, verify_inputs=verify_inputs)
        manifest, results, failed = run_with_progress(f"scene graphs ({name})", run, cfg=cfg,
                                               rebuild_vocabulary=rebuild_vocabulary, export_format=export, force=force)
        nodes = sum(r["report"]["nodes"] for r in results)
        edges = sum(r["report"]["edges"] for r in results)
        console.print(f"now in {cfg.out / cfg.dataset}: {len(results) - len(failed)} graphs, {nodes} nodes, {edges} "
                      f"edges, {len(failed)} scans failed; manifest {manifest}")
        code = max(code, 1 if failed else 0)
    raise typer.Exit(code)


@app.command()
@data_errors
def features(dataset: str = DatasetOpt, root: Optional[Path] = RootOpt, out: Optional[Path] = OutOpt,
             weights: Optional[Path] = typer.Option(None, help="DINOv2 checkpoint: official .pth or timm/HF "
                                                    ".safetensors (default: the torch-hub / HF cache; never downloaded)"),
             backbone: Optional[str] = cfg_opt("features.backbone", "--backbone", help="DINOv2 size"),
             device: Optional[str] = cfg_opt("features.device", "--device", help="where the model runs"),
             dtype: Optional[str] = cfg_opt("features.dtype", "--dtype", help="storage type of the tokens"),
             split: Optional[str] = SplitOpt, split_scheme: Optional[str] = SchemeOpt,
             jobs: Optional[int] = JobsOpt, executor: Optional[str] = ExecutorOpt, address: Optional[str] = AddressOpt,
             force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Frozen DINOv2 features of every projected scan (docs/features.md): patch tokens per frame in
    patch-label order, and top-K multi-level object embeddings. Resumes and exits like ``project``."""
    from sgprep.features.extract import run

    cfg = run_config(dataset, config, sets, "dinov2", force, root=str(root) if root else None, **{
        "out": str(out) if out else None, "split": split, "split_scheme": split_scheme, "jobs": jobs,
        "executor": executor, "address": address, "features.weights": str(weights) if weights else None,
        "features.backbone": backbone, "features.device": device, "features.dtype": dtype})
    manifest, results, failed = run_with_progress(f"features ({dataset})", run, frames=True, crops=True, cfg=cfg,
                                                  force=force)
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
@data_errors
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

