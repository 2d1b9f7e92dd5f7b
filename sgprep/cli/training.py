"""The model commands: train-minimal, evaluate and baseline, and the tables they print."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from sgprep.cli.common import (ConfigOpt, DatasetOpt, ForceOpt, OutOpt, SetOpt, run_config,
                               data_errors, out_records, progress_bar, run_with_progress, app, console, results, say)
from sgprep.config import DATASETS, from_flags, load_config, parse_sets
from sgprep.errors import DataError, install_hint


@app.command("train-minimal")
@data_errors
def train_minimal(dataset: str = typer.Option("3rscan", "--dataset", "-d", help=f"one of {', '.join(DATASETS)}"),
                  root: Optional[Path] = typer.Option(None, "--root", "-r", help="dataset root; without it (and "
                                                      "without --config or --set root=…) train-minimal generates, "
                                                      "once, a synthetic 12-room set to train on"),
                  out: Optional[Path] = OutOpt,
                  epochs: int = typer.Option(40, help="training epochs"),
                  modalities: str = typer.Option("PIASR", help="node modalities: any of P, I, A, S, R"),
                  seed: int = typer.Option(0, help="random seed (same seed, torch build and CPU → same "
                                           "metrics, on any thread count: docs/data.md)"),
                  loss: str = typer.Option("paper", help="loss form: 'paper' (its equations) or 'v1' (sgprep's first)"),
                  frame: str = typer.Option("reference", help="rescan graphs in their reference's frame, or 'scan'"),
                  report: Optional[Path] = typer.Option(None, help="JSON report path (default OUT/<dataset>/train/report.json)"),
                  features: str = typer.Option("builtin", help="patch and view features: 'builtin' descriptors, or "
                                               "'dinov2' (runs `sgprep features`; docs/features.md)"),
                  weights: Optional[Path] = typer.Option(None, help="DINOv2 checkpoint for --features dinov2; the "
                                                         "backbone is the one the file holds"),
                  with_baselines: bool = typer.Option(False, help="also rank image-db and object-retrieval on the same "
                                                      "candidates (needs `sgprep features` in OUT) and print the "
                                                      "paper's table with the model's row (docs/baselines.md)"),
                  force: bool = ForceOpt, sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """Train a small SceneGraphLoc-style model on the shards and report room retrieval. Runs the
    project, graphs and feature stages first; they keep what is complete and made from the same
    inputs under the same settings, and refuse outputs of other settings unless --force. Writes the
    val and test embeddings into OUT for `sgprep evaluate`, the report and checkpoint (docs/data.md)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise DataError("torch", "is not installed", install_hint("train")) from None
    from sgprep.train import export
    from sgprep.train.settings import MODALITIES, TrainSettings

    _check_choices(features, frame, loss, modalities)
    overrides = {"features.weights": str(weights) if weights else None}
    if root is None and config is None and "root" not in parse_sets(sets) and not out_records(out, dataset):
        root, out = _training_set(dataset), out or Path(load_config(dataset).out) / "synthetic"
        # the generated frames are spread around each room, not a video's neighbours: keep every one
        if "project.frame_step" not in parse_sets(sets):
            overrides["project.frame_step"] = 1
    if weights and "features.backbone" not in parse_sets(sets):
        overrides["features.backbone"] = _backbone_of(weights)
    cfg = run_config(dataset, config, sets, "project", force, root=str(root) if root else None,
                     out=str(out) if out else None, **overrides)
    tables = _stages(cfg, features, force)
    report_path = report or cfg.out / dataset / "train" / "report.json"
    settings = TrainSettings(epochs=epochs, modalities=modalities, seed=seed, frame=frame, loss=loss, **tables)
    with _epochs(epochs) as on_epoch:
        result, _ = export.run(cfg, settings, report_path, force, on_epoch, lambda n: say(n, "note:", "yellow"))
    _retrieval_table(result, f"room retrieval ({dataset}, modalities {modalities})")
    console.print(f"report {report_path}, checkpoint {report_path.with_suffix('.pt')} (docs/data.md § report.pt); "
                  f"embeddings for `sgprep evaluate` in {cfg.out / dataset}/{{{export.PATCH_TABLE},{export.NODE_TABLE}}}")
    if with_baselines:
        _with_baselines(cfg, result, f"train-minimal {'+'.join(m for m in MODALITIES if m in modalities)}", seed)


def _stages(cfg, features: str, force: bool) -> dict:
    """Run (or keep) the project, graphs and feature stages; returns the tables to train on
    (:class:`sgprep.train.settings.TrainSettings` fields: the built-in descriptors' by default)."""
    from sgprep.graphs import build as graphs_stage
    from sgprep.products import project as project_stage
    from sgprep.train import features as features_stage

    run_with_progress("projecting", project_stage.run, frames=True, cfg=cfg, force=force)
    run_with_progress("scene graphs", graphs_stage.run, cfg=cfg, force=force)
    if features == "builtin":
        run_with_progress("features", features_stage.run, cfg=cfg, force=force)
        return {}
    from sgprep.features import extract as dinov2_stage

    run_with_progress("features (DINOv2)", dinov2_stage.run, cfg=cfg, force=force)
    return {"patch_table": "patch_tokens", "view_table": "object_embeddings"}


