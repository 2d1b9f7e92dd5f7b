"""The picture commands: viz (one picture or a .glb) and report (the static HTML report)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from sgprep.cli.common import (ConfigOpt, DatasetOpt, OutOpt, SetOpt, run_config,
                               data_errors, progress_bar, app, console, say)
from sgprep.errors import DataError


VIZ_KINDS = ("frame", "object", "graph", "changes", "pose-qa", "stats", "glb")


@app.command()
@data_errors
def viz(kind: str = typer.Argument(..., help=", ".join(VIZ_KINDS)),
        dataset: str = DatasetOpt, scan: Optional[str] = typer.Option(None, help="scan id (all kinds but stats)"),
        frame: int = typer.Option(0, help="frame index (frame)"),
        object_id: Optional[int] = typer.Option(None, "--object",
                                                help="instance id (object; default: the most seen non-structural)"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="dataset root (default: the one `project` "
                                            "wrote OUT from, as its manifest says; another is refused)"),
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
    cfg = run_config(dataset, config, sets, out=str(out) if out else None, root=str(root) if root else None)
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
@data_errors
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
        with progress_bar() as bar:
            task = bar.add_task("report", total=None)
            index = write_report(out, on_progress=progress, damaged=damaged,
                                 on_note=lambda note: say(note, "warning:", "yellow"))
    console.print(f"wrote {index}", highlight=False, soft_wrap=True)
    for (dataset, scan_id), why in sorted(damaged.items()):
        say(f"{dataset} scan {scan_id}: {why}; rerun its stage", "left out", "yellow")
    raise typer.Exit(1 if damaged else 0)

