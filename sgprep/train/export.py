"""``train-minimal``'s products in OUT: the trained encoders' embeddings of the held-out data in
``sgprep evaluate``'s input format, beside the report and checkpoint, recorded in the manifest
as a ``train`` stage and kept when a rerun would make the same (docs/data.md § train-minimal).

* ``OUT/<dataset>/model_patch_embeddings/part-<scan>.parquet``: one row per val and test frame
  (``store.schemas.patch_embedding_schema``: scan_id, frame_idx, embeddings = patches × D row-major);
* ``OUT/<dataset>/model_node_embeddings/part-<scan>.parquet``: one row per node of every val and
  test scan (``node_embedding_schema``: scan_id, node_id, embedding of D).

``sgprep evaluate --patches …/model_patch_embeddings --nodes …/model_node_embeddings`` gives
train-minimal's own retrieval numbers exactly (``--no-map-images`` when the modalities lack I).

**Kept** (as a stage keeps a scan): a rerun under the same settings, on upstream shards of the
same content (their sha256 in the manifest), with every shard, the report and the checkpoint as
recorded, trains nothing and returns the report it finds. Outputs of other settings are replaced.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import pyarrow as pa

from sgprep.config import Config
from sgprep.store.manifest import Manifest, settings_hash, shard_entries, shard_problem
from sgprep.store.schemas import node_embedding_schema, patch_embedding_schema
from sgprep.store.shards import refuse_link, sha256, write_shard
from sgprep.train.inputs import HELD_OUT
from sgprep.train.settings import TrainSettings
from sgprep.train.trainer import Trained, fit, save

STAGE = "train"
PATCH_TABLE, NODE_TABLE = "model_patch_embeddings", "model_node_embeddings"


def upstream(data: dict, dataset: str) -> str:
    """16 hex digits of every shard the manifest ``data`` lists for ``dataset`` outside this stage
    (table, scan and sha256): what the training read."""
    shards = sorted((table, scan_id, shard["sha256"]) for d, scan_id, table, shard in shard_entries(data)
                    if d == dataset and table not in (PATCH_TABLE, NODE_TABLE))
    return settings_hash({"shards": shards})


def run(cfg: Config, s: TrainSettings, report_path: Path, force: bool = False, on_epoch: Callable | None = None,
        on_note: Callable[[str], None] = lambda note: None) -> tuple[dict, bool]:
    """Train (or, unless ``force``, keep what a finished run under the same settings left) and write
    the embeddings, the report and the checkpoint; returns (report, kept)."""
    out, dataset = Path(cfg.out), cfg.dataset
    for path in (report_path, report_path.with_suffix(".pt")):
        refuse_link(path)  # before the training, not after it
    manifest = Manifest(out, dataset, STAGE)
    settings, inputs = settings_hash({"train": s.__dict__}), upstream(manifest.data, dataset)
    held = {scan for split in HELD_OUT for scan in manifest.data["datasets"][dataset]["splits"].get(split, [])}
    kept = None if force else _kept(manifest, settings, inputs, report_path, held)
    if kept is not None:
        on_note(f"the trained model of these settings and inputs is complete in {out / dataset} and kept "
                "(--force retrains it)")
        return kept, True
    trained = fit(out, dataset, s, on_epoch)
    old = manifest.section.get("config_hash")
    if old not in (None, settings):
        on_note(f"replacing the trained model of other settings (hash {old}) in {out / dataset}")
    removed = manifest.begin(cfg, settings, manifest.data["datasets"][dataset]["splits"],
                             {"settings": s.__dict__, "inputs": inputs}, force=True)
    written = set()
    for scan_id in sorted(held & set(trained.nodes)):
        shards = _write_scan(out, dataset, scan_id, trained)
        written |= {out / shard["path"] for shard in shards.values()}
        manifest.record({"scan_id": scan_id, "shards": shards, "report": {
            "frames": shards[PATCH_TABLE]["rows"], "nodes": shards[NODE_TABLE]["rows"], "error": None}}, inputs)
    for path in set(removed) - written:
        path.unlink(missing_ok=True)
    save(trained, report_path)
    for key, path in (("report", report_path), ("checkpoint", report_path.with_suffix(".pt"))):
        manifest.section[key] = {"path": str(path), "sha256": sha256(path)}
    manifest.write()
    return trained.report, False


def _kept(manifest: Manifest, settings: str, inputs: str, report_path: Path, held: set[str]) -> dict | None:
    """The report of a complete earlier run under ``settings`` on ``inputs``, or None."""
    section = manifest.section
    if (section.get("config_hash") != settings or section.get("inputs") != inputs or not manifest.same_version
            or set(section.get("scans", {})) != held):
        return None
    if any(shard_problem(manifest.out, shard) for e in section["scans"].values() for shard in e["shards"].values()):
        return None
    for key, path in (("report", report_path), ("checkpoint", report_path.with_suffix(".pt"))):
        entry = section.get(key)
        if not entry or entry["path"] != str(path) or not path.is_file() or sha256(path) != entry["sha256"]:
            return None
    return json.loads(report_path.read_text())


def _write_scan(out: Path, dataset: str, scan_id: str, trained: Trained) -> dict:
    """One held-out scan's two shards (module docstring); returns their manifest entries."""
    frames = sorted(f for s, f in trained.patches if s == scan_id)
    ids, nodes = trained.nodes[scan_id]
    tables = {PATCH_TABLE: pa.table({"scan_id": [scan_id] * len(frames), "frame_idx": frames,
                                     "embeddings": [trained.patches[(scan_id, f)] for f in frames]},
                                    schema=patch_embedding_schema()),
              NODE_TABLE: pa.table({"scan_id": [scan_id] * len(ids), "node_id": [int(i) for i in ids],
                                    "embedding": list(nodes)}, schema=node_embedding_schema())}
    meta = {"dataset": dataset, "dims": int(nodes.shape[1]), "source": "sgprep train-minimal"}
    shards = {}
    for name, table in tables.items():
        path = out / dataset / name / f"part-{scan_id}.parquet"
        shards[name] = {"path": str(path.relative_to(out)), **write_shard(table, path, {**meta, "table": name})}
    return shards
