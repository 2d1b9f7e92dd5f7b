# sgprep defaults for ScanNet v2. Fields are documented in sgprep/config.py;
# CLI flags override them, and `--config FILE` replaces this file.
dataset: scannet
root: sample_data/scannet
out: out               # shards in out/scannet/<table>/, manifest out/manifest.json
split: all             # train | val | test | all
split_scheme: resplit  # resplit | official | a folder with train/val/test.txt
jobs: 1                # scans in parallel (each runs its frames on all cores)
executor: local        # local | dask | ray
address: null          # cluster to join (dask tcp://host:8786, ray://host:10001); null: start one
workers_warn_s: 60        # dask: say so after this long without any worker
workers_fail_s: 600       # dask: end the run after this long without any worker
verify_inputs: false   # resume by content hashes of the inputs, not sizes and mtimes (slower)
sample:
  rooms: 2
  rescans: 1
  frames: 10
  seed: 0
  detail: 2.5
  validation: null        # rooms marked validation (the last ones); null: every third from the second
  invalid_pose: false
  export: false
project:
  engine: zbuffer
  resolution: [448, 336]    # as SceneGraphLoc: 14x14 px patches
  frame_step: 1
  patch_grid: [24, 32]
  patch_rule: sgprep
  face_rule: majority      # or first: a triangle's first vertex, as SceneGraphLoc and the ScanNet++ toolbox
  patch_threshold: 0.2
  top_k: 10
  min_pixels: 1
  min_visibility: 0.0
  crop_levels: 3
  crop_expansion: 0.2
  visibility_scale: 0.5
  depth_tolerance_m: 0.05
  save_id_maps: false
graphs:
  source: annotations       # or sgfusion: <scan>/scene_graph_fusion/{inseg.ply,predictions.json}
  min_points: 50
  resolutions: [512, 256, 128, 64]
  seed: 0
  predicate_map: null
  close_by_m: 0.5
  contact_m: 0.05
features:
  backbone: vitg14          # vits14 | vitb14 | vitl14 | vitg14
  weights: null             # .pth / .safetensors; null: torch-hub or HF cache (docs/features.md)
  block: null               # null: 31 for vitg14, else int(depth*31/40)
  facet: value
  resize: [448, 336]   # as SceneGraphLoc: 24x32 tokens of 14 px
  upright: true         # frames are upright already: no effect
  mean: [0.485, 0.456, 0.406]
  std: [0.229, 0.224, 0.225]
  drop_cls: true
  l2_norm: true
  crop_size: 224
  keep_levels: false
  dtype: float16
  device: auto
  batch_size: null      # null: 16 on CPU, 64 on CUDA
