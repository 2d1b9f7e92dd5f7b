"""``OUT/manifest.json``: what each stage wrote (shards with sha256, per-scan reports, totals), the
splits and the config, merged per dataset and stage; and the hash of the settings that shape a
stage's products.
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path

from sgprep import __version__
from sgprep.config import Config
from sgprep.store.shards import write_json_atomic


def config_hash(cfg: Config) -> str:
    """Hash of every setting that shapes the projection products: the dataset and the ``project``
    section (not the data location, output folder, split selection or executor)."""
    product = {"dataset": cfg.dataset, **cfg.project.model_dump(mode="json")}
    return hashlib.sha256(json.dumps(product, sort_keys=True).encode()).hexdigest()[:16]


def write_manifest(cfg: Config, stage: str, splits: dict, results: list[dict], extra: dict | None = None) -> Path:
    """Merge one stage's run into OUT/manifest.json (``datasets.<dataset>.<stage>``)."""
    path = Path(cfg.out) / "manifest.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    manifest = json.loads(path.read_text()) if path.is_file() else {"datasets": {}}
    results = sorted(results, key=lambda r: r["scan_id"])
    totals: dict[str, int] = defaultdict(int)
    for r in results:
        for key, value in r["report"].items():
            if isinstance(value, bool) or value is None:
                totals[f"{key}_scans"] += bool(value)
            elif isinstance(value, int):
                totals[key] += value
            elif isinstance(value, dict):  # e.g. {reason: [frames]} or {reason: count}
                totals[key] += sum(v if isinstance(v, int) else len(v) for v in value.values())
            elif isinstance(value, list):
                totals[key] += len(value)
            elif isinstance(value, str):
                totals[f"{key}_scans"] += 1
    manifest["sgprep_version"] = __version__
    section = manifest["datasets"].setdefault(cfg.dataset, {})
    section["splits"] = splits
    section[stage] = {"config": json.loads(cfg.model_dump_json()), "totals": dict(sorted(totals.items())),
                      **(extra or {}),
                      "scans": {r["scan_id"]: {"shards": r["shards"], "report": r["report"]} for r in results}}
    write_json_atomic(path, manifest)
    return path
