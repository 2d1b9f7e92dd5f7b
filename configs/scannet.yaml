# sgprep defaults for ScanNet v2. Fields are documented in sgprep/config.py;
# CLI flags override them, and `--config FILE` replaces this file.
dataset: scannet
root: sample_data/scannet
sample:
  rooms: 2
  rescans: 1
  frames: 10
  seed: 0
  detail: 2.5
  invalid_pose: false
  export: false
