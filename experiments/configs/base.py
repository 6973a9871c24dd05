"""The base pretraining config: every field, what it means and its default.

Every model config (tiny.py, small.py, world_cpu.py, p3sim_7b_v5e256.py) starts from
`get_config()` here and restates only what its size and machine change, so what a config
does not say comes from this documented file, never from another size. The defaults are the
paper's recipe (docs/design.md): Psi-7B's architecture and optimiser, the 256 px sequence of
4096 tokens with the 8192-token final phase, FSDP over every device. Running this file as it
stands needs a TPU pod; the CPU configs restate the size, the batch and the schedule.

    from experiments.configs import base
    c = base.get_config()
    base.set_sequence(c, image_size=128, length=1024, codebook_size=1000)  # + the vocabulary
    c.model.update(d_model=128, num_layers=2, ...)

The `sequence` and `data` sections are built by data_pipeline/config_sections.py (through
common_sequence.py), which documents their fields; the loader-side fields added here are
documented below.
"""

from __future__ import annotations

from ml_collections import ConfigDict

from experiments.configs import common_sequence as cs


def set_sequence(c: ConfigDict, **sequence_kwargs) -> None:
  """Replace c.sequence (common_sequence.sequence_config(**sequence_kwargs)) and the model
  fields that follow from it, the vocabulary size and the number of token types."""
  c.sequence = cs.sequence_config(**sequence_kwargs)
  c.model.vocab_size, c.model.num_token_types = cs.vocab_fields(c.sequence)


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.seed = 0  # parameter initialisation (the data has its own seed, data.seed)

  # The model's language: resolution, patch size, sequence length, frame slots, codes per
  # patch and codebook per modality (data_pipeline/config_sections.py). The paper's: 256 px,
  # 16 px patches, 4096 tokens, FSQ codebooks of 64000.
  c.sequence = cs.sequence_config()

  # The loader (data_pipeline/config_sections.py documents the recipe fields: store, seed,
  # global_batch, epochs, flow gaps, worker processes, modes, regimes).
  c.data = cs.data_config(store="gs://YOUR_BUCKET/p3sim/store", global_batch=512)
  c.data.update(
    dict(
      # "pipeline": data_pipeline's grain loader over the token store at data.store;
      # "synthetic_tokens": p3sim_jax.train.synthetic_tokens (a stand-in, no store needed).
      source="pipeline",
      # Sequence-length curriculum: sequence.length, then final_seq_len tokens for the last
      # final_seq_len_steps steps of the schedule (0: one length throughout).
      final_seq_len=8192,
      final_seq_len_steps=20_000,
      # data.source="synthetic_tokens" only: patch grid per frame, frames, codebook size.
      synthetic=dict(grid=4, frames=3, codebook=64),
    )
  )

  # Psi (p3sim_jax/model/config.py, PsiConfig, validates these).
  c.model = ConfigDict(
    dict(
      vocab_size=0,  # set by set_sequence() from the sequence section (padded vocabulary)
      num_token_types=0,  # likewise: token types (modalities x roles) the input embeds
      d_model=4096,  # residual width
      num_layers=28,
      num_heads=32,
      num_kv_heads=None,  # None: multi-head; fewer than num_heads: grouped-query attention
      head_dim=128,
      mlp_dim=11008,  # hidden width of the MLP
      mlp_type="swiglu",  # "swiglu" (3 matrices) or "gelu" (2)
      rope_sections=None,  # rotary dims per (x, y, t, c) coordinate; None: equal split
      rope_theta=10_000.0,  # rotary base wavelength
      coord_scale=(16.0, 16.0, 4.0, 11.0),  # (x, y, t, c) are divided by these before embedding
      norm_eps=1e-6,  # RMSNorm epsilon
      init_std=0.02,  # std of the normal initialisers
      compute_dtype="bfloat16",  # activations and matmul inputs
      param_dtype="float32",  # parameters and optimiser state
      remat="full",  # "full" (recompute each layer in the backward pass), "save_projections", "none"
      scan_layers=True,  # one scanned layer (fast compile) rather than num_layers unrolled ones
      attention="auto",  # "auto" (splash on TPU, else by platform), "xla", "splash", "chunked", "blockwise"
      attention_chunk=256,  # query/key block of the "chunked" and "blockwise" paths
      splash_block=512,  # q/kv block of the TPU splash kernel
    )
  )
  set_sequence(c)  # the vocabulary of the default sequence

  # Device mesh (p3sim_jax/parallel/): sizes of the (data, fsdp, tensor) axes, one of
  # them -1 (all remaining devices). logical_axis_rules maps each logical axis name the model
  # uses to mesh axes (None: replicated); the default shards every weight over "fsdp" along
  # its embed dimension (ZeRO-3) and the batch over (data, fsdp).
  c.mesh = ConfigDict(dict(data=1, fsdp=-1, tensor=1, logical_axis_rules=_default_rules()))

  c.train = ConfigDict(
    dict(
      steps=1_500_000,  # stop after this step (a later run with a larger value continues)
      microbatches=1,  # gradient accumulation: the global batch in this many sequential pieces
      final_microbatches=0,  # microbatches in the final_seq_len phase (0: same as microbatches)
      z_loss=1e-4,  # weight of the log-partition penalty (PaLM's z-loss)
      ce_chunk=512,  # tokens per chunk of the chunked cross entropy (never the full B x L x V logits)
      log_every=50,  # steps between metric rows (metrics.jsonl, TensorBoard, the loss PNG)
      # MFU denominator (p3sim_jax/train/chips.py): "auto" looks the devices' kind up in the
      # chip table (a CPU is measured in place), a table name picks an entry, "none" turns
      # MFU logging off. peak_flops_per_device > 0 overrides it (FLOP/s of one device).
      chip="auto",
      peak_flops_per_device=0.0,
    )
  )

  # Learning rate (p3sim_jax/train/schedule.py): warmup-stable-decay. Linear warmup from
  # init_lr over warmup_steps, peak_lr until total_steps - decay_steps, then `decay`
  # ("linear" or "cosine") to final_lr at total_steps. Set by the schedule alone, so stopping
  # (train.steps) and resuming change nothing.
  c.schedule = ConfigDict(
    dict(
      peak_lr=3e-4,
      init_lr=0.0,
      final_lr=0.0,
      total_steps=1_500_000,
      warmup_steps=5_000,
      decay_steps=100_000,
      decay="linear",
    )
  )
  # AdamW (p3sim_jax/train/optimizer.py); weight decay skips norms and biases; global-norm clip.
  c.optimizer = ConfigDict(dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.1, grad_clip=1.0))
  # Orbax checkpoints in WORKDIR/checkpoints: every `every` steps and at the end, the newest
  # `keep` kept, written in the background when async_save.
  c.checkpoint = ConfigDict(dict(every=1000, keep=3, async_save=True))
  # Held-out loss every `every` steps on `batches` fixed batches of a token store built from
  # clips never trained on (experiments.preprocess on held-out seeds); "" or every=0: off.
  c.heldout = ConfigDict(dict(store="", every=0, batches=2, seed=1))
  # experiments.plan (ahead-of-time compile for a TPU topology): the topology, the HBM per
  # chip the plan is checked against, the peak FLOP/s of one chip (0.0: from the chip table
  # by the topology's device kind) and the MFU the projected step time assumes.
  c.plan = ConfigDict(
    dict(topology="v5e:16x16", hbm_bytes=int(15.75 * 2**30), peak_flops_per_device=0.0, projected_mfu=0.5)
  )
  return c


def _default_rules() -> dict:
  from p3sim_jax.parallel.rules import RULES

  return dict(RULES)
