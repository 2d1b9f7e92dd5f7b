"""Frozen DINOv2 features (`sgprep features`): backbone, image preparation, the per-scan stage."""
