"""Crash safety and resume (docs/reliability.md): reruns keep complete scans, the manifest merges
per scan across runs and splits, stale shards are removed, other settings are refused, one run at a
time per ``--out``, and a ``kill -9`` at any moment followed by a rerun gives the same bytes as an
uninterrupted run.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import faults as F
from sgprep.config import load_config
from sgprep.products.project import run
from sgprep.sample import write_rscan


def _cfg(root, out, **kw):
    return load_config("3rscan", root=str(root), out=str(out), **kw)


def _bytes(out: Path) -> dict[str, bytes]:
    """Every shard and the manifest, by path (the lock file and exports aside)."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and (p.suffix == ".parquet" or p.name == "manifest.json")}


def _sgprep(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sgprep", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "COLUMNS": "300"})


def test_a_rerun_keeps_complete_scans_and_recomputes_changed_ones(rscan_copy, tmp_path):
    out = tmp_path / "out"
    first_manifest, first = run(_cfg(rscan_copy, out))
    before = _bytes(out)
    _, again = run(_cfg(rscan_copy, out))
    assert all(r.get("reused") for r in again) and not any(r.get("reused") for r in first)
    assert _bytes(out) == before
    touched = F.rscan_file(rscan_copy, "labels.instances.annotated.v2.ply", scan=2)
    os.utime(touched, ns=(time.time_ns(), time.time_ns()))
    _, third = run(_cfg(rscan_copy, out))
    assert [r["scan_id"] for r in third if not r.get("reused")] == [touched.parent.name]
    shards = {k: v for k, v in before.items() if k != "manifest.json"}
    assert {k: v for k, v in _bytes(out).items() if k != "manifest.json"} == shards  # same content, same bytes
    _, forced = run(_cfg(rscan_copy, out), force=True)
    assert not any(r.get("reused") for r in forced)
    assert {k: v for k, v in _bytes(out).items() if k != "manifest.json"} == shards


def test_the_manifest_merges_runs_and_splits(rscan_copy, tmp_path):
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out, split="train"))
    run(_cfg(rscan_copy, out, split="val"))
    scans = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["project"]["scans"]
    splits = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["splits"]
    assert set(scans) == set(splits["train"]) | set(splits["val"]) and splits["train"] and splits["val"]


def test_other_settings_are_refused_then_replaced_with_force(rscan_copy, tmp_path):
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out))
    refused = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, "--resolution", "480x270",
                      cwd=tmp_path)
    assert refused.returncode == 2 and "--force" in refused.stderr and "Traceback" not in refused.stderr
    done = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, "--resolution", "480x270",
                   "--force", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    manifest = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["project"]
    listed = {out / s["path"] for e in manifest["scans"].values() for s in e["shards"].values()}
    assert listed == set((out / "3rscan").rglob("*.parquet"))  # nothing of the old settings is left to read
    assert manifest["config"]["project"]["resolution"] == [480, 270]


def test_stale_shards_are_removed(rscan_copy, tmp_path):
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out))
    orphan = out / "3rscan" / "patches" / "part-left-by-a-crash.parquet"
    shutil.copy(next((out / "3rscan" / "patches").iterdir()), orphan)
    (out / "3rscan" / "frames" / ".part-x.parquet.tmp").write_bytes(b"half a shard")
    gone = F.rscan_ids(rscan_copy)[-1]
    F.edit_json(rscan_copy / "3RScan.json", lambda d: d[-1]["scans"].pop())  # the last rescan leaves the dataset
    notes = []
    _, results = run(_cfg(rscan_copy, out), on_note=notes.append)
    assert gone not in {r["scan_id"] for r in results} and notes and "stale" in notes[0]
    manifest = json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["project"]
    assert gone not in manifest["scans"]
    files = set((out / "3rscan").rglob("*"))
    assert not any(gone in p.name for p in files) and orphan not in files
    assert not any(p.name.endswith(".tmp") for p in files)


def test_a_corrupt_manifest_is_one_line_with_the_fix(rscan_copy, tmp_path):
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out))
    (out / "manifest.json").write_text('{"datasets": {"3rscan": ')
    result = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, cwd=tmp_path)
    assert result.returncode == 2 and "manifest.json" in result.stderr and "move it aside" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_second_run_on_the_same_out_is_refused(rscan_copy, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".sgprep.lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, cwd=tmp_path)
    assert result.returncode == 2 and "in use by another sgprep run" in result.stderr
    assert not (out / "manifest.json").exists()


# -- kill -9 --------------------------------------------------------------------------------
def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            out.update(children)
            todo += children
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] not in "ZX"
    except (OSError, IndexError):
        return False


