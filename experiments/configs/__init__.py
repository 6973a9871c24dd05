"""Python config files (ml_collections ConfigDict); each defines get_config().

Pretraining configs start from base.py, which documents every field and holds the paper's
recipe, and restate what their size and machine change: tiny.py (CPU, minutes),
world_cpu.py (the reference recipe; sizes s, m, l, gpu), p3sim_7b_v5e256.py (the paper's
run). small.py is tiny.py with a 31M model (the CPU benchmark's).
"""
