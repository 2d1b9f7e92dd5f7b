"""What the CLI prints when the user, not sgprep, must act (docs/reliability.md): every message is
printed verbatim on one unbroken line (no rich markup eats an install hint's ``[extra]``, no path is
wrapped), a missing optional package names its extra (exit 2, not "a bug"), and the faults of the
machine (a full or read-only disk, a forbidden folder, a closed pipe) are run-level: one line
naming the path, exit 2.

Optional packages are made missing the way a venv without them is: ``sys.modules[name] = None``
makes ``import name`` raise ModuleNotFoundError. Disk faults are real: a 64 KiB tmpfs, a tmpfs
remounted read-only, a folder the run may not write into (the run drops the capability that lets
root ignore permissions).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

SCAN = "7e53eff4-e11b-cef6-ac08-cece24aa73a6"  # a scan of the bundled sample
ENTRY = "import sys; sys.modules.update(dict.fromkeys(sys.argv.pop(1).split(','), None)); " \
        "sys.argv[0] = 'sgprep'; from sgprep.cli import app; app()"


def _sgprep(*args, blocked: str = "-", cwd: Path, prefix: tuple = (), **kw) -> subprocess.CompletedProcess:
    """The real CLI in a subprocess on a narrow terminal, with the modules ``blocked`` not importable."""
    env = {**os.environ, "COLUMNS": "40", "NO_COLOR": "1"}
    return subprocess.run([*prefix, sys.executable, "-c", ENTRY, blocked, *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300, **kw)


def _one_line(result: subprocess.CompletedProcess, text: str) -> None:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert "Traceback" not in result.stderr and "bug in sgprep" not in result.stderr, result.stderr
    assert lines and lines[-1] == text, result.stderr


HINTS = [
    ("torch", ("train-minimal", "--epochs", "1"),
     "error: torch: is not installed. pip install torch --index-url https://download.pytorch.org/whl/cpu (CPU "
     "only), then pip install 'sgprep[train]'"),
    ("dask", ("project", "-d", "3rscan", "--executor", "dask"),
     "error: --executor dask: needs dask.distributed. pip install 'sgprep[dask]'"),
    ("ray", ("project", "-d", "3rscan", "--executor", "ray"),
     "error: --executor ray: needs ray. pip install 'sgprep[ray]'"),
    ("matplotlib", ("viz", "stats", "-d", "3rscan"), "error: matplotlib: is not installed. pip install 'sgprep[viz]'"),
    ("trimesh", ("viz", "glb", "-d", "3rscan", "--scan", SCAN),
     "error: trimesh: is not installed. pip install 'sgprep[viz]'"),
]


@pytest.mark.parametrize("blocked, args, text", HINTS, ids=[h[0] for h in HINTS])
def test_a_missing_optional_package_is_one_line_naming_its_extra(blocked, args, text, tmp_path):
    result = _sgprep(*args, "--out", tmp_path / "out", "--to" if "viz" in args else "--force",
                     *((tmp_path / "viz",) if "viz" in args else ()), blocked=blocked, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    _one_line(result, text)


def test_a_missing_package_that_is_no_extra_is_still_a_bug(tmp_path):
    """Control: the mapping covers the optional packages only; a core module missing is sgprep's fault."""
    result = _sgprep("viz", "stats", "-d", "3rscan", "--out", tmp_path, blocked="pyarrow.dataset", cwd=tmp_path)
    assert result.returncode == 3 and "bug in sgprep" in result.stderr, result.stderr


def test_brackets_and_long_paths_are_printed_verbatim_on_one_line(tmp_path):
    deep = tmp_path / ("a-long-folder-name-" * 4) / "[train]" / "out"
    deep.parent.mkdir(parents=True)
    deep.write_text("a file, not a folder")
    result = _sgprep("project", "-d", "3rscan", "--out", deep, cwd=tmp_path)
    assert result.returncode == 2
    _one_line(result, f"error: {deep}: is a file, not a folder. pass --out a folder (it is created if missing)")
    result = _sgprep("project", "-d", "3rscan", "--set", "a[b]", cwd=tmp_path)
    _one_line(result, "error: --set a[b]: is not KEY=VALUE. e.g. --set project.top_k=5")


# -- faults of the machine ------------------------------------------------------------------
@pytest.fixture
def tmpfs():
    """Mount a fresh tmpfs (root only): yields a function ``mount(size, *options) -> folder``."""
    mounted = []

    def mount(size: str, *options: str) -> Path:
        folder = Path("/tmp") / f"sgprep-test-{uuid.uuid4().hex[:8]}"
        folder.mkdir()
        opts = ",".join((f"size={size}", *options))
        if subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", folder], capture_output=True).returncode:
            folder.rmdir()
            pytest.skip("cannot mount a tmpfs here (needs root): the disk faults are untested on this machine")
        mounted.append(folder)
        return folder

    yield mount
    for folder in mounted:
        subprocess.run(["umount", folder], check=True)
        folder.rmdir()


