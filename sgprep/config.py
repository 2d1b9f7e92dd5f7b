"""Typed configuration: per-dataset YAML defaults (``configs/<dataset>.yaml``) validated by pydantic.

Precedence: a command's own flag > ``--set KEY=VALUE`` > ``--config FILE`` (full or partial,
merged over the defaults field by field) > the bundled ``configs/<dataset>.yaml``, which sets every
field. ``sgprep config`` prints the result; the manifest records it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, Optional

import yaml
from pydantic import (BaseModel, ConfigDict, Field, NonNegativeInt, PositiveInt, ValidationError,
                      field_validator)

from sgprep.errors import DataError

Dataset = Literal["3rscan", "scannet", "scannetpp", "scannetpp-dslr"]
DATASETS: tuple[str, ...] = ("3rscan", "scannet", "scannetpp", "scannetpp-dslr")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: The largest image side sgprep renders or projects at (pixels): above the largest camera of the
#: supported datasets (ScanNet++'s DSLR, 6048 wide), below sizes whose buffers exhaust memory
#: (100000×100000 would need 10¹⁰ pixels per buffer)
MAX_SIDE = 8192
#: The largest object crop (pixels): 518 = 37 patches of 14, the largest size DINOv2 was trained at
MAX_CROP = 518
Side = Annotated[int, Field(ge=1, le=MAX_SIDE)]


class SampleConfig(_Strict):
    """``sgprep sample``: the synthetic dataset to generate."""

    rooms: int = Field(ge=1, description="rooms (3RScan: reference scans; ScanNet: sceneXXXX)")
    rescans: int = Field(ge=0, description="extra scans per room, with moved/removed/deformed/new objects")
    frames: int = Field(ge=1, description="RGB-D frames per scan, at the real sensor resolutions")
    seed: int = Field(description="random seed; the same seed gives byte-identical files")
    detail: float = Field(gt=0, le=200, description="mesh grid cells per metre (triangles grow with its square)")
    invalid_pose: bool = Field(False, description="ScanNet only: one all -inf pose per scan, as in real data")
    export: bool = Field(False, description="ScanNet only: also write SensReader's color/ depth/ pose/ intrinsic/")
    stills: int = Field(2, ge=1, description="ScanNet++ only: fisheye DSLR stills per scene (each costs as much "
                        "to render as an iPhone frame)")
    validation: Optional[NonNegativeInt] = Field(
        None, description="rooms marked validation (the last ones; resplit divides them into val and test), at "
        "most `rooms`; null: every third room from the second on")

    @field_validator("validation")
    @classmethod
    def _within_rooms(cls, value, info):
        rooms = info.data.get("rooms")
        if value is not None and rooms is not None and value > rooms:
            raise ValueError(f"is more than the {rooms} room(s) generated")
        return value


class ProjectConfig(_Strict):
    """``sgprep project``: projecting instance meshes into frames, and the products made from it."""

    engine: Literal["zbuffer", "embree"] = Field(description="projection engine (zbuffer is the faster one here)")
    resolution: Optional[tuple[Side, Side]] = Field(
        description=f"(width, height) to project at, each at most {MAX_SIDE}, intrinsics scaled about pixel "
        "centres; null = native")
    frame_step: int = Field(ge=1, description="project every n-th frame")
    patch_grid: tuple[PositiveInt, PositiveInt] = Field(description="(rows, cols) of the patch grid, in the stored orientation")
    patch_rule: Literal["sgprep", "vlsg"] = Field(description="patch label rule (docs/products.md)")
    face_rule: Literal["majority", "first"] = Field(
        "majority", description="a triangle's label: the majority of its vertices' ids, else its first vertex's "
        "(sgprep), or always its first vertex's (SceneGraphLoc's and the ScanNet++ toolbox's)")
    patch_threshold: float = Field(ge=0, lt=1, description="winning share of the patch area needed (strict >)")
    top_k: int = Field(ge=1, description="frames kept per object, most visible pixels first")
    min_pixels: int = Field(ge=1, description="a frame counts as a view of an object from this many pixels")
    min_visibility: float = Field(ge=0, le=1, description="… and from this visibility fraction")
    crop_levels: int = Field(ge=1, description="multi-level crop boxes per view (level 0 = tight box)")
    crop_expansion: float = Field(ge=0, description="each level grows each side by int(expansion·w|h)")
    visibility_scale: float = Field(gt=0, le=1, description="resolution factor of the occlusion-aware visibility pass")
    depth_tolerance_m: float = Field(gt=0, description="pose QA: rendered vs sensor depth agree within this")
    save_id_maps: bool = Field(description="also store lossless per-pixel id maps (16-bit PNG) in table id_maps")


class GraphsConfig(_Strict):
    """``sgprep graphs``: one 3D scene graph per scan."""

    source: Literal["annotations", "sgfusion"] = Field(
        description="annotations (3RScan/3DSSG, ScanNet GT) or SceneGraphFusion predictions in <scan>/scene_graph_fusion/")
    min_points: int = Field(ge=1, description="objects with fewer mesh vertices get no node")
    resolutions: tuple[PositiveInt, ...] = Field(description="points per node, sampled by FPS cascaded from the largest")
    seed: int = Field(description="seed of the FPS starts and of padding; same seed → identical shards")
    predicate_map: Optional[Path] = Field(description="JSON {predicate: coarse predicate} adding coarse ids; null = none")
    close_by_m: float = Field(gt=0, description="ScanNet relation extractor: 'close by' below this gap (metres)")
    contact_m: float = Field(gt=0, description="ScanNet relation extractor: support / wall contact tolerance (metres)")


class FeaturesConfig(_Strict):
    """``sgprep features``: frozen DINOv2 patch tokens per frame and object embeddings (docs/features.md)."""

    backbone: Literal["vits14", "vitb14", "vitl14", "vitg14"] = Field(description="DINOv2 ViT size (/14 patches)")
    weights: Optional[Path] = Field(None, description="checkpoint: the official .pth, or a timm/HF .safetensors; "
                                    "null: the torch-hub / HF cache (never downloaded)")
    block: Optional[int] = Field(description="0-based block whose facet is read; null: 31 for vitg14 (the "
                                 "original's), else the block at the same relative depth, int(depth·31/40)")
    facet: Literal["value", "key", "query", "token"] = Field(
        description="what of the block: its attention value/key/query projection, or its output token")
    resize: tuple[PositiveInt, PositiveInt] = Field(
        description="(width, height) frames are resized to (bicubic), stored orientation; multiples of 14")
    upright: bool = Field(description="feed sideways frames (3RScan) to the model turned 90° clockwise, as the original")
    mean: tuple[float, float, float] = Field(description="RGB mean subtracted from [0, 1] pixels")
    std: tuple[float, float, float] = Field(description="RGB standard deviation divided by")
    drop_cls: bool = Field(description="patch_tokens keep only the patch tokens (no CLS)")
    l2_norm: bool = Field(description="L2-normalise every token (before the level mean of objects)")
    crop_size: int = Field(ge=1, le=MAX_CROP, description="object crops are resized to crop_size × crop_size "
                           f"(bicubic), at most {MAX_CROP}")
    keep_levels: bool = Field(description="object_embeddings also keep each crop level's CLS token")
    dtype: Literal["float16", "float32"] = Field(description="storage type of the tokens (whatever the precision)")
    device: Literal["auto", "cpu", "cuda"] = Field(description="auto: CUDA when available")
    batch_size: Optional[PositiveInt] = Field(description="images per forward pass; null: 16 on CPU, 64 on CUDA")
    precision: Optional[Literal["auto", "float32", "tf32", "bfloat16", "float16"]] = Field(
        None, description="compute precision: float32 (exact), tf32, bfloat16, float16, or auto (measured on the "
        "weights and the first scan: the fastest mode whose worst token cosine vs float32 is at least min_cosine); "
        "null: float32 on CPU, auto on CUDA")
    min_cosine: float = Field(0.999, gt=0, le=1, description="auto precision: the worst token cosine vs float32 a "
                              "faster mode must keep")


class Config(_Strict):
    """Everything one dataset's run needs."""

    dataset: Dataset = Field(description="which dataset layout the root holds")
    root: Path = Field(description="dataset root (3RScan: folder with 3RScan.json; ScanNet: folder with scans/)")
    out: Path = Field(description="output root: shards go to OUT/<dataset>/<table>/, the manifest to OUT/manifest.json")
    split: Literal["train", "val", "test", "all"] = Field(description="which split's scans to process")
    split_scheme: str = Field(description="'resplit', 'official', or a folder with train/val/test.txt")
    jobs: int = Field(ge=1, description="scans processed in parallel (loky processes; dask/ray: local workers)")
    executor: Literal["local", "dask", "ray"] = Field(
        "local", description="who runs the scans: this machine (loky), a Dask cluster or a Ray cluster")
    address: Optional[str] = Field(
        None, description="cluster to join: a Dask scheduler (tcp://host:8786) or Ray (ray://host:10001, auto); "
        "null starts a local one with `jobs` workers")
    workers_warn_s: float = Field(
        60.0, gt=0, description="dask: say so when the cluster has had no worker for this long (they died, or "
        "none joined yet)")
    workers_fail_s: float = Field(
        600.0, gt=0, description="dask: end the run (exit 2; a rerun keeps the scans done) after this long "
        "without a worker")
    verify_inputs: bool = Field(
        False, description="resume by a content hash of every input file (read once per scan) rather than its "
        "size and modification time: for inputs edited in place by tools that restore the mtime")
    sample: SampleConfig
    project: ProjectConfig
    graphs: GraphsConfig
    features: FeaturesConfig


