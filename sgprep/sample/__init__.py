"""Synthetic 3RScan(+3DSSG) and ScanNet datasets in the exact on-disk layouts, rendered from their meshes.

Real scans cannot be redistributed, so sgprep tests everything on data it generates itself:
rooms of box-built furniture with plausible labels, attributes and relationships, rescans with
known changes, and RGB-D frames raycast from the mesh so images agree with the geometry.
"""

from sgprep.sample.rscan import write_rscan
from sgprep.sample.scannet import write_scannet

__all__ = ["write_rscan", "write_scannet"]
