"""What the bad-input guards cost: ``sgprep check`` and ``sgprep project`` on the bundled sample, this
tree against another sgprep source tree (e.g. the commit before the guards), side by side.

    git archive <base-commit> | tar -x -C /tmp/sgprep-base
    python benchmarks/guards.py /tmp/sgprep-base [--rounds 5]

Each round runs both trees back to back (alternating which goes first) after one warm-up round
(numba caches), and prints per-dataset medians, the difference per scan and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _env(tree: Path) -> dict:
    """The environment that runs ``tree``'s sgprep: the tree first on PYTHONPATH, then what was there."""
    path = os.pathsep.join([str(tree)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    return {**os.environ, "PYTHONPATH": path, "NO_COLOR": "1"}


def _run(tree: Path, args: list[str]) -> float:
    env = _env(tree)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "sgprep", *args], env=env, capture_output=True, text=True)
    if done.returncode not in (0, 1):
        raise SystemExit(f"{tree}: sgprep {' '.join(args)} exited {done.returncode}: {done.stderr[-500:]}")
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base", type=Path, help="the other sgprep source tree")
    ap.add_argument("--rounds", type=int, default=5)
    opts = ap.parse_args()
    trees = {"guards": HERE, "base": opts.base.resolve()}
    for dataset in ("3rscan", "scannet"):
        root = HERE / "sample_data" / dataset
        scans = json.loads(subprocess.run([sys.executable, "-m", "sgprep", "check", "--dataset", dataset, "--root",
                                           str(root), "--json", "--quick"], capture_output=True, text=True,
                                          env=_env(HERE)).stdout)["scans"]
        times: dict[tuple[str, str], list[float]] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for n in range(opts.rounds + 1):
                for name in (list(trees) if n % 2 else list(trees)[::-1]):
                    out = Path(tmp) / name
                    commands = {"check": ["check", "--dataset", dataset, "--root", str(root), "--json"],
                                "project": ["project", "--dataset", dataset, "--root", str(root), "--out", str(out),
                                            "--force"]}
                    for command, args in commands.items():
                        took = _run(trees[name], args)
                        if n:  # round 0 warms the numba caches
                            times.setdefault((name, command), []).append(took)
        for command in ("check", "project"):
            new, old = (statistics.median(times[(name, command)]) for name in trees)
            print(f"{dataset:8s} {command:8s} base {old:6.2f} s  guards {new:6.2f} s  "
                  f"{(new - old) / scans * 1000:+7.1f} ms per scan ({scans} scans)  ratio {new / old:.3f}")


if __name__ == "__main__":
    main()