def flag_name(key: str) -> str:
    """The command-line flag of a dotted config key: ``project.save_id_maps`` → ``--save-id-maps``."""
    return "--" + key.rpartition(".")[2].replace("_", "-")


def from_flags(model: type[BaseModel], **values) -> BaseModel:
    """``model(**values)`` from a command's own flags, its bounds declared once on its fields: a value
    outside them is one line naming the flag (:func:`flag_name`), never an error deep in the run."""
    try:
        return model(**values)
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(x) for x in first["loc"])
        raise DataError(flag_name(field), f"is {values.get(field)!r}: {first['msg'].lower()}", "see --help") from None


#: bounds of a config document: a config is a few kB; aliases may not expand it past this many values
MAX_CONFIG_BYTES = 1 << 20
MAX_CONFIG_VALUES = 100_000


def _read_yaml(source, where: str) -> dict:
    text = source.read_bytes()[:MAX_CONFIG_BYTES + 1]
    if len(text) > MAX_CONFIG_BYTES:
        raise DataError(where, f"is over {MAX_CONFIG_BYTES >> 20} MiB, not a config", "pass the YAML config file")
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise DataError(where, f"is not valid YAML ({err})", "fix the file") from None
    except RecursionError:
        raise DataError(where, "is nested too deeply to be a config", "fix the file") from None
    _bounded(data, where)
    if not isinstance(data, dict):
        raise DataError(where, "is not a mapping of config fields", "see `sgprep config --dataset D` for the layout")
    return data


