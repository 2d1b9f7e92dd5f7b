"""Run the real ``sgprep`` CLI in a fresh process per command without paying its start-up each time.

A corpus case runs two or three commands, and each ``python -m sgprep`` spends most of its second
importing (numpy, pyarrow, pandas, numba, scipy, cv2, pydantic …), not working. The server below
imports all of that once, in a process that has started no thread, then forks one child per
command: the child is a new process (its own pid, cwd, file descriptors, signal handlers, exit
code), runs the same entry point as ``python -m sgprep`` (:func:`sgprep.__main__.main`), and
starts from a clean copy of the parent's memory, so no command sees another's state.

Protocol: one JSON request per line on the server's stdin ``{"args", "cwd", "stdout", "stderr",
"timeout"}``; one line back, the child's exit code (negative: killed by that signal, as
``subprocess`` reports it). A child still running after ``timeout`` seconds gets SIGALRM's
default action.
"""

from __future__ import annotations

import atexit
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

# The modules the corpus's commands reach, imported once in the server. The torch-based stages (train,
# features, baselines) are left out: torch starts its thread pools on import, and a forked copy of a
# running pool is unsafe. (numpy's BLAS, pyarrow's jemalloc and OpenCV each start a thread on import
# too; all three re-initialise in a forked child, as every fork-based DataLoader relies on.)
WARM = ["sgprep.cli", "sgprep.datasets.check", "sgprep.products.project", "sgprep.graphs.build",
        "sgprep.store.layout", "sgprep.sample", "sgprep.train.benchmark", "sgprep.viz.report"]


def _serve() -> None:
    import importlib

    from sgprep.__main__ import main

    for name in WARM:
        try:
            importlib.import_module(name)
        except ImportError:  # an extra that is not installed: the command that needs it says so
            pass
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(main, request)
        _, status = os.waitpid(pid, 0)
        print(os.waitstatus_to_exitcode(status), flush=True)


def _child(main, request: dict) -> None:
    import signal

    code = 1
    try:
        signal.alarm(request["timeout"])
        for fd, name in ((0, os.devnull), (1, request["stdout"]), (2, request["stderr"])):  # first: a failure shows
            os.dup2(os.open(name, os.O_RDWR if fd == 0 else os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), fd)
        os.chdir(request["cwd"])
        sys.argv = ["sgprep", *request["args"]]
        main()
        code = 0
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 0 if exit_.code is None else 1
    except BaseException:  # noqa: BLE001 - shown as the interpreter would, for the test to see
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


class ForkServer:
    """The server process, started on first use with ``env``; :meth:`run` is ``subprocess.run`` for
    ``python -m sgprep ARGS`` with ``capture_output=True, text=True``."""

    def __init__(self, env: dict):
        self.env, self.proc = env, None

    def run(self, args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
        if self.proc is None:
            self.proc = subprocess.Popen([sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         env=self.env, text=True)
            atexit.register(self.proc.kill)
        with tempfile.TemporaryDirectory() as folder:
            out, err = Path(folder, "stdout"), Path(folder, "stderr")
            request = dict(args=args, cwd=str(cwd), stdout=str(out), stderr=str(err), timeout=timeout)
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()
            answer = self.proc.stdout.readline()
            if not answer:
                raise RuntimeError(f"the fork server died (exit {self.proc.wait()})")
            return subprocess.CompletedProcess(["sgprep", *args], int(answer), out.read_text(), err.read_text())


if __name__ == "__main__":
    _serve()
