"""`sgprep baseline` numbers: (1) the K-means library for the VLAD vocabulary, faiss-cpu's spherical
K-means against scikit-learn's KMeans on the same unit tokens, side by side in one run; (2) scoring
time at ViT-g/14 size; (3) both baselines on a featured OUT (given, or generated: ``--rooms N``
rooms × (1 + 1 rescan) × 4 frames, two thirds held out, features of a random-init 2-block ViT-S/14,
block 1), printed as `sgprep baseline`'s table (test split) with the val split's rows, MB per scene
and the MB per scene that ViT-g/14's 1536 dims would take on the same scenes.

    python benchmarks/baselines.py [--tokens 20000] [--dims 384] [--out OUT --dataset 3rscan | --rooms 24 --work DIR]

No weights can be downloaded here: the checkpoint is random (recall means nothing; storage and time do).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def kmeans_side_by_side(n: int, dims: int, k: int = 32, seed: int = 0) -> None:
    """Time both libraries on the same (n, dims) unit vectors; also the inertia on the sphere."""
    from sklearn.cluster import KMeans

    from sgprep.baselines.vlad import fit_vocabulary
    from sgprep.train.retrieval import normalized

    rng = np.random.default_rng(seed)  # clustered like tokens: k·2 directions plus noise
    x = normalized(rng.normal(size=(2 * k, dims))[rng.integers(0, 2 * k, n)] + 0.5 * rng.normal(size=(n, dims)) / dims ** 0.5)
    start = time.perf_counter()
    faiss_c = fit_vocabulary(x, k, seed)
    t_faiss = time.perf_counter() - start
    start = time.perf_counter()
    sk = KMeans(k, n_init=1, max_iter=25, random_state=seed).fit(x)
    t_sk = time.perf_counter() - start

    def spread(c):  # mean cosine of each point to its closest centre (higher: tighter clusters)
        return float((x @ normalized(c).T).max(1).mean())

    print(f"K-means, {n} × {dims} unit tokens, K = {k}, 25 iterations:")
    print(f"  faiss spherical  {t_faiss:7.2f} s   mean best cosine {spread(faiss_c):.4f}")
    print(f"  sklearn KMeans   {t_sk:7.2f} s   mean best cosine {spread(sk.cluster_centers_):.4f}")
    print(f"  sklearn / faiss  {t_sk / t_faiss:7.2f}×")


def real_size_scoring(scenes: int = 10, frames: int = 243, objects: int = 40, k: int = 32, dims: int = 1536) -> None:
    """ms to score one query against N = ``scenes`` candidates at ViT-g/14 size: image-db over
    ``frames`` K·D float32 VLADs per scene, object retrieval of 9×16 patches over ``objects`` per scene
    (random unit vectors: the time does not depend on the values)."""
    from threadpoolctl import threadpool_limits

    from sgprep.baselines.run import best_frame
    from sgprep.train.retrieval import Query, normalized, scene_score

    rng = np.random.default_rng(0)
    db = {f"s{i}": (np.arange(frames), normalized(rng.standard_normal((frames, k * dims), np.float32)))
          for i in range(scenes)}
    q = Query("s0", 0, normalized(rng.standard_normal((144, dims), np.float32)), np.ones(144, int))
    score = best_frame(db, {("s0", 0): db["s0"][1][0]}, 10)
    nodes = {c: normalized(rng.standard_normal((objects, dims), np.float32)) for c in db}

    def best_of(run, repeats=5):  # the least of several runs: the machine is shared
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            run()
            times.append(time.perf_counter() - start)
        return min(times)

    with threadpool_limits(limits=1, user_api="blas"):  # as `evaluate` times retrieval: one BLAS thread
        t_img = best_of(lambda: [score(q, c, "static") for c in db])
        t_obj = best_of(lambda: [scene_score(q.patches, nodes[c]) for c in nodes])
    print(f"real size, BLAS on 1 thread, one query against {scenes} scenes ({frames} frames, {objects} objects each, D = {dims}, K = {k}):")
    print(f"  image-db          {1000 * t_img:8.1f} ms   ({frames * k * dims * 4 / 1e6:.1f} MB per scene)")
    print(f"  object-retrieval  {1000 * t_obj:8.1f} ms   ({objects * dims * 4 / 1e6:.3f} MB per scene)")


def generated(work: Path, rooms: int) -> Path:
    """OUT of a generated 3RScan set with random-init ViT-S/14 features (made once into ``work``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from dinov2_files import save_official

    from sgprep.config import load_config
    from sgprep.features import extract
    from sgprep.products import project
    from sgprep.sample import write_rscan

    out = work / "out"
    if (out / "3rscan" / "object_embeddings").is_dir():
        return out
    start = time.perf_counter()
    write_rscan(work / "raw", rooms=rooms, rescans=1, frames=4, seed=0, detail=2.0, validation=2 * rooms // 3)
    cfg = {"root": str(work / "raw"), "out": str(out)}
    project.run(load_config("3rscan", **cfg))
    weights = save_official(work / "w" / "dinov2_vits14_pretrain.pth")
    extract.run(load_config("3rscan", **cfg, **{"features.backbone": "vits14", "features.block": 1,
                                                "features.device": "cpu", "features.weights": str(weights)}))
    print(f"generated {rooms} rooms, projected and featured in {time.perf_counter() - start:.0f} s: {out}")
    return out


def baselines_on(out: str, dataset: str, k: int) -> None:
    from sgprep.baselines.run import BaselineSettings, load_features, run
    from sgprep.baselines.table import methods_table

    features = load_features(out, dataset)
    frames = np.mean([len(f) for sc, (f, _) in features.tokens.items() if sc in features.objects])
    objects = np.mean([len(e) for e in features.objects.values()])
    dims = next(iter(features.tokens.values()))[1].shape[2]
    start = time.perf_counter()
    report = run(out, dataset, s=BaselineSettings(k=k))
    print(f"both baselines on {len(features.objects)} held-out scenes ({frames:.1f} frames, {objects:.1f} objects "
          f"each, D = {dims}, K = {k}) in {time.perf_counter() - start:.1f} s")
    header, rows, notes = methods_table(report)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        print("  " + " | ".join(c.ljust(w) for c, w in zip(row, widths)))
    for note in notes:
        print(f"  note: {note}")
    for name, r in report["methods"].items():
        real = frames * k * 1536 * 4 / 1e6 if name == "image-db" else objects * 1536 * 4 / 1e6
        print(f"  {name}: {r['storage_mb_per_scene']:.3f} MB per scene at D = {dims} ({real:.3f} at ViT-g/14's 1536); "
              f"+{r['embed_ms_per_query']:.2f} ms query embedding")
        for scenario, sizes in r["retrieval"].get("val", {}).items():
            for size, row in sizes.items():
                print(f"    val {scenario:8s} {size:4s} ({row['queries']} queries) "
                      + "/".join(f"{100 * row[f'R@{kk}']:.1f}" for kk in (1, 3, 5))
                      + " (chance " + "/".join(f"{100 * row[f'chance_R@{kk}']:.1f}" for kk in (1, 3, 5)) + ")")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tokens", type=int, default=20000)
    p.add_argument("--dims", type=int, default=384)
    p.add_argument("--k", type=int, default=32)
    p.add_argument("--out")
    p.add_argument("--dataset", default="3rscan")
    p.add_argument("--rooms", type=int, help="generate a featured 3RScan set of this many rooms (no --out)")
    p.add_argument("--work", default="/tmp/sgprep-baselines-bench", help="where --rooms generates it (kept)")
    a = p.parse_args()
    kmeans_side_by_side(a.tokens, a.dims, a.k)
    real_size_scoring(k=a.k)
    out = a.out or (str(generated(Path(a.work), a.rooms)) if a.rooms else None)
    if out:
        baselines_on(out, a.dataset, a.k)


if __name__ == "__main__":
    main()
