"""What every command shares: the console and its one-line messages, options that override config
fields, the run's config with the bundled sample found from any directory, the boundary that turns a
fault into one line and an exit code, and the progress of a stage run."""

from __future__ import annotations

import os
import signal
import sys
from functools import lru_cache, wraps
from pathlib import Path
from typing import get_args

import typer
from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)
from rich.text import Text

from sgprep import __version__
from sgprep.config import DATASETS, Config, load_config, parse_sets
from sgprep.errors import DataError, environment_fault, missing_extra


app = typer.Typer(help="Ground truth for cross-modal localization on 3D scene graphs (3RScan + 3DSSG, ScanNet).",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
# no markup: a message is printed as it is (install hints keep their [extra], ids their brackets);
# soft wrap: a line longer than the terminal is never broken, so a path stays one piece to copy
console = Console(stderr=True, markup=False, highlight=False, soft_wrap=True)
#: results (tables a script reads, `| tee` keeps) go to stdout; progress, notes and warnings to stderr
results = Console(markup=False, highlight=False, soft_wrap=True)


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


def cfg_opt(key: str, *names: str, help: str):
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
RootOpt = cfg_opt("root", "--root", "-r", help="dataset root")
OutOpt = cfg_opt("out", "--out", "-o", help="output root")
SplitOpt = cfg_opt("split", "--split", help="which split's scans")
SchemeOpt = cfg_opt("split_scheme", "--split-scheme", help="resplit, official, or a folder of split files")
JobsOpt = cfg_opt("jobs", "--jobs", "-j", help="scans in parallel (dask/ray without --address: local workers)")
ExecutorOpt = cfg_opt("executor", "--executor", help="who runs the scans (docs/cluster.md)")
AddressOpt = cfg_opt("address", "--address", help="cluster to join: tcp://host:8786 (dask), ray://host:10001 or "
                      "auto (ray); null starts a local one")
VerifyOpt = cfg_opt("verify_inputs", "--verify-inputs/--no-verify-inputs",
                     help="keep a scan only if its inputs' content is unchanged (hashes every input once)")
ForceOpt = typer.Option(False, "--force", help="recompute every scan, and replace outputs of other settings")
SetOpt = typer.Option(None, "--set", help="set any config field, repeatable: --set project.top_k=5 "
                      "(`sgprep config` lists them)")


def run_config(dataset: str, config: Path | None, sets, stage: str | None = None, force: bool = False,
               from_out: bool = True, **overrides) -> Config:
    """The run's config (:func:`sgprep.config.load_config`) laid over what OUT's manifest records
    (``from_out``, docs/architecture.md): the root and the settings its outputs were made with come
    from there (:func:`sgprep.store.stage.recorded_settings`), and a value that contradicts them is
    refused before anything is read (:func:`sgprep.store.stage.check_settings`; ``stage``: the first
    stage the command runs, whose own settings change with ``force``; None: the command only reads
    OUT). The default root is found wherever the command runs: when OUT records none and the root
    is the bundled sample's relative ``sample_data/<dataset>`` and the working directory has none,
    the checkout's own (an editable install), else a copy generated once into the user cache from
    the same sample settings."""
    sets = parse_sets(sets)
    cfg = load_config(dataset, config, sets, **overrides)
    if from_out:
        from sgprep.store.stage import check_settings, recorded_settings

        recorded = recorded_settings(cfg.out, dataset, cfg.graphs.source)
        if recorded:
            cfg = load_config(dataset, config, sets, recorded=recorded, **overrides)
            check_settings(cfg, stage, force)
    if cfg.root != Path(_bundled()[dataset]["root"]) or cfg.root.is_dir():
        return cfg
    import sgprep
    from sgprep.sample import write_sample
    from sgprep.sample.cache import cached, cached_path, ready

    beside = Path(sgprep.__file__).resolve().parents[1] / cfg.root
    if beside.is_dir():
        return cfg.model_copy(update={"root": beside})
    name = cfg.root.name  # not the dataset: scannetpp and scannetpp-dslr read one release's sample
    path = cached_path(name, cfg.sample, "sample")
    if not ready(path):
        console.print(f"{cfg.root} is not here: generating the bundled sample into {path} (first use only)")
        cached(name, lambda folder: write_sample(dataset, folder, cfg.sample), cfg.sample, "sample")
    return cfg.model_copy(update={"root": path})


def out_records(out: Path | None, dataset: str) -> bool:
    """Whether ``out`` (None: not given) records a run of ``dataset``: the root then comes from there."""
    from sgprep.store.stage import recorded_settings

    return out is not None and "root" in recorded_settings(out, dataset)


INTERRUPTED = "interrupted (Ctrl-C): the scans finished so far are kept, and a rerun of the command goes on from them"


def data_errors(fn):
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


def progress_bar() -> Progress:
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("eta"), TimeRemainingColumn(),
                    console=console, transient=not sys.stderr.isatty())


