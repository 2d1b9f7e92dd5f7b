"""Which part bounds `sgprep features` on this machine: the host pipeline (decode, resize, turn, crop
in 1…N threads) against the model at each precision on the device it runs on, side by side in one
run, with the ratio host ÷ model (above 1: the host feeds faster than the model eats, the model
bounds the stage; below 1: the host does).

    python benchmarks/features.py [--frames 12] [--backbone vits14] [--crop-size 224] [--workers N]

No weights can be downloaded here: the checkpoint is random, in the official key names (the model's
cost does not depend on its values); its default block (vits14: 9, 10 of 12 blocks run). The
device is CUDA when torch sees one (TF32 is then measured too), else the CPU, where bfloat16 and
float16 are emulated and slower.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def host_rates(cfg, scan_id: str, workers: int) -> tuple[float, float]:
    """(frames/s, crops/s) of the host pipeline alone: every frame of the scan decoded and prepared
    as the stage does (:func:`sgprep.features.extract._prepare`) in ``workers`` threads."""
    from sgprep.datasets import open_dataset
    from sgprep.features.extract import _prepare, _wanted
    from sgprep.store.runner import ordered_map

    kept, _, wanted = _wanted(cfg, scan_id)
    frames = [fr for fr in open_dataset(cfg.dataset, cfg.root).scan(scan_id).frames()
              if fr.index in kept or fr.index in wanted]
    prepared, seconds = timed(lambda: list(ordered_map(
        lambda fr: _prepare(fr, cfg.features, fr.index in kept, wanted, cfg.project.resolution), frames, workers)))
    crops = sum(len(x) for *_, views in prepared for *_, x in views)
    return sum(image is not None for _, image, _, _ in prepared) / seconds, crops / seconds


def model_rates(model, frames, crops, f, mode: str) -> tuple[float, float]:
    """(frames/s, crops/s) of the model alone at ``mode`` on uint8 batches already prepared."""
    model.precision = mode
    model.encode(frames[:1], f.mean, f.std), model.encode(crops[:1], f.mean, f.std, cls_only=True)  # warm-up
    _, tf = timed(model.encode, frames, f.mean, f.std)
    _, tc = timed(lambda: model.encode(crops, f.mean, f.std, cls_only=True))
    model.precision = "float32"
    return len(frames) / tf, len(crops) / tc


def main() -> None:
    from sgprep.store.runner import usable_cpus

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--backbone", default="vits14")
    ap.add_argument("--crop-size", type=int, default=224)
    ap.add_argument("--workers", type=int, default=usable_cpus())
    args = ap.parse_args()

    import torch

    from dinov2_files import save_official
    from sgprep.config import load_config
    from sgprep.features import extract
    from sgprep.features.backbone import BACKBONES, load_backbone
    from sgprep.products import project
    from sgprep.sample import write_rscan

    tmp = Path(tempfile.mkdtemp(prefix="sgprep-bench-features-"))
    try:
        width, depth, _, swiglu, *_ = BACKBONES[args.backbone]
        weights = save_official(tmp / "w.pth", width=width, depth=depth, swiglu=swiglu)
        write_rscan(tmp / "root", rooms=1, rescans=0, frames=args.frames, seed=1, detail=2.0)
        cfg = load_config("3rscan", root=str(tmp / "root"), out=str(tmp / "out"), **{
            "features.backbone": args.backbone, "features.weights": str(weights), "features.crop_size": args.crop_size})
        project.run(cfg)
        spec = extract.spec_of(cfg)
        scan_id = sorted(p.stem.removeprefix("part-") for p in (tmp / "out" / "3rscan" / "patches").glob("*.parquet"))[0]
        model = load_backbone(spec)
        frames, crops = extract.calibration_batch(cfg, scan_id, 16)
        print(f"device {model.device} ({torch.get_num_threads()} torch threads), {args.backbone} block {spec.block}, "
              f"frames {frames.shape[1]}x{frames.shape[2]}, crops {args.crop_size}², batches of 16")
        modes = ["float32", *(["tf32"] if model.device.startswith("cuda") else []), "bfloat16", "float16"]
        rates = {m: model_rates(model, frames, crops, cfg.features, m) for m in modes}
        print(f"{'':22}" + "".join(f"{m:>22}" for m in modes))
        print(f"{'model frames/s':22}" + "".join(f"{rates[m][0]:>22.2f}" for m in modes))
        print(f"{'model crops/s':22}" + "".join(f"{rates[m][1]:>22.2f}" for m in modes))
        for workers in range(1, args.workers + 1):
            fps, cps = host_rates(cfg, scan_id, workers)
            print(f"host {workers} worker(s): {fps:.1f} frames/s, {cps:.1f} crops/s; host ÷ model (crops): "
                  + ", ".join(f"{m} {cps / rates[m][1]:.1f}×" for m in modes)
                  + "  (> 1: the model bounds the stage)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
