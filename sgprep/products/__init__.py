"""Per-frame ground truth from projecting the instance mesh into every posed frame: patch labels,
per-object pixels, boxes and visibility, top-K views with crops, pose QA, and the temporal
correspondences of each scan. :mod:`.project` runs them over a dataset as ``sgprep project``.
"""