@pytest.fixture(scope="module")
def six_scans(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kill") / "3rscan"
    write_rscan(root, rooms=3, rescans=1, frames=16, seed=11, detail=2.0)
    return root


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc to find the worker processes")
def test_kill_9_then_rerun_gives_the_uninterrupted_bytes(six_scans, tmp_path):
    out = tmp_path / "out"
    command = ["project", "--dataset", "3rscan", "--root", six_scans, "--out", out, "--jobs", "2"]
    start = time.monotonic()
    assert _sgprep(*command, cwd=tmp_path).returncode == 0
    duration = time.monotonic() - start
    reference = _bytes(out)
    shutil.rmtree(out)
    for share in (0.35, 0.6, 0.85):  # of an uninterrupted run: during start-up, early scans, late scans
        # a run quicker than the reference (the machine got quieter) is retried with an earlier kill
        for attempt in range(4):
            proc = subprocess.Popen([sys.executable, "-m", "sgprep", *map(str, command)], cwd=tmp_path,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            workers: set[int] = set()
            deadline = time.monotonic() + share * duration / 2 ** attempt
            while time.monotonic() < deadline and proc.poll() is None:
                workers |= _descendants(proc.pid)
                time.sleep(0.02)
            if proc.poll() is None:
                break
            shutil.rmtree(out, ignore_errors=True)
        else:
            pytest.fail(f"4 runs in a row finished before their kill at {share:.0%} of the reference run")
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        stop = time.monotonic() + 5
        while any(_alive(w) for w in workers) and time.monotonic() < stop:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "workers outlived their killed parent"
        rerun = _sgprep(*command, cwd=tmp_path)
        assert rerun.returncode == 0, rerun.stderr
        assert _bytes(out) == reference, f"killed at {share:.0%} of a run"
        shutil.rmtree(out)


# -- the output folder is sgprep's: nothing outside it is ever read, written or removed ------
def _plant_entry(out: Path, shard_path: str) -> None:
    """A manifest entry, for a scan the dataset does not have, whose shard path is ``shard_path``."""
    F.edit_json(out / "manifest.json", lambda d: d["datasets"]["3rscan"]["project"]["scans"].__setitem__(
        "not-a-scan", {"shards": {"patches": {"path": shard_path, "rows": 1, "bytes": 9, "sha256": "0" * 64}},
                       "report": {"error": None, "skipped": {}}, "inputs": None}))


@pytest.mark.parametrize("where", ["absolute", "parent"])
@pytest.mark.parametrize("flags", [(), ("--force",), ("--force", "--resolution", "480x270")])
def test_a_manifest_path_outside_out_is_a_corrupt_manifest_and_nothing_is_removed(rscan_copy, tmp_path, where, flags):
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out))
    victim = tmp_path / "VICTIM"
    victim.write_text("not sgprep's")
    _plant_entry(out, str(victim) if where == "absolute" else "../VICTIM")
    before = _bytes(out)
    result = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, *flags, cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "manifest.json" in result.stderr and "not-a-scan" in result.stderr and "outside" in result.stderr
    assert victim.read_text() == "not sgprep's" and _bytes(out) == before  # nothing removed, nothing rewritten


def test_a_symlinked_lock_is_refused_and_its_target_kept(rscan_copy, tmp_path):
    out, victim = tmp_path / "out", tmp_path / "VICTIM"
    out.mkdir()
    victim.write_text("not sgprep's")
    (out / ".sgprep.lock").symlink_to(victim)
    result = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, cwd=tmp_path)
    assert result.returncode == 2 and ".sgprep.lock" in result.stderr and "symbolic link" in result.stderr
    assert victim.read_text() == "not sgprep's" and not (out / "manifest.json").exists()


def test_symlinks_at_temporary_names_are_never_written_through(rscan_copy, tmp_path):
    out, victim = tmp_path / "out", tmp_path / "VICTIM"
    victim.write_text("not sgprep's")
    scan = F.rscan_ids(rscan_copy)[0]
    links = [out / "3rscan" / "patches" / f".part-{scan}.parquet.tmp", out / ".README.md.tmp",
             out / ".manifest.json.tmp", out / f".sgprep-write-test-{os.getpid()}"]
    for link in links:
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(victim)
    run(_cfg(rscan_copy, out))
    assert victim.read_text() == "not sgprep's"
    assert (out / "README.md").is_file() and not (out / "README.md").is_symlink()
    assert not links[0].is_symlink()  # a stale file in a table folder: removed, the link only


