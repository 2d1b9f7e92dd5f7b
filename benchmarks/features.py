"""`sgprep features` speed on CPU: frames per second and MB written for a randomly initialised
ViT-S/14 (its default block 9: 10 of 12 blocks run), and the cost of every part besides the model
(decode, resize, crops, writing) as a share of the model's time, measured side by side in one run.

    python benchmarks/features.py [--frames 12] [--backbone vits14] [--threads 2]

No weights can be downloaded here: the checkpoint is random, in the official key names (the model's
cost does not depend on its values). Storage is also given for ViT-g/14's 1536 dims, from the bytes
of one vitg14-wide shard (a 1-block random ViT-g/14, its per-frame size does not depend on depth).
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--backbone", default="vits14")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import numpy as np
    import pyarrow.parquet as pq
    import torch

    from dinov2_files import save_official
    from sgprep.config import load_config
    from sgprep.datasets import open_dataset
    from sgprep.features import extract
    from sgprep.features.backbone import BACKBONES, Spec, load_backbone
    from sgprep.features.images import crop_inputs, frame_input
    from sgprep.products import project
    from sgprep.sample import write_rscan
    from sgprep.store.shards import write_shard

    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="sgprep-bench-features-"))
    try:
        width, depth, _, swiglu, *_ = BACKBONES[args.backbone]
        weights = save_official(tmp / "w.pth", width=width, depth=depth, swiglu=swiglu)
        write_rscan(tmp / "root", rooms=1, rescans=0, frames=args.frames, seed=1, detail=2.0)
        sets = {"features.backbone": args.backbone, "features.weights": str(weights), "features.device": "cpu"}
        cfg = load_config("3rscan", root=str(tmp / "root"), out=str(tmp / "out"), **sets)
        project.run(cfg)
        spec = extract.spec_of(cfg)
        model = load_backbone(spec)
        f = cfg.features
        scan_id = open_dataset("3rscan", cfg.root).scan_ids()[0]
        scan = open_dataset("3rscan", cfg.root).scan(scan_id)
        views = pq.read_table(next((tmp / "out" / "3rscan" / "object_views").glob("*.parquet"))).to_pylist()

        frames = list(scan.frames())
        rgbs, t_decode = timed(lambda: [fr.color() for fr in frames])
        inputs, t_resize = timed(lambda: np.stack([frame_input(x, f.resize, True, f.mean, f.std) for x in rgbs]))
        by_frame = {fr.index: x for fr, x in zip(frames, rgbs)}
        crops, t_crops = timed(lambda: [crop_inputs(by_frame[v["frame_idx"]], v["crops"], (1.0, 1.0), True,
                                                    f.crop_size, f.mean, f.std) for r in views for v in r["views"]])
        batch = f.batch_size
        _, t_model = timed(lambda: [model(inputs[i:i + batch]) for i in range(0, len(inputs), batch)])
        stacked = np.concatenate(crops) if crops else np.zeros((0, 3, f.crop_size, f.crop_size), np.float32)
        _, t_model_crops = timed(lambda: [model(stacked[i:i + batch]) for i in range(0, len(stacked), batch)])

        tables, t_stage = timed(lambda: extract.scan_tables(extract.FeatureJob(cfg, scan_id, spec), args.threads))
        _, t_write = timed(lambda: [write_shard(t, tmp / "w" / f"{n}.parquet", {}) for n, t in tables.items()])
        mb = {n: (tmp / "w" / f"{n}.parquet").stat().st_size / 1e6 for n in tables}

        n, c = len(frames), len(stacked)
        print(f"{args.backbone} random weights, block {spec.block}, {n} frames at {f.resize[0]}x{f.resize[1]} "
              f"(3RScan, upright), {c} crops at {f.crop_size}², batch {batch}, {args.threads} torch threads")
        print(f"  model, frames : {t_model:7.2f} s  {n / t_model:6.2f} frames/s")
        print(f"  model, crops  : {t_model_crops:7.2f} s  {c / max(t_model_crops, 1e-9):6.2f} crops/s")
        model_time = t_model + t_model_crops
        for name, t in (("decode", t_decode), ("resize+normalise", t_resize), ("crops", t_crops), ("writing", t_write)):
            print(f"  {name:<16}: {t:7.3f} s  {100 * t / model_time:5.1f} % of the model's time")
        print(f"  whole scan (scan_tables, decoding ahead in threads): {t_stage:.2f} s = {n / t_stage:.2f} frames/s")
        print(f"  written: patch_tokens {mb['patch_tokens']:.3f} MB = {mb['patch_tokens'] / n:.4f} MB per frame "
              f"({f.dtype}); object_embeddings {mb['object_embeddings']:.3f} MB for {len(views)} objects")
        wide = save_official(tmp / "g.pth", width=1536, depth=1, swiglu=True)
        gcfg = load_config("3rscan", root=str(tmp / "root"), out=str(tmp / "out"), **{
            **sets, "features.backbone": "vitg14", "features.weights": str(wide), "features.block": 0})
        gtables = extract.scan_tables(extract.FeatureJob(gcfg, scan_id, extract.spec_of(gcfg)), args.threads)
        write_shard(gtables["patch_tokens"], tmp / "g.parquet", {})
        per = (tmp / "g.parquet").stat().st_size / 1e6 / n
        print(f"  vitg14 width (1536 dims, float16): {per:.4f} MB per frame vs the original's 0.88 (float32 pickle)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
