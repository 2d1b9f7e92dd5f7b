"""``python -m sgprep``: the same console entry point as ``sgprep``."""

from sgprep.cli import app

app()
