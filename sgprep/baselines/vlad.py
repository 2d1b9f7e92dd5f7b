"""AnyLoc's VLAD (Keetha et al. 2023, ``VLAD`` in AnyLoc/AnyLoc ``utilities.py``) in numpy: a
spherical K-means vocabulary of unit tokens, hard assignment by cosine, residuals summed per
cluster, each cluster's sum L2-normalised (intra-normalisation), then the whole vector L2-normalised.
"""

from __future__ import annotations

import numpy as np

from sgprep.errors import DataError
from sgprep.train.retrieval import normalized


def fit_vocabulary(tokens: np.ndarray, k: int = 32, seed: int = 0, iterations: int = 25) -> np.ndarray:
    """(K, D) unit cluster centres of (N, D) tokens, by faiss's spherical K-means (centres
    re-normalised every iteration, points assigned by inner product = cosine, as AnyLoc's
    ``fast_pytorch_kmeans`` in ``mode="cosine"``)."""
    import faiss  # faiss-cpu, only when a vocabulary is fitted; missing: the CLI's one line (errors.missing_extra)

    x = normalized(np.asarray(tokens, np.float32).reshape(len(tokens), -1))
    if len(x) < k:
        raise DataError("vocabulary", f"has {len(x)} training tokens for K = {k} clusters",
                        "lower baselines K (--k) or embed more training frames")
    # every token given is used (faiss would otherwise fit on a random 256 per centre, and print a
    # warning below 39 per centre): the seeded draw of them is the caller's
    km = faiss.Kmeans(x.shape[1], k, niter=iterations, seed=seed % 2**31, spherical=True, verbose=False,
                      min_points_per_centroid=1, max_points_per_centroid=max(1, -(-len(x) // k)))
    km.train(np.ascontiguousarray(x))
    return normalized(km.centroids)


def vlad(tokens: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(F, K·D) unit VLAD vectors of (F, P, D) frame tokens over (K, D) unit centres.

    Tokens are L2-normalised first (AnyLoc ``norm_descs``); a cluster no token chose stays zero;
    an all-zero vector (e.g. constant tokens at a centre) stays zero and matches every frame at 0."""
    tokens = np.asarray(tokens, np.float32)
    if tokens.ndim != 3 or centres.ndim != 2 or tokens.shape[2] != centres.shape[1]:
        raise ValueError(f"tokens (F, P, D) and centres (K, D) must share D, got {tokens.shape} and {centres.shape}")
    x = normalized(tokens)
    assign = np.argmax(x @ centres.T, axis=2)                          # (F, P) hard, by cosine
    sums = np.zeros((len(x), *centres.shape), np.float32)              # (F, K, D)
    frames = np.broadcast_to(np.arange(len(x))[:, None], assign.shape)
    np.add.at(sums, (frames, assign), x - centres[assign])
    return normalized(normalized(sums).reshape(len(x), -1))
