"""Train/val/test splits, built deterministically and recorded in the manifest.

Schemes:

* ``official`` — 3RScan: ``3RScan.json`` ``type`` (train / validation / test); ScanNet:
  ``scannetv2_{train,val,test}.txt`` at the root; ScanNet++: ``splits/nvs_sem_{train,val}.txt``
  and ``splits/sem_test.txt``.
* ``resplit`` (default) — SceneGraphLoc's evaluation split: training stays official; the official
  validation rooms are divided into val and test in the paper's proportions (3RScan: 17 val / 30
  test rooms of 47; ScanNet: 100 val / 212 test scans of 312, by room). The paper's own lists are
  not public, so rooms are ordered by the SHA-256 of their id and cut at that proportion: the same
  data always gives the same split, independent of file order.
* a folder with ``train.txt``, ``val.txt``, ``test.txt`` (one id per line; a 3RScan reference id
  brings its rescans).

Every scan of a room lands in the same split.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from sgprep.errors import DataError

SPLITS = ("train", "val", "test")
RESPLIT_VAL_SHARE = {"3rscan": 17 / 47, "scannet": 100 / 312, "scannetpp": 1 / 2}


def _ordered(rooms: list[str]) -> list[str]:
    return sorted(rooms, key=lambda r: hashlib.sha256(r.encode()).hexdigest())


def _cut(rooms: dict[str, list[str]], share: float, by_scans: bool) -> tuple[list[str], list[str]]:
    """Split rooms (room → scans) into val/test: val takes rooms in hash order until it holds
    ``share`` of the rooms (or of the scans, ``by_scans``), and at least one room."""
    weight = (lambda r: len(rooms[r])) if by_scans else (lambda r: 1)
    total = sum(weight(r) for r in rooms)
    val, test, taken = [], [], 0
    for r in _ordered(list(rooms)):
        if taken == 0 or taken < share * total - 1e-9:
            val.extend(rooms[r])
            taken += weight(r)
        else:
            test.extend(rooms[r])
    return sorted(val), sorted(test)


def rscan_splits(dataset, scheme: str = "resplit") -> dict[str, list[str]]:
    """Splits of a :class:`~sgprep.datasets.rscan.RScan`: scheme ``official``, ``resplit`` or a split folder."""
    groups = dataset.rooms()
    kind = {scene["reference"]: scene.get("type", "") for scene in dataset.meta}
    if scheme not in ("official", "resplit"):
        return _from_folder(Path(scheme), groups)
    official = {name: {r: groups[r] for r in groups if kind[r] == t}
                for name, t in (("train", "train"), ("val", "validation"), ("test", "test"))}
    if scheme == "official":
        return {name: sorted(s for scans in rooms.values() for s in scans) for name, rooms in official.items()}
    val, test = _cut(official["val"], RESPLIT_VAL_SHARE["3rscan"], by_scans=False)
    return {"train": sorted(s for scans in official["train"].values() for s in scans), "val": val, "test": test}


def scannet_splits(dataset, scheme: str = "resplit") -> dict[str, list[str]]:
    """Splits of a :class:`~sgprep.datasets.scannet.ScanNet`; scans not in any official list go to train."""
    rooms = dataset.rooms()
    if scheme not in ("official", "resplit"):
        return _from_folder(Path(scheme), {s: [s] for scans in rooms.values() for s in scans})
    lists = {name: set(dataset.split(name) or []) for name in SPLITS}
    every = [s for scans in rooms.values() for s in scans]
    official = {"train": sorted(s for s in every if not (s in lists["val"] or s in lists["test"])),
                "val": sorted(s for s in every if s in lists["val"]),
                "test": sorted(s for s in every if s in lists["test"])}
    if scheme == "official":
        return official
    val_rooms: dict[str, list[str]] = {}
    for s in official["val"]:
        val_rooms.setdefault(s[:9], []).append(s)
    val, test = _cut(val_rooms, RESPLIT_VAL_SHARE["scannet"], by_scans=True)
    return {"train": official["train"], "val": val, "test": test}


def scannetpp_splits(dataset, scheme: str = "resplit") -> dict[str, list[str]]:
    """Splits of a :class:`~sgprep.datasets.scannetpp.ScanNetPP`: ``official`` is ``splits/nvs_sem_val`` and
    ``sem_test`` (whose scenes carry no labels), both required; every other scene (``nvs_sem_train``) is train.
    ``resplit`` keeps train and halves the official val scenes into val and test (the paper has no
    ScanNet++ split, so no proportion to copy)."""
    every = dataset.scan_ids()
    if scheme not in ("official", "resplit"):
        return _from_folder(Path(scheme), {s: [s] for s in every})
    lists = {name: set(dataset.split(name)) for name in ("nvs_sem_val", "sem_test")}  # both required
    official = {"train": sorted(s for s in every if not (s in lists["nvs_sem_val"] or s in lists["sem_test"])),
                "val": sorted(s for s in every if s in lists["nvs_sem_val"]),
                "test": sorted(s for s in every if s in lists["sem_test"])}
    if scheme == "official":
        return official
    val, test = _cut({s: [s] for s in official["val"]}, RESPLIT_VAL_SHARE["scannetpp"], by_scans=True)
    return {"train": official["train"], "val": val, "test": test}


def _from_folder(folder: Path, groups: dict[str, list[str]]) -> dict[str, list[str]]:
    known = {s for scans in groups.values() for s in scans}
    out = {}
    for name in SPLITS:
        path = folder / f"{name}.txt"
        if not path.is_file():
            raise DataError(path, "is missing", "a split folder needs train.txt, val.txt and test.txt (may be empty)")
        ids = path.read_text().split()
        unknown = [i for i in ids if i not in known]
        if unknown:
            raise DataError(path, f"lists unknown scan ids {unknown[:3]}", "use ids of this dataset")
        out[name] = sorted({s for i in ids for s in groups.get(i, [i])})
    return out
