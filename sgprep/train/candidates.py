"""Seeded choices of the training and evaluation loaders: stable per-item seeds, and the negative
scenes drawn for a query (scans of other rooms).
"""

from __future__ import annotations

import hashlib

import numpy as np


def stable_seed(*parts) -> int:
    """A 64-bit seed from any parts (their ``str``), the same in every process and run."""
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:8], "little")


def negatives(pool: list[str], room_of: dict[str, str], room: str, count: int, seed: int) -> list[str]:
    """Up to ``count`` scans of ``pool`` from rooms other than ``room``, in a seeded random order."""
    foreign = [s for s in pool if room_of[s] != room]
    rng = np.random.default_rng(seed)
    return [foreign[i] for i in rng.permutation(len(foreign))[:count]]