def _bounded(data, where: str) -> None:
    """Refuse a document whose values, aliases expanded, exceed :data:`MAX_CONFIG_VALUES` (a "billion
    laughs" bomb is a few hundred bytes that every later step would expand). Counts without expanding."""
    todo, left = [data], MAX_CONFIG_VALUES
    while todo:
        left -= 1
        if left < 0:
            raise DataError(where, f"expands to over {MAX_CONFIG_VALUES} values (YAML aliases)",
                            "write the config without aliases (`sgprep config` prints a plain one)")
        node = todo.pop()
        todo += [*node.keys(), *node.values()] if isinstance(node, dict) else node if isinstance(node, list) else []


def _merge(base: dict, over: dict) -> dict:
    """``over`` laid over ``base``: nested sections merge field by field."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def _put(data: dict, key: str, value) -> None:
    *parents, leaf = key.split(".")
    node = data
    for p in parents:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise DataError(f"config field '{p}'", "is not a section", f"'{key}' names no field")
    node[leaf] = value


def parse_sets(items) -> dict[str, object]:
    """``--set KEY=VALUE`` items → {dotted key: value}; values are read as YAML (``5``, ``null``,
    ``[480, 270]``, ``true``)."""
    out = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise DataError(f"--set {item}", "is not KEY=VALUE", "e.g. --set project.top_k=5")
        try:
            out[key.strip()] = yaml.safe_load(text)
        except (yaml.YAMLError, RecursionError):
            raise DataError(f"--set {item}", "has a value that is not valid YAML", "quote it") from None
        _bounded(out[key.strip()], f"--set {item}")
    return out


def load_config(dataset: str, path: str | Path | None = None, sets: dict | None = None, *,
                recorded: dict | None = None, **overrides) -> Config:
    """Validated config of ``dataset``: the bundled ``configs/<dataset>.yaml``, then ``recorded``
    (what OUT's manifest records, nested like the config), then ``path`` (a full or partial YAML,
    merged over it field by field), then ``sets`` (``--set`` pairs, from :func:`parse_sets`), then
    ``overrides`` (the commands' own flags).

    ``sets`` and ``overrides`` use dotted names for nested fields (``{"sample.seed": 3}``); ``None``
    override values are ignored. A bad value is reported against where it came from: the flag,
    the ``--set`` pair, or the file.
    """
    if dataset not in DATASETS:
        raise DataError(str(path or "--dataset"), f"unknown dataset '{dataset}'", f"use one of {', '.join(DATASETS)}")
    bundled = f"configs/{dataset}.yaml"
    data = _read_yaml(resources.files("sgprep.configs") / f"{dataset}.yaml", bundled)
    origin: dict[str, str] = {}  # dotted key → where its value came from, for error messages
    if recorded:
        data = _merge(data, recorded)
        origin.update({k: "OUT/manifest.json" for k in _keys(recorded)})
    if path is not None:
        source = Path(path)
        if not source.is_file():
            raise DataError(source, "is missing", "pass --config an existing YAML file")
        given = _read_yaml(source, str(path))
        if given.get("dataset", dataset) != dataset:
            raise DataError(path, f"is a '{given['dataset']}' config, not '{dataset}'", "pass the matching --config")
        data = _merge(data, given)
        origin.update({k: str(path) for k in _keys(given)})
    for key, value in (sets or {}).items():
        _put(data, key, value)
        origin[key] = f"--set {key}={value}"
    for key, value in overrides.items():
        if value is not None:
            _put(data, key, value)
            origin[key] = flag_name(key)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        first["msg"] = first["msg"].removeprefix("Value error, ")  # a validator's own words
        field = ".".join(str(x) for x in first["loc"])
        key = next((k for k in sorted(origin, key=len, reverse=True) if (field + ".").startswith(k + ".")), None)
        where = origin.get(key, bundled)
        if where.startswith("--"):  # the value came from the command line: name the flag, not a file
            raise DataError(where, f"{first['msg']} (config field '{field}')", "see --help and `sgprep config`") from None
        raise DataError(where, f"field '{field}': {first['msg']}", "see `sgprep config` and sgprep/config.py") from None


def _keys(data: dict, prefix: str = "") -> list[str]:
    """The dotted keys of the leaves of a nested mapping."""
    out = []
    for key, value in data.items():
        name = f"{prefix}{key}"
        out += _keys(value, name + ".") if isinstance(value, dict) and value else [name]
    return out
