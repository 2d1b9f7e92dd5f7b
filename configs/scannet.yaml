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
project:
  out: out
  engine: zbuffer
  resolution: [448, 336]    # as SceneGraphLoc: 14x14 px patches
  frame_step: 1
  patch_grid: [24, 32]
  patch_rule: sgprep
  patch_threshold: 0.2
  top_k: 10
  min_pixels: 1
  min_visibility: 0.0
  crop_levels: 3
  crop_expansion: 0.2
  visibility_scale: 0.5
  depth_tolerance_m: 0.05
  split: all
  split_scheme: resplit
  save_id_maps: false
  jobs: 1