def frame_counts(cfg: Config, scan_ids: list[str]) -> dict[str, int]:
    """Frames ``project`` will label per scan, known up front from each scan's frame listing (the
    ``sequence.zip`` index, the ``.sens`` header); 0 for a scan that cannot be read (it then fails
    in the run, with its reason). Reading a scan, this runs inside the scan's own error handling."""
    from sgprep.datasets import open_dataset
    from sgprep.store.runner import scan_errors

    dataset, step, out = open_dataset(cfg.dataset, cfg.root), cfg.project.frame_step, {}
    for scan_id in scan_ids:
        out[scan_id] = 0
        with scan_errors(scan_id, {"error": None}, cfg.out):
            out[scan_id] = sum(1 for i in dataset.scan(scan_id).frame_indices() if i % step == 0)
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


#: seconds between two plain progress lines off a terminal (a SLURM log gets a heartbeat)
LINE_EVERY_S = 30.0


class ProgressLine:
    """Off a terminal, where bars cannot draw: one plain line at most every :data:`LINE_EVERY_S`
    seconds and at each scan's end, the same for every stage: ``label: done/total scans, done/total
    frames (F frames/s), C crops (R crops/s), ETA h:mm:ss`` (ETA from frames when they are counted)."""

    def __init__(self, label: str, scans: int, frames: int | None):
        import time

        self.clock, self.label, self.start = time.monotonic, label, time.monotonic()
        self.last, self.totals = self.start, {"scans": scans, "frames": frames}
        self.done = {"scans": 0, "frames": 0, "crops": 0}

    def add(self, unit: str, n: int = 1, force: bool = False) -> None:
        self.done[unit] += n
        if force or self.clock() - self.last >= LINE_EVERY_S:
            self.last = self.clock()
            say(self.line())

    def line(self) -> str:
        elapsed = max(self.clock() - self.start, 1e-9)
        parts = [f"{self.done['scans']}/{self.totals['scans']} scans"]
        if self.totals["frames"] is not None:
            parts.append(f"{self.done['frames']}/{self.totals['frames']} frames ({self.done['frames'] / elapsed:.2f} "
                         "frames/s)")
        if self.done["crops"]:
            parts.append(f"{self.done['crops']} crops ({self.done['crops'] / elapsed:.1f} crops/s)")
        unit = "frames" if self.totals["frames"] else "scans"
        done, total = self.done[unit], self.totals[unit] or 0
        eta = "-:--:--" if not done else _clock(elapsed * (total - done) / done)
        return f"{self.label}: {', '.join(parts)}, ETA {eta}"


def _clock(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def run_with_progress(label: str, run, frames: bool = False, crops: bool = False, **kwargs) -> tuple:
    """Run a stage with progress bars over scans (and frames, crops) with totals, rate and ETA, and
    off a terminal a :class:`ProgressLine`; print its notes, the scans that failed, and off a
    terminal one summary line."""
    import time

    from sgprep.datasets import select_scans

    failed, start = [], time.perf_counter()
    kwargs["on_note"] = lambda note: say(note, "note:", "yellow")  # at once: a note may say why the run waits
    scan_ids = select_scans(kwargs["cfg"])[1]
    planned = frame_counts(kwargs["cfg"], scan_ids) if frames else {}
    count = {"seen": 0, "done": 0}  # frames reported one by one (serial), frames of finished scans
    plain = None if sys.stderr.isatty() else ProgressLine(label, len(scan_ids), sum(planned.values()) if frames else None)
    with progress_bar() as bar:
        scans = bar.add_task(label, total=len(scan_ids))
        frame_task = bar.add_task("frames", total=sum(planned.values())) if frames else None
        crop_task = bar.add_task("crops", total=None) if crops else None

        def frames_progress():
            bar.update(frame_task, completed=max(count["seen"], count["done"]))
            if plain:
                plain.add("frames", max(count["seen"], count["done"]) - plain.done["frames"])

        def scan_done(result):
            bar.advance(scans)
            if result["report"]["error"]:
                failed.append(result)
            if frames:  # workers elsewhere report a scan's frames when it finishes
                count["done"] += planned.get(result["scan_id"], 0)
                frames_progress()
            if plain:
                plain.add("scans", force=True)

        if frames:
            kwargs["on_frame"] = lambda: (count.__setitem__("seen", count["seen"] + 1), frames_progress())
        if crops:
            kwargs["on_crops"] = lambda n: (bar.advance(crop_task, n), plain and plain.add("crops", n))
        # frames reported one by one; features' first frame waits for its model, not for numba
        notice = _compile_notice(count) if frames and not crops and kwargs["cfg"].jobs == 1 else None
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