def _check_choices(features: str, frame: str, loss: str, modalities: str) -> None:
    """One line naming the flag whose value train-minimal does not know."""
    from sgprep.train.settings import MODALITIES

    if features not in ("builtin", "dinov2"):
        raise DataError("--features", f"'{features}' is not 'builtin' or 'dinov2'", "see --help")
    if frame not in ("reference", "scan"):
        raise DataError("--frame", f"'{frame}' is not 'reference' or 'scan'", "see --help")
    if loss not in ("paper", "v1"):
        raise DataError("--loss", f"'{loss}' is not 'paper' or 'v1'", "see --help")
    if not modalities or set(modalities) - set(MODALITIES):
        raise DataError("--modalities", f"'{modalities}' is not a combination of {''.join(MODALITIES)}", "e.g. PIASR")


def _backbone_of(weights: Path) -> str:
    """The DINOv2 backbone a checkpoint holds, from its token width (each backbone has its own), said on stderr."""
    from sgprep.features.checkpoint import BACKBONES, held_backbone

    name, width = held_backbone(weights)
    if name is None:
        raise DataError(weights, f"holds no DINOv2 backbone sgprep knows ({width}-dim tokens)",
                        f"pass weights of one of {', '.join(BACKBONES)} (docs/features.md)")
    say(f"{weights} holds DINOv2 {name} weights ({width}-dim tokens): backbone {name}", "note:", "yellow")
    return name


def _epochs(total: int):
    """A context giving ``on_epoch(epoch, loss, held-out R@1)``: a bar on a terminal, a line per epoch off one."""
    import sys
    from contextlib import contextmanager

    def line(epoch: int, loss: float, r1: float | None) -> str:
        return f"epoch {epoch + 1}/{total}: loss {loss:.4f}" + ("" if r1 is None else f", val R@1 {r1:.3f}")

    @contextmanager
    def shown():
        if not sys.stderr.isatty():
            yield lambda *a: console.print(line(*a))
            return
        with progress_bar() as bar:
            task = bar.add_task("training", total=total)
            yield lambda *a: bar.update(task, advance=1, description=f"training, {line(*a)}")

    return shown()


def _with_baselines(cfg, model: dict, name: str, seed: int) -> None:
    """The paper's table: the model's row beside image-db, object-retrieval and chance, when OUT has
    the frozen features; a note saying how to get them when it has not."""
    from sgprep.baselines.run import BaselineSettings, run

    if not (cfg.out / cfg.dataset / "patch_tokens").is_dir():
        say(f"no baselines: {cfg.out / cfg.dataset} has no patch_tokens; run `sgprep features` (or pass --features "
            "dinov2 --weights W) for the paper's table", "warning:", "yellow")
        return
    baselines = run(cfg.out, cfg.dataset, s=BaselineSettings(seed=seed))
    result = baselines | {"methods": {name: model, **baselines["methods"]}}
    _methods_table(result, f"methods ({cfg.dataset})")
    _keep_methods(cfg.out, cfg.dataset, result)


def _training_set(dataset: str) -> Path:
    """The generated 12-room set train-minimal uses without --root (:mod:`sgprep.sample.cache`)."""
    from sgprep.sample import write_sample
    from sgprep.sample.cache import cached, cached_path, ready, training_set

    c = training_set(dataset)
    path = cached_path(dataset, c)
    scans = f"{1 + c.rescans} scan{'s' * bool(c.rescans)}"
    console.print(f"no --root given: training on a synthetic {dataset} set of {c.rooms} rooms × {scans} "
                  f"× {c.frames} frames ({c.validation} rooms held out) in {path} (pass --root DIR for real data)")
    if ready(path):
        console.print("  generated on an earlier run and kept (delete the folder to regenerate)")
        return path
    total = c.rooms * (1 + c.rescans) * c.frames
    with progress_bar() as bar:
        task = bar.add_task("first use: generating it", total=total)
        path, _ = cached(dataset, lambda folder: write_sample(dataset, folder, c, lambda: bar.advance(task)), c)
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
    _print_table(table)
    if "static_omitted" in report:
        _print_note(f"no static rows: {report['static_omitted']}")
    if "temporal_omitted" in report:
        _print_note(f"no temporal rows: {report['temporal_omitted']}")
    times = ", ".join(f"{name} {ms:.2f} ms" for name, ms in report["retrieval_ms_per_query"].items())
    _print_note(f"{report['storage_mb_per_scene']:.4f} MB per scene; retrieval per query ({times}, BLAS on "
                f"{report['retrieval_threads']} thread); {report['unlabelled']} frames without a labelled patch "
                "not scored")


