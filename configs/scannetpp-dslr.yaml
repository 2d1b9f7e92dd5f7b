# sgprep defaults for ScanNet++ through its DSLR stills (docs/datasets.md, ScanNet++). Fields are documented in sgprep/config.py;
# CLI flags override them, and `--config FILE` replaces this file.
dataset: scannetpp-dslr
root: sample_data/scannetpp  # the same release as scannetpp
out: out               # shards in out/scannetpp/<table>/, manifest out/manifest.json
split: all             # train | val | test | all
split_scheme: resplit  # resplit | official | a folder with train/val/test.txt
jobs: 1                # scans in parallel (each runs its frames on all cores)
executor: local        # local | dask | ray
address: null          # cluster to join (dask tcp://host:8786, ray://host:10001); null: start one
workers_warn_s: 60        # dask: say so after this long without any worker
workers_fail_s: 600       # dask: end the run after this long without any worker
verify_inputs: false   # resume by content hashes of the inputs, not sizes and mtimes (slower)
sample:
  rooms: 6
  rescans: 0              # the release has no rescans: must be 0
  frames: 11              # iPhone frames the JSON lists (the sample is the one of scannetpp)
  seed: 0
  detail: 2.5
  validation: 4           # the last 4 scenes in nvs_sem_val: resplit makes 2 val, 2 test (a row needs 2 scenes)
  invalid_pose: false     # ScanNet only
  export: false           # ScanNet only
  stills: 2               # DSLR stills a scene (1752x1168 fisheye)
project:
  engine: zbuffer
  resolution: [504, 336]    # the DSLR's 1752x1168 is 3:2: 14x14 px patches at 504x336
  frame_step: 1             # stills, not video: every one (a frame's index is its DSC number)
  patch_grid: [24, 36]      # 48.7 px patches at the native 1752x1168, 14x14 at 504x336
  patch_rule: sgprep
  face_rule: majority      # or first: a triangle's first vertex, as SceneGraphLoc and the ScanNet++ toolbox
  patch_threshold: 0.2
  top_k: 10
  min_pixels: 1
  min_visibility: 0.0
  crop_levels: 3
  crop_expansion: 0.2
  visibility_scale: 0.5
  depth_tolerance_m: 0.05  # unused: the DSLR has no depth
  save_id_maps: false
graphs:
  source: annotations       # or sgfusion: <scan>/scene_graph_fusion/{inseg.ply,predictions.json}
  min_points: 50
  resolutions: [512, 256, 128, 64]
  seed: 0
  predicate_map: null
  close_by_m: 0.5           # no annotated relations: derived geometrically, as for ScanNet
  contact_m: 0.05
features:
  backbone: vitg14          # vits14 | vitb14 | vitl14 | vitg14
  weights: null             # .pth / .safetensors; null: torch-hub or HF cache (docs/features.md)
  block: null               # null: 31 for vitg14, else int(depth*31/40)
  facet: value
  resize: [504, 336]   # 24x36 tokens of 14 px, the patch grid
  upright: true         # frames are upright already: no effect
  mean: [0.485, 0.456, 0.406]
  std: [0.229, 0.224, 0.225]
  drop_cls: true
  l2_norm: true
  crop_size: 224
  keep_levels: false
  dtype: float16
  device: auto
  batch_size: 16
