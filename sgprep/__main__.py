"""The console entry point, ``sgprep`` and ``python -m sgprep``: a Ctrl-C is handled from the first
moment, before the CLI's imports (typer, pydantic, numpy …), which take up to a second or more on a
cold cache; once a command runs, the CLI's own handler takes over (docs/reliability.md)."""

import os
import signal
import sys


def _stopped(*_) -> None:
    sys.stderr.write("stopped: interrupted (Ctrl-C) while sgprep was starting: nothing was done\n")
    os._exit(130)  # nothing is open or written yet, so nothing needs unwinding


def main() -> None:
    signal.signal(signal.SIGINT, _stopped)
    from sgprep.cli import app

    app(prog_name="sgprep")


if __name__ == "__main__":
    main()
