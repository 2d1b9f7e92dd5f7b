"""sgprep: ground truth for cross-modal localization on 3D scene graphs (3RScan + 3DSSG, ScanNet)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sgprep")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

from sgprep.errors import DataError  # noqa: E402

__all__ = ["DataError", "__version__"]
