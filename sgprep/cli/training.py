"""The model commands: train-minimal, evaluate and baseline, and the tables they print."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from sgprep.cli.common import (ConfigOpt, DatasetOpt, ForceOpt, OutOpt, RootOpt, SetOpt, run_config,
                               data_errors, out_records, progress_bar, run_with_progress, app, console, say)
from sgprep.config import DATASETS, load_config, parse_sets
from sgprep.errors import DataError


@app.command("train-minimal")
@data_errors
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
    if root is None and config is None and "root" not in parse_sets(sets) and not out_records(out, dataset):
        root, out = _training_set(dataset), out or Path(load_config(dataset).out) / "synthetic"
    cfg = run_config(dataset, config, sets, "project", force, root=str(root) if root else None,
                     out=str(out) if out else None, **{"features.weights": str(weights) if weights else None})
    run_with_progress("projecting", project_stage.run, frames=True, cfg=cfg, force=force)
    run_with_progress("scene graphs", graphs_stage.run, cfg=cfg, force=force)
    tables = {}
    if features == "dinov2":
        from sgprep.features import extract as dinov2_stage

        run_with_progress("features (DINOv2)", dinov2_stage.run, cfg=cfg, force=force)
        tables = {"patch_table": "patch_tokens", "view_table": "object_embeddings"}
    else:
        run_with_progress("features", features_stage.run, cfg=cfg, force=force)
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
    with progress_bar() as bar:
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
@data_errors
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
@data_errors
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