def test_a_full_disk_is_one_line_naming_out(tmpfs, rscan_copy, tmp_path):
    out = tmpfs("64k") / "out"
    result = _sgprep("project", "-d", "3rscan", "--root", rscan_copy, "--out", out, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    _one_line(result, f"error: {out}: no space left on device (ENOSPC). free space on that disk, or pass --out "
                      "another one")


def test_a_read_only_disk_is_one_line_naming_the_path(tmpfs, tmp_path):
    folder = tmpfs("1m", "ro")
    result = _sgprep("sample", "-d", "3rscan", "--out", folder / "data", cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    _one_line(result, f"error: {folder / 'data'}: read-only file system (EROFS). pass --out a folder on a writable "
                      "file system")


def test_permission_denied_is_one_line_naming_the_path(tmp_path):
    if not shutil.which("setpriv"):
        pytest.skip("setpriv (util-linux) is needed to run without the capability that ignores permissions")
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    drop = ("setpriv", "--bounding-set=-dac_override,-dac_read_search", "--inh-caps=-dac_override,-dac_read_search",
            "--")
    result = _sgprep("sample", "-d", "3rscan", "--out", locked / "data", prefix=drop if os.getuid() == 0 else (),
                     cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    _one_line(result, f"error: {locked / 'data'}: permission denied (EACCES). give your user access to it, or pass "
                      "another path")


def test_a_closed_pipe_is_one_line_and_no_traceback(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", ENTRY, "-", "config", "-d", "3rscan"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # the reader is gone before sgprep writes: `sgprep config | true`
    stderr = proc.stderr.read()
    assert proc.wait(timeout=120) == 2, stderr
    _one_line(subprocess.CompletedProcess([], 2, "", stderr), "error: <stdout>: broken pipe (EPIPE). the program "
              "reading sgprep's output closed it early")


def test_a_rerun_says_what_it_did_apart_from_what_out_holds(tmp_path):
    """A rerun that keeps every scan computed 0 frames, and OUT still holds all of them: two lines
    that say so, not "0 frames" beside "72 frames projected" as if they counted the same thing."""
    out = tmp_path / "out"
    first = _sgprep("project", "-d", "3rscan", "--out", out, cwd=tmp_path)
    again = _sgprep("project", "-d", "3rscan", "--out", out, cwd=tmp_path)
    assert first.returncode == again.returncode == 0, again.stderr
    assert "projecting 3rscan, this run: 6 scans computed (0 failed), 72 frames in" in first.stderr
    assert "projecting 3rscan, this run: 0 scans computed (0 failed), 0 frames in" in again.stderr
    assert "; 6 complete already and kept (--force recomputes them)" in again.stderr
    held = f"now in {out / '3rscan'}: 6 scans, 72 frames projected, 0 frames skipped, 0 scans failed"
    assert held in first.stderr and held in again.stderr


# A Ctrl-C at a chosen moment of start-up: the interpreter sends itself SIGINT when the entry point
# first imports ``module``, then runs sgprep as the console script or ``python -m sgprep`` does.
CTRL_C_AT_IMPORT = """
import importlib.abc, os, runpy, signal, sys
class CtrlC(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == {module!r}:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, CtrlC())
sys.argv = ["sgprep", "check", "--dataset", "3rscan"]
{entry}
"""
ENTRIES = {
    "console script": "from importlib.metadata import entry_points\n"
                      "sys.exit(entry_points(group='console_scripts', name='sgprep')[0].load()())",
    "python -m sgprep": "runpy.run_module('sgprep', run_name='__main__', alter_sys=True)",
}


@pytest.mark.parametrize("entry", sorted(ENTRIES))
@pytest.mark.parametrize("module", ["typer", "rich.console", "pydantic", "sgprep.config"])
def test_ctrl_c_while_starting_is_one_line_and_exit_130(entry, module, tmp_path):
    """Ctrl-C while the command's imports load (a slow disk, a cold cache: up to a second or more)
    is one line and exit 130, as it is once the command runs."""
    code = CTRL_C_AT_IMPORT.format(module=module, entry=ENTRIES[entry])
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120, env={**os.environ, "NO_COLOR": "1"})
    assert result.returncode == 130, result.stderr
    _one_line(result, "stopped: interrupted (Ctrl-C) while sgprep was starting: nothing was done")


def test_the_ctrl_c_probe_interrupts_a_bare_import(tmp_path):
    """Control: the same SIGINT without sgprep's entry point is Python's KeyboardInterrupt traceback,
    so the probe above really interrupts start-up."""
    code = CTRL_C_AT_IMPORT.format(module="rich.console", entry="from sgprep.cli import app\napp()")
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode != 0 and "KeyboardInterrupt" in result.stderr, result.stderr


@pytest.mark.parametrize("code", ["EMFILE", "ENFILE", "ENOMEM"])
def test_a_machine_limit_met_on_an_input_file_ends_the_run(code, tmp_path):
    """Too many open files, a full file table, no memory: met while one scan reads its input, yet the
    machine's fault, which every later scan would meet alike: run-level (the CLI's one line, exit 2),
    not that scan's input error. Control: permission denied on the same file is the scan's error."""
    import errno

    from sgprep.errors import OutputError
    from sgprep.store.runner import scan_errors

    source = tmp_path / "root" / "scan" / "mesh.ply"
    number = getattr(errno, code)
    with pytest.raises(OutputError) as raised:
        with scan_errors("scan", {}, tmp_path / "out"):
            raise OSError(number, os.strerror(number), str(source))
    assert str(raised.value).startswith(f"{source}: {os.strerror(number).lower()} ({code}).")
    report = {}
    with scan_errors("scan", report, tmp_path / "out"):
        raise OSError(errno.EACCES, os.strerror(errno.EACCES), str(source))
    assert report["error"].startswith(f"{source}: cannot be read (Permission denied)"), report