# -- one scan's damaged shard costs that scan only ----------------------------------------------
def test_a_damaged_shard_leaves_the_card_and_the_report_and_is_named(rscan_copy, tmp_path):
    from sgprep.graphs.build import run as build_graphs

    out = tmp_path / "out"
    run(_cfg(rscan_copy, out))
    build_graphs(_cfg(rscan_copy, out))
    scan = F.rscan_ids(rscan_copy)[1]
    nodes = out / "3rscan" / "nodes" / f"part-{scan}.parquet"
    F.truncated(nodes)
    result = _sgprep("project", "--dataset", "3rscan", "--root", rscan_copy, "--out", out, cwd=tmp_path)
    assert result.returncode == 0, result.stderr  # the card reads every table: it leaves this shard out
    assert "leaves out 1 damaged shard" in result.stderr and f"nodes/part-{scan}.parquet" in result.stderr
    card = (out / "README.md").read_text()
    assert f"nodes/part-{scan}.parquet" not in card and f"patches/part-{scan}.parquet" in card
    report = _sgprep("report", out, cwd=tmp_path)
    assert report.returncode == 1 and "Traceback" not in report.stderr
    assert f"{scan}: its 'nodes' shard 3rscan/nodes/part-{scan}.parquet has" in report.stderr
    index = (out / "report" / "index.html").read_text()
    row = next(r for r in index.split("<tr") if f">{scan}<" in r)  # the index table's row of that scan
    assert "left out, its " in row and f"nodes/part-{scan}.parquet" in row and f"3rscan/{F.rscan_ids(rscan_copy)[0]}/index.html" in index


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc to count the worker processes")
def test_jobs_are_capped_at_the_scans_and_warned_above_the_cpus(rscan_copy, tmp_path):
    """--jobs 40 for 6 scans starts at most 6 workers (and loky's resource tracker), and says that
    more processes than CPUs gain nothing."""
    proc = subprocess.Popen([sys.executable, "-m", "sgprep", "project", "--dataset", "3rscan", "--root", str(rscan_copy),
                             "--out", str(tmp_path / "out"), "--jobs", "40"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "300"})
    workers: set[int] = set()
    while proc.poll() is None:
        for pid in _descendants(proc.pid) - workers:
            try:
                if b"LokyProcess" in Path(f"/proc/{pid}/cmdline").read_bytes():
                    workers.add(pid)
            except OSError:
                continue
        time.sleep(0.02)
    stderr = proc.stderr.read()
    assert proc.returncode == 0, stderr
    assert 1 <= len(workers) <= 6, f"{len(workers)} worker processes for 6 scans"
    assert f"--jobs 40 is more than the {os.cpu_count()} CPUs of this machine" in stderr


CTRL_C_RUNS = {"local --jobs 2": ("project", "--jobs", "2"), "dask": ("project", "--executor", "dask", "--jobs", "2"),
               "graphs": ("graphs",)}


@pytest.mark.parametrize("run", list(CTRL_C_RUNS), ids=list(CTRL_C_RUNS))
def test_ctrl_c_is_one_line_exit_130_the_lock_released_and_the_rerun_converges(run, six_scans, tmp_path):
    """A terminal's Ctrl-C (SIGINT to the whole process group, workers included) once a scan is
    recorded: one line, exit 130 (or death by SIGINT, which a shell shows as 130), no traceback
    from any process, the lock free, no Dask scratch left; the rerun gives the uninterrupted bytes."""
    if run == "dask":
        pytest.importorskip("dask.distributed")
    stage, *flags = CTRL_C_RUNS[run]
    out = tmp_path / "out"
    command = [stage, "--dataset", "3rscan", "--root", six_scans, "--out", out, *flags]
    if stage == "graphs":
        assert _sgprep("project", "--dataset", "3rscan", "--root", six_scans, "--out", out, cwd=tmp_path).returncode == 0
    assert _sgprep(*command, cwd=tmp_path).returncode == 0
    reference = _bytes(out)
    scratch = set(Path(tempfile.gettempdir()).glob("sgprep-dask-*"))
    proc = subprocess.Popen([sys.executable, "-m", "sgprep", *map(str, command), "--force"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "COLUMNS": "300"})
    manifest = out / "manifest.json"
    before = manifest.stat().st_mtime_ns if manifest.exists() else 0
    while proc.poll() is None and (not manifest.exists() or manifest.stat().st_mtime_ns == before):
        time.sleep(0.01)  # until the first scan of this run is recorded
    if proc.poll() is not None:
        pytest.skip("the run finished before it could be interrupted")
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode in (130, -signal.SIGINT), stderr
    assert "Traceback" not in stdout + stderr and "Error" not in stderr, stderr
    assert [line for line in stderr.splitlines() if line.strip()][-1].startswith("stopped: interrupted (Ctrl-C)")
    with open(out / ".sgprep.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if still held
    assert set(Path(tempfile.gettempdir()).glob("sgprep-dask-*")) == scratch
    rerun = _sgprep(*command, cwd=tmp_path)
    assert rerun.returncode == 0, rerun.stderr
    assert _bytes(out) == reference


def _edit_keeping_size_and_mtime(path: Path) -> None:
    stat, data = path.stat(), bytearray(path.read_bytes())
    data[-2] = ord("x") if data[-2] != ord("x") else ord("y")
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert (path.stat().st_size, path.stat().st_mtime_ns) == (stat.st_size, stat.st_mtime_ns)


@pytest.mark.parametrize("verify", [False, True], ids=["sizes-and-mtimes", "verify-inputs"])
def test_verify_inputs_sees_an_edit_that_keeps_size_and_mtime(verify, rscan_copy, tmp_path):
    """Without --verify-inputs an in-place edit that restores size and mtime goes unnoticed (the
    documented limit: the control); with it, exactly the edited scan is recomputed."""
    out = tmp_path / "out"
    run(_cfg(rscan_copy, out, verify_inputs=verify))
    edited = F.rscan_file(rscan_copy, "mesh.refined.mtl", scan=2)
    _edit_keeping_size_and_mtime(edited)
    _, again = run(_cfg(rscan_copy, out, verify_inputs=verify))
    assert [r["scan_id"] for r in again if not r.get("reused")] == ([edited.parent.name] if verify else [])
