"""The installed package stays as pip wrote it: running sgprep writes nothing inside it.

Issue 19: numba wrote its JIT cache (``*.nbi``, ``*.nbc``) into ``site-packages/sgprep/*/__pycache__``;
``pip uninstall`` left those files behind, and the leftover folder became a namespace package that
shadowed a later editable install. Here the package is copied where an installed one would be (a
writable folder outside the repository) and run from there in a fresh interpreter.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sgprep"
#: Compiles and runs one small jitted function of sgprep (farthest point sampling: quick to compile).
RUN_JIT = ("import numpy as np; from sgprep.graphs.sampling import farthest_points; "
           "assert list(farthest_points(np.eye(3), 2, 0)) == [0, 1]")


def jit_files(folder: Path) -> list[Path]:
    """numba's cache files (index and data) anywhere under ``folder``."""
    return sorted(p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc"))


def run_python(code: str, site: Path, env: dict[str, str]) -> None:
    """``python -c code`` with only ``site`` on the path and numba's and sgprep's variables from ``env``."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "SGPREP_", "PYTHON"))}
    res = subprocess.run([sys.executable, "-c", code], cwd=site, capture_output=True, text=True,
                         env={**base, "PYTHONPATH": str(site), **env}, timeout=300)
    assert res.returncode == 0, res.stderr


@pytest.fixture
def installed(tmp_path) -> Path:
    """A copy of the package in a writable folder, as ``pip install .`` lays it out in site-packages."""
    site = tmp_path / "site-packages"
    shutil.copytree(PACKAGE, site / "sgprep", ignore=shutil.ignore_patterns("__pycache__"))
    return site


def test_the_jit_cache_goes_to_the_user_cache_not_into_the_package(installed, tmp_path):
    run_python(RUN_JIT, installed, {"SGPREP_CACHE": str(tmp_path / "cache")})
    assert jit_files(installed) == []
    assert jit_files(tmp_path / "cache" / "numba")  # it is cached: the next run does not recompile


def test_numba_cache_dir_is_honoured(installed, tmp_path):
    run_python(RUN_JIT, installed, {"SGPREP_CACHE": str(tmp_path / "cache"), "NUMBA_CACHE_DIR": str(tmp_path / "nc")})
    assert jit_files(installed) == [] and not (tmp_path / "cache").exists()
    assert jit_files(tmp_path / "nc")


def test_numba_imported_before_sgprep_still_caches_outside_the_package(installed, tmp_path):
    """A worker (loky, Dask, Ray) or a user script may import numba first; sgprep's functions still
    cache in the user cache."""
    run_python("import numba; " + RUN_JIT, installed, {"SGPREP_CACHE": str(tmp_path / "cache")})
    assert jit_files(installed) == []
    assert jit_files(tmp_path / "cache" / "numba")


def test_worker_processes_cache_outside_the_package(installed, tmp_path):
    """``--jobs N`` runs scans in loky worker processes: they compile there, and cache in the user cache."""
    code = ("import numpy as np; from joblib import Parallel, delayed; "
            "from sgprep.graphs.sampling import farthest_points; "
            "out = Parallel(n_jobs=2, backend='loky')(delayed(farthest_points)(np.eye(3), 2, 0) for _ in range(2)); "
            "assert [list(o) for o in out] == [[0, 1], [0, 1]]")
    run_python(code, installed, {"SGPREP_CACHE": str(tmp_path / "cache")})
    assert jit_files(installed) == []
    assert jit_files(tmp_path / "cache" / "numba")


def test_control_a_jitted_module_of_its_own_caches_in_its_folder(tmp_path):
    """The check can fail: numba's default puts a module's cache in its own ``__pycache__``."""
    (tmp_path / "probe.py").write_text("from numba import njit\n\n@njit(cache=True)\ndef f(x):\n    return x + 1\n")
    run_python("import probe; assert probe.f(1) == 2", tmp_path, {})
    assert jit_files(tmp_path / "__pycache__")


def _unlisted_packages(listed: list[str], root: Path) -> list[str]:
    """Folders of the package (holding an ``__init__.py``) that pyproject's explicit list leaves out:
    a non-editable install would lack them (``sgprep.cli`` once did: the console script failed)."""
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "sgprep").rglob("__init__.py")}
    return sorted(found - set(listed))


def test_every_subpackage_is_listed_for_a_non_editable_install():
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    assert _unlisted_packages(listed, root) == []
    assert _unlisted_packages([p for p in listed if p != "sgprep.cli"], root) == ["sgprep.cli"]  # the control
