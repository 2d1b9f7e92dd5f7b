"""Storage and running: the schema of every table, Parquet shards, the run manifest, and the
runner that executes a stage's per-scan function over a dataset.
"""
