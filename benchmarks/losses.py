"""The two loss forms of train-minimal side by side: the paper's equations (``paper``, the default)
and sgprep's first form (``v1``), over a few seeds, on the shards that a no-argument
``sgprep train-minimal`` wrote (run it once first). Prints R@1 at N = 10 per split, the untrained
reference rows beside them, and the mean and range over seeds.

    python benchmarks/losses.py [--out out/synthetic] [--seeds 0 1 2] [--modalities PIASR]

With I in the modalities the report has temporal rows only (docs/data.md); pass PASR for static.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def n10(section: dict, split: str, scenario: str) -> float | None:
    """R@1 at N = 10 of one split and scenario of a report section (None where absent)."""
    return section.get(split, {}).get(scenario, {}).get("N10", {}).get("R@1")


def main() -> None:
    from sgprep.train.settings import TrainSettings
    from sgprep.train.trainer import train

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/synthetic"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--modalities", default="PIASR")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--forms", nargs="+", default=["paper", "v1"])
    args = parser.parse_args()
    results: dict = {}
    start = time.perf_counter()
    for form in args.forms:
        for seed in args.seeds:
            report = train(args.out, "3rscan", TrainSettings(epochs=args.epochs, seed=seed, loss=form,
                                                             modalities=args.modalities))
            for scenario in report["scenarios"]:
                for split in ("val", "test"):
                    if n10(report["retrieval"], split, scenario) is None:
                        continue  # a split of fewer than 10 scenes (val of the default set)
                    row = [n10(report["retrieval"], split, scenario)] + \
                        [n10(report["reference"][r], split, scenario) for r in ("untrained_model", "raw_descriptor_matcher")
                         if r in report["reference"]]
                    results.setdefault((form, scenario, split), []).append(row)
                    print(f"[{time.perf_counter() - start:.0f} s] {form:5} seed {seed} {scenario:8} {split:4} "
                          f"R@1 N10 model {row[0]:.3f}  untrained "
                          + " ".join(f"{v:.3f}" for v in row[1:] if v is not None), flush=True)
    print("\nform  scenario split  model R@1 at N10: mean [min, max] over seeds", args.seeds)
    for (form, scenario, split), rows in sorted(results.items()):
        model = [r[0] for r in rows]
        print(f"{form:5} {scenario:8} {split:4}  {sum(model) / len(model):.3f} [{min(model):.3f}, {max(model):.3f}]")


if __name__ == "__main__":
    main()