def _print_table(table: Table) -> None:
    """A results table on stdout, as wide as it needs (a console never prints wider than itself, and
    off a terminal rich assumes 80 columns): a cell is never cut or folded."""
    from rich.measure import Measurement

    width = Measurement.get(results, results.options.update_width(10_000), table).maximum
    Console(markup=False, highlight=False, width=width).print(table)


#: Columns of what the model commands print on stdout: every table and line fits
WIDTH = 100


def _print_note(text: str) -> None:
    """A line that belongs to a results table, on stdout, wrapped at :data:`WIDTH` columns."""
    import textwrap

    results.print(textwrap.fill(text, WIDTH, subsequent_indent="  ", break_on_hyphens=False))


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
    from sgprep.store.shards import refuse_link
    from sgprep.train.benchmark import Options, evaluate_embeddings
    from sgprep.train.inputs import read_node_embeddings, read_patch_embeddings

    _check_temporal(temporal)
    cfg = load_config(dataset, config, parse_sets(sets), out=str(out) if out else None)
    if report:
        refuse_link(report)  # before the work, not after it
    options = Options(seed, temporal, map_images, partial, (str(patches), str(nodes)))
    result = evaluate_embeddings(cfg.out, dataset, read_patch_embeddings(patches), read_node_embeddings(nodes), options)
    _retrieval_table(result, f"room retrieval ({dataset})")
    if with_baselines:
        from sgprep.baselines.run import BaselineSettings, run

        baselines = run(cfg.out, dataset, s=BaselineSettings(seed=seed, temporal=temporal, partial=partial))
        for warning in baselines["warnings"]:
            say(warning, "warning:", "yellow")
        result = baselines | {"methods": {"model": result, **baselines["methods"]}}
        _methods_table(result, f"methods ({dataset})")
        _keep_methods(cfg.out, dataset, result)
    _write_report(result, report)


def _methods_table(report: dict, title: str) -> None:
    """The paper's Table 1 on the headline split (test), on stdout: one table per candidate count
    (each fits 100 columns), one row per method of ``report["methods"]``
    (:func:`sgprep.baselines.table.methods_table`); the other splits are in the JSON report. Its
    notes (what is sgprep's own, what is left out) follow on stdout: they are part of the table."""
    from sgprep.baselines.table import SIZES, methods_table

    empty = []
    for size in SIZES:
        header, rows, notes = methods_table(report, (size,))
        if all(cell == "—" for row in rows[:-1] for cell in row[1:3]):
            empty.append(size.removeprefix("N"))  # no method has a row at this N (too few scenes)
            continue
        table = Table(title=f"{title}, test split, N = {header[1].split()[0]}: R@1/R@3/R@5 in %")
        for col in header:
            table.add_column(col, no_wrap=True)
        for row in rows:
            table.add_row(*row)
        _print_table(table)
    if empty:
        _print_note(f"no rows at N = {', '.join(empty)}: the test split has fewer scenes")
    for note in notes:
        _print_note(f"note: {note}")


def _keep_methods(out: Path, dataset: str, result: dict) -> None:
    """Keep the methods report in OUT for `sgprep report` (:data:`sgprep.baselines.run.REPORT`)."""
    from sgprep.baselines.run import save_report

    console.print(f"methods table kept in {save_report(out, dataset, result)} (for `sgprep report`)")


def _write_report(result: dict, report: Path | None) -> None:
    """The JSON report at ``--report``, when given, its floats rounded (:data:`sgprep.train.benchmark.DECIMALS`)."""
    from sgprep.store.shards import write_text_atomic
    from sgprep.train.benchmark import report_json

    if report:
        write_text_atomic(report, report_json(result))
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
             partial: bool = typer.Option(False, help="score the held-out scans that have features when some lack "
                                          "them (warns with the coverage), as `sgprep evaluate --partial`"),
             report: Optional[Path] = typer.Option(None, help="also write the JSON report here"),
             sets: Optional[list[str]] = SetOpt, config: Optional[Path] = ConfigOpt) -> None:
    """The paper's Table 1 baselines from sgprep's frozen features, on evaluate's protocol
    (docs/baselines.md): image-db (AnyLoc-style VLAD image database) and object-retrieval
    (OpenMask3D-style nearest object per patch). Run `sgprep features` first."""
    from sgprep.baselines.run import BaselineSettings, run
    from sgprep.store.shards import refuse_link

    _check_temporal(temporal)
    cfg = load_config(dataset, config, parse_sets(sets), out=str(out) if out else None)
    settings = from_flags(BaselineSettings, k=k, exclude_window=exclude_window, vocabulary_split=vocabulary_split,
                          seed=seed, temporal=temporal, partial=partial)
    if report:
        refuse_link(report)  # before the work, not after it
    result = run(cfg.out, dataset, tuple(methods), settings)
    for warning in result["warnings"]:
        say(warning, "warning:", "yellow")
    _methods_table(result, f"baselines ({dataset})")
    _keep_methods(cfg.out, dataset, result)
    _write_report(result, report)

