"""The per-frame tables of one scan (``frames``, ``patches``, ``frame_objects``, ``id_maps``),
accumulated frame by frame and turned into Arrow tables of :mod:`sgprep.store.schemas`.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pyarrow as pa

from sgprep.datasets.frames import Frame
from sgprep.geometry.camera import Camera
from sgprep.products.frame import FrameProducts
from sgprep.products.temporal import labels_in_reference

DEPTH_QA_COLUMNS = ("depth_valid_fraction", "depth_agreement", "depth_median_error_m")


def fixed_size_list(values, width: int, dtype) -> pa.FixedSizeListArray:
    """Rows of ``width`` numbers → a fixed-size list column (works for zero rows too)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(values, dtype).reshape(-1)), width)


def _concat(parts: list, dtype, width: int | None = None) -> np.ndarray:
    shape = (0,) if width is None else (0, width)
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)


class FrameRows:
    """Rows of the per-frame tables, one :meth:`add` per projected frame, in frame order."""

    def __init__(self):
        self.frames, self.patches, self.objects, self.id_maps = (defaultdict(list) for _ in range(4))

    def __len__(self) -> int:
        return len(self.frames["frame_idx"])

    def add(self, frame: Frame, products: FrameProducts) -> None:
        stats, index = products.stats, frame.index
        self.frames["frame_idx"].append(index)
        self.frames["pose"].append(frame.pose.reshape(-1))
        self.frames["visible_objects"].append(len(stats.object_ids))
        self.frames["labelled_fraction"].append(products.labelled)
        for key, value in zip(DEPTH_QA_COLUMNS, products.depth_qa or (None, None, None)):
            self.frames[key].append(value)
        self.patches["frame_idx"].append(index)
        self.patches["labels"].append(stats.labels)
        self.patches["coverage"].append(stats.coverage)
        self.objects["frame_idx"].append(np.full(len(stats.object_ids), index, np.int32))
        self.objects["object_id"].append(stats.object_ids)
        self.objects["pixels"].append(stats.pixels.astype(np.int32))
        self.objects["bbox"].append(stats.boxes.astype(np.int32))
        self.objects["visibility"].append(products.visibility)
        if products.png16 is not None:
            self.id_maps["frame_idx"].append(index)
            self.id_maps["png16"].append(products.png16)

    def frame_objects(self) -> dict[str, np.ndarray]:
        """The ``frame_objects`` columns as parallel arrays (``bbox`` (N, 4))."""
        return {"frame_idx": _concat(self.objects["frame_idx"], np.int32),
                "object_id": _concat(self.objects["object_id"], np.uint16),
                "pixels": _concat(self.objects["pixels"], np.int32),
                "bbox": _concat(self.objects["bbox"], np.int32, 4),
                "visibility": _concat(self.objects["visibility"], np.float32)}

    def tables(self, scan_id: str, schemas: dict[str, pa.Schema], cells: int, reference_ids: set[int] | None,
               renamed: dict[int, int], objects: dict[str, np.ndarray]) -> dict[str, pa.Table]:
        """``frames``, ``patches`` (with ``labels_reference`` when ``reference_ids`` is given; ``renamed``:
        rescan → reference ids) and ``frame_objects`` (from ``objects``, :meth:`frame_objects`)."""
        n = len(self)
        columns = {k: self.frames[k] for k in schemas["frames"].names}
        columns.update(scan_id=[scan_id] * n, pose=fixed_size_list(self.frames["pose"], 16, np.float64))
        labels = np.asarray(self.patches["labels"], np.uint16).reshape(n, cells)
        patches = {"scan_id": [scan_id] * n, "frame_idx": self.patches["frame_idx"],
                   "labels": fixed_size_list(labels, cells, np.uint16),
                   "coverage": fixed_size_list(self.patches["coverage"], cells, np.float32)}
        if reference_ids is not None:
            patches["labels_reference"] = fixed_size_list(labels_in_reference(labels, reference_ids, renamed), cells,
                                                          np.uint16)
        m = len(objects["object_id"])
        return {"frames": pa.table(columns, schemas["frames"]),
                "patches": pa.table(patches, schemas["patches"]),
                "frame_objects": pa.table({"scan_id": [scan_id] * m, **objects,
                                           "bbox": fixed_size_list(objects["bbox"], 4, np.int32),
                                           "visibility": pa.array(objects["visibility"], from_pandas=True)},
                                          schemas["frame_objects"])}

    def id_maps_table(self, scan_id: str, camera: Camera, schema: pa.Schema) -> pa.Table:
        """``id_maps``: the lossless 16-bit PNG id map of every frame, on ``camera``."""
        k = len(self.id_maps["frame_idx"])
        return pa.table({"scan_id": [scan_id] * k, "frame_idx": self.id_maps["frame_idx"],
                         "width": [camera.width] * k, "height": [camera.height] * k,
                         "png16": self.id_maps["png16"]}, schema)
