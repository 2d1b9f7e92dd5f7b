"""Synthetic 3RScan(+3DSSG), ScanNet and ScanNet++ datasets in the exact on-disk layouts, rendered from their meshes.

Real scans cannot be redistributed, so sgprep tests everything on data it generates itself:
rooms of box-built furniture with plausible labels, attributes and relationships, rescans with
known changes, and RGB-D frames raycast from the mesh so images agree with the geometry.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from sgprep.config import SampleConfig
from sgprep.datasets import lookup
from sgprep.sample.rscan import write_rscan
from sgprep.sample.scannet import write_scannet
from sgprep.sample.scannetpp import write_scannetpp

#: Dataset name → writer of a sample from its ``sample`` config section.
WRITERS: dict[str, Callable] = {
    "3rscan": lambda out, c, on_frame: write_rscan(out, c.rooms, c.rescans, c.frames, c.seed, c.detail,
                                                   on_frame=on_frame, validation=c.validation),
    "scannet": lambda out, c, on_frame: write_scannet(out, c.rooms, c.rescans, c.frames, c.seed, c.detail,
                                                      c.invalid_pose, c.export, on_frame=on_frame,
                                                      validation=c.validation),
    "scannetpp": lambda out, c, on_frame: write_scannetpp(out, c.rooms, c.frames, c.seed, c.detail, on_frame=on_frame,
                                                          validation=c.validation, rescans=c.rescans,
                                                          stills=c.stills),
}
WRITERS["scannetpp-dslr"] = WRITERS["scannetpp"]  # one release holds both cameras


def write_sample(dataset: str, out: str | Path, cfg: SampleConfig, on_frame: Callable[[], None] | None = None) -> list:
    """Write a synthetic ``dataset`` into ``out`` as ``cfg`` describes; returns the scan ids."""
    return lookup(WRITERS, dataset)(out, cfg, on_frame)


__all__ = ["WRITERS", "write_rscan", "write_sample", "write_scannet", "write_scannetpp"]
