"""Preprocessing at dataset scale on an existing distributed engine (Ray Data).

`ray_preprocess.preprocess_ray` runs `data_pipeline.preprocess.encode_clip` (the per-clip
work of `experiments.preprocess`) in Ray actors and writes the same tensorstore token store.
Needs the `distributed` extra (ray[data]).
"""
