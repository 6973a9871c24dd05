"""CPU-sized sequences: 128 px (8x8 patches a frame), 1024 tokens, a small codebook.

python -m experiments.preprocess --config experiments/configs/data_cpu.py --clips DIR --out STORE
"""

from experiments.configs import common_sequence as cs


def get_config():
  c = cs.get_config()
  c.sequence = cs.sequence_config(image_size=128, length=1024, codebook_size=1000)
  c.data = cs.data_config(store="runs/quickstart/store", global_batch=16)
  return c
