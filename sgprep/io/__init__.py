"""File formats only: PLY, OBJ, images (JPEG/PNG/PGM), ScanNet ``.sens`` and small text formats.

Nothing here knows a dataset's layout; the readers in :mod:`sgprep.datasets` combine these.
"""
