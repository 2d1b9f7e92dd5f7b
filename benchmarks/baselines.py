"""`sgprep baseline` numbers: (1) the K-means library for the VLAD vocabulary, faiss-cpu's spherical
K-means against scikit-learn's KMeans on the same unit tokens, side by side in one run; (2) both
baselines on a featured OUT: recall, MB per scene and ms per query, with the storage per scene
that ViT-g/14's 1536 dims would take on the same scenes.

    python benchmarks/baselines.py [--tokens 20000] [--dims 384] [--out OUT --dataset 3rscan]
"""

from __future__ import annotations

import argparse
import time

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

    t_img = best_of(lambda: [score(q, c, "static") for c in db])
    t_obj = best_of(lambda: [scene_score(q.patches, nodes[c]) for c in nodes])
    print(f"real size, one query against {scenes} scenes ({frames} frames, {objects} objects each, D = {dims}, K = {k}):")
    print(f"  image-db          {1000 * t_img:8.1f} ms   ({frames * k * dims * 4 / 1e6:.1f} MB per scene)")
    print(f"  object-retrieval  {1000 * t_obj:8.1f} ms   ({objects * dims * 4 / 1e6:.3f} MB per scene)")


def baselines_on(out: str, dataset: str, k: int) -> None:
    from sgprep.baselines.run import BaselineSettings, image_db, load_features, object_retrieval

    features = load_features(out, dataset)
    s = BaselineSettings(k=k)
    frames = np.mean([len(f) for sc, (f, _) in features.tokens.items() if sc in features.objects])
    objects = np.mean([len(e) for e in features.objects.values()])
    dims = next(iter(features.tokens.values()))[1].shape[2]
    for name, method, real in (("image-db", image_db, frames * s.k * 1536 * 4 / 1e6),
                               ("object-retrieval", object_retrieval, objects * 1536 * 4 / 1e6)):
        r = method(features, s)
        times = ", ".join(f"{n} {ms:.2f}" for n, ms in r["retrieval_ms_per_query"].items())
        print(f"{name}: {r['storage_mb_per_scene']:.3f} MB per scene at {dims} dims ({real:.3f} at ViT-g/14's 1536), "
              f"ms per query {times} (+{r['embed_ms_per_query']:.2f} ms query embedding)")
        for split, scenarios in r["retrieval"].items():
            for scenario, rows in scenarios.items():
                for row_name, row in rows.items():
                    print(f"  {split:4s} {scenario:8s} {row_name:4s} ({row['candidates_min']:2d}–{row['candidates_max']:2d}"
                          f" scenes, {row['queries']:3d} queries) " + "  ".join(
                              f"R@{kk} {row[f'R@{kk}']:.3f} (chance {row[f'chance_R@{kk}']:.3f})" for kk in (1, 3, 5)))
    print(f"  scenes held out: {len(features.objects)}, mean frames {frames:.1f}, mean objects {objects:.1f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tokens", type=int, default=20000)
    p.add_argument("--dims", type=int, default=384)
    p.add_argument("--k", type=int, default=32)
    p.add_argument("--out")
    p.add_argument("--dataset", default="3rscan")
    a = p.parse_args()
    kmeans_side_by_side(a.tokens, a.dims, a.k)
    real_size_scoring(k=a.k)
    if a.out:
        baselines_on(a.out, a.dataset, a.k)


if __name__ == "__main__":
    main()
