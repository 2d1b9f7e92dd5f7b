"""sgprep: ground truth for cross-modal localization on 3D scene graphs (3RScan + 3DSSG, ScanNet)."""

import os
import sys
from pathlib import Path


def __getattr__(name: str) -> str:
    """``sgprep.__version__``, read from the install's metadata when first asked for: importlib.metadata
    costs more than the rest of this module, and the entry point must get to its Ctrl-C handler fast."""
    if name != "__version__":
        raise AttributeError(f"module 'sgprep' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sgprep")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "0.0.0+unknown"


def cache_root() -> Path:
    """Where sgprep keeps what it makes once per machine (numba's compiled code, generated sample sets):
    ``$SGPREP_CACHE``, else ``$XDG_CACHE_HOME/sgprep``, else ``~/.cache/sgprep``."""
    if os.environ.get("SGPREP_CACHE"):
        return Path(os.environ["SGPREP_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "sgprep"


def _jit_cache_outside_the_package() -> None:
    """numba caches compiled code next to the source by default: inside an installed package, where
    ``pip uninstall`` leaves it behind and the leftover folder shadows the next install. Send it to
    ``cache_root()/numba`` unless ``NUMBA_CACHE_DIR`` is set. This runs before any sgprep module
    imports numba, in every process: workers import sgprep to unpickle their task, and child
    processes inherit the variable. numba reads it on import, so one imported earlier rereads it."""
    if not os.environ.get("NUMBA_CACHE_DIR"):
        os.environ["NUMBA_CACHE_DIR"] = str(cache_root() / "numba")
    if "numba.core.config" in sys.modules:
        sys.modules["numba.core.config"].reload_config()


_jit_cache_outside_the_package()

from sgprep.errors import DataError  # noqa: E402

__all__ = ["DataError", "__version__", "cache_root"]
