# sgprep defaults for 3RScan v2 + 3DSSG. Fields are documented in sgprep/config.py;
# CLI flags override them, and `--config FILE` replaces this file.
dataset: 3rscan
root: sample_data/3rscan
sample:
  rooms: 2
  rescans: 2
  frames: 12
  seed: 0
  detail: 2.5
