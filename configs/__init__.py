"""Per-dataset YAML defaults, installed as the package sgprep.configs."""
