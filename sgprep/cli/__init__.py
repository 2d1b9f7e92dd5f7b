"""The ``sgprep`` console entry point: one subcommand per pipeline stage, in one module per command
group (data, pictures, training); :mod:`sgprep.cli.common` holds what they share."""

from sgprep.cli import data, pictures, training  # noqa: F401  (each registers its commands on app)
from sgprep.cli.common import app

__all__ = ["app"]
