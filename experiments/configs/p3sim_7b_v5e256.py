"""Psi-7B on a TPU v5e-256 pod, the paper's run (docs/design.md):

  ~7.2B parameters (d 4096, 28 layers, 32 heads of 128, SwiGLU 11008; the vocabulary of
  256 px pointer-value sequences with 64000-code FSQ is ~193K ids, so embedding + untied
  head are 1.6B of it), global batch 512, sequence 4096 then 8192 for the last 20K steps,
  1.5M steps, WSD peak 3e-4 decaying linearly to 0 over the final 100K steps, FSDP over
  all 256 chips, full remat, splash attention, chunked cross entropy.

    python -m experiments.plan --config experiments/configs/p3sim_7b_v5e256.py
    python -m experiments.launch_pod --config experiments/configs/p3sim_7b_v5e256.py \
        --tpu NAME --zone ZONE --workdir gs://BUCKET/runs/psi7b

experiments/configs/base.py holds that recipe (and documents every field); this file names
the model and states what the pod changes.
"""

from ml_collections import ConfigDict

from experiments.configs import base


def get_config() -> ConfigDict:
  c = base.get_config()
  c.model.update(dict(d_model=4096, num_layers=28, num_heads=32, head_dim=128, mlp_dim=11008, mlp_type="swiglu"))
  base.set_sequence(c, image_size=256, length=4096)
  c.data.update(dict(store="gs://YOUR_BUCKET/p3sim/store", global_batch=512, worker_count=4, read_threads=8))
  c.mesh.update(dict(data=1, fsdp=-1, tensor=1))  # FSDP over all 256 chips
  c.train.final_microbatches = 2  # the 8192-token phase in two halves (HBM: experiments.plan)
  c.plan.topology = "v5e:16x16"
  return c
