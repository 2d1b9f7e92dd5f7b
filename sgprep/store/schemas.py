"""The Arrow schema of every table sgprep writes (docs/products.md and docs/graphs.md explain each
column), and the folder name of each table under ``OUT/<dataset>/``.

Schemas depend on facts of the dataset, never on its name: ``has_reference`` (3RScan) adds the
columns that relate a scan to its reference scan.
"""

from __future__ import annotations

import pyarrow as pa

#: Tables of ``sgprep project``.
PROJECT_TABLES = ("frames", "patches", "frame_objects", "object_views", "correspondences", "id_maps")


def pose_type() -> pa.DataType:
    """A 4×4 matrix, row-major."""
    return pa.list_(pa.float64(), 16)


def project_schemas(has_reference: bool, cells: int, levels: int) -> dict[str, pa.Schema]:
    """Schemas of :data:`PROJECT_TABLES` for a patch grid of ``cells`` patches and ``levels`` crops."""
    box = pa.list_(pa.int32(), 4)
    view = pa.struct([("frame_idx", pa.int32()), ("pixels", pa.int32()), ("visibility", pa.float32()),
                      ("crops", pa.list_(box, levels)), ("crops_upright", pa.list_(box, levels))])
    patches = [("scan_id", pa.string()), ("frame_idx", pa.int32()), ("labels", pa.list_(pa.uint16(), cells)),
               ("coverage", pa.list_(pa.float32(), cells))]
    if has_reference:
        patches.append(("labels_reference", pa.list_(pa.uint16(), cells)))
    return {
        "frames": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()), ("pose", pose_type()),
                             ("visible_objects", pa.int32()), ("labelled_fraction", pa.float32()),
                             ("depth_valid_fraction", pa.float32()), ("depth_agreement", pa.float32()),
                             ("depth_median_error_m", pa.float32())]),
        "patches": pa.schema(patches),
        "frame_objects": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()),
                                    ("object_id", pa.uint16()), ("pixels", pa.int32()), ("bbox", box),
                                    ("visibility", pa.float32())]),
        "object_views": pa.schema([("scan_id", pa.string()), ("object_id", pa.uint16()), ("views", pa.list_(view))]),
        "correspondences": correspondence_schema(has_reference),
        "id_maps": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()), ("width", pa.int32()),
                              ("height", pa.int32()), ("png16", pa.binary())]),
    }


def correspondence_schema(has_reference: bool) -> pa.Schema:
    """Per object and scan against its reference (3RScan), else one row per scan naming its room."""
    if has_reference:
        return pa.schema([("scan_id", pa.string()), ("reference_id", pa.string()), ("object_id", pa.uint16()),
                          ("reference_object_id", pa.uint16()), ("change", pa.string()), ("in_reference", pa.bool_()), ("in_scan", pa.bool_()),
                          ("rescan_to_reference", pose_type()), ("symmetry", pa.int8())])
    return pa.schema([("scan_id", pa.string()), ("room_id", pa.string()), ("room_scans", pa.list_(pa.string()))])


def graph_schemas(resolutions, has_reference: bool, vocab: dict) -> dict[str, pa.Schema]:
    """Schemas of the ``nodes``, ``edges`` and ``node_points`` tables of ``sgprep graphs``."""
    vec3 = pa.list_(pa.float64(), 3)
    nodes = pa.schema([
        ("scan_id", pa.string()), ("node_id", pa.uint16()), ("label", pa.string()), ("nyu40", pa.int16()),
        ("global_id", pa.int32()), ("eigen13", pa.int16()), ("rio27", pa.int16()), ("scannet20", pa.int16()),
        ("attributes", pa.list_(pa.struct([("category", pa.string()), ("words", pa.list_(pa.string()))]))),
        ("num_points", pa.int32()), ("centroid", vec3), ("obb_centroid", vec3), ("obb_axes", pa.list_(pa.float64(), 9)),
        ("obb_lengths", vec3), ("is_root", pa.bool_()), ("rel_translation", vec3),
        ("rel_bow", pa.list_(pa.float32(), len(vocab["predicates"]))), ("padded", pa.list_(pa.int32()))])
    if has_reference:  # the structure vector in the reference scan's frame, as node_points' *_reference
        nodes = nodes.insert(nodes.get_field_index("rel_bow"), pa.field("rel_translation_reference", vec3))
    if vocab["attributes"]:  # no attributes (ScanNet): no zero-width column (Arrow cannot read one back)
        nodes = nodes.insert(nodes.get_field_index("rel_bow"), pa.field("attr_bow", pa.list_(pa.float32(),
                                                                                       len(vocab["attributes"]))))
    edge_fields = [("scan_id", pa.string()), ("source", pa.uint16()), ("target", pa.uint16()),
                   ("predicate_id", pa.int16()), ("predicate", pa.string())]
    if vocab.get("coarse"):
        edge_fields += [("coarse_id", pa.int16()), ("coarse", pa.string())]
    point_fields = [("scan_id", pa.string()), ("node_id", pa.uint16())]
    for r in sorted(resolutions, reverse=True):
        point_fields.append((f"points_{r}", pa.list_(pa.float32(), 3 * r)))
        if has_reference:
            point_fields.append((f"points_{r}_reference", pa.list_(pa.float32(), 3 * r)))
    return {"nodes": pa.schema(nodes), "edges": pa.schema(edge_fields), "node_points": pa.schema(point_fields)}


def graph_table_name(table: str, source: str) -> str:
    """``nodes`` for annotated graphs, ``nodes_sgfusion`` for SceneGraphFusion predictions, etc."""
    return table if source == "annotations" else f"{table}_{source}"


def patch_feature_schema(width: int) -> pa.Schema:
    """``patch_features``: per frame, the descriptors of its patches, flattened (patches × dims)."""
    return pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()),
                      ("features", pa.list_(pa.float32(), width))])


def view_feature_schema(width: int) -> pa.Schema:
    """``object_view_features``: per object, the descriptor of its top-K view crops."""
    return pa.schema([("scan_id", pa.string()), ("object_id", pa.uint16()),
                      ("features", pa.list_(pa.float32(), width))])


def patch_embedding_schema() -> pa.Schema:
    """``sgprep evaluate`` input: per query frame, its patch embeddings flattened row-major
    (patches × dims, patches in the ``patches`` table's order)."""
    return pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()), ("embeddings", pa.list_(pa.float32()))])


def node_embedding_schema() -> pa.Schema:
    """``sgprep evaluate`` input: per scene-graph node (``nodes.node_id``), its embedding."""
    return pa.schema([("scan_id", pa.string()), ("node_id", pa.uint16()), ("embedding", pa.list_(pa.float32()))])


#: Tables of ``sgprep features`` (docs/features.md).
DINOV2_TABLES = ("patch_tokens", "object_embeddings")


def feature_schemas(cells: int, dims: int, levels: int, dtype: str, keep_levels: bool) -> dict[str, pa.Schema]:
    """``patch_tokens`` (per frame, ``cells × dims`` tokens flattened in ``patches`` order) and
    ``object_embeddings`` (per object, per top-K view, a ``dims`` embedding; ``levels × dims``
    per-level CLS tokens with ``keep_levels``), stored as ``dtype``."""
    value = pa.float16() if dtype == "float16" else pa.float32()
    objects = [("scan_id", pa.string()), ("object_id", pa.uint16()), ("frame_idx", pa.list_(pa.int32())),
               ("embeddings", pa.list_(pa.list_(value, dims)))]
    if keep_levels:
        objects.append(("levels", pa.list_(pa.list_(value, levels * dims))))
    return {"patch_tokens": pa.schema([("scan_id", pa.string()), ("frame_idx", pa.int32()),
                                       ("tokens", pa.list_(value, cells * dims))]),
            "object_embeddings": pa.schema(objects)}
