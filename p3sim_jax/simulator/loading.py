"""Build a Simulator from files: a pretraining workdir (orbax checkpoints of Psi) and codecs.

    model, step = load_psi(pretrain_config, "runs/tiny")        # latest checkpoint
    codecs = load_codecs({"rgb": "runs/hlq_rgb/codec", ...}, seq_cfg, make_reference=...)
    sim = Simulator.from_model(model, Vocabulary.from_config(pretrain_config.sequence), codecs, cfg)

`pretrain_config` is the run's --config (experiments/configs/tiny.py etc.): its `model`
block rebuilds Psi and its optimizer/schedule blocks give the checkpoint's state layout.
p3sim_jax never imports data_pipeline, so the training-free reference codec is passed in
(`make_reference(modality, n_codes, codebook_size, patch)`) by the entry point.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping

import jax
from flax import nnx

log = logging.getLogger(__name__)


def latest_step(workdir: str) -> int | None:
  import orbax.checkpoint as ocp

  directory = os.path.join(workdir, "checkpoints")
  if "://" not in directory and not os.path.isdir(directory):
    return None
  with ocp.CheckpointManager(os.path.abspath(directory) if "://" not in directory else directory) as mngr:
    return mngr.latest_step()


def load_psi(pretrain_config, workdir: str, step: int | None = None, *, mesh=None):
  """(Psi with the checkpoint's parameters, step). step None/0: the latest in WORKDIR/checkpoints."""
  import orbax.checkpoint as ocp

  from p3sim_jax import parallel as sharding_lib
  from p3sim_jax.train import run_config
  from p3sim_jax.train.state import build

  directory = os.path.join(workdir, "checkpoints")
  directory = directory if "://" in directory else os.path.abspath(directory)
  if "://" not in directory and not os.path.isdir(directory):
    raise FileNotFoundError(
      f"no checkpoints under {directory!r}: train first (python -m experiments.pretrain "
      f"--workdir {workdir}) or point the config's workdir at a pretraining run"
    )
  run_config.check_same_model(workdir, pretrain_config.model, "the rollout's config.pretrain")
  # One device is enough at rollout time; orbax reshards the saved arrays onto it.
  mesh = mesh or sharding_lib.make_mesh(dict(data=1, fsdp=1, tensor=1), devices=jax.devices()[:1])
  setup = build(pretrain_config, mesh)
  with ocp.CheckpointManager(directory) as mngr:
    steps = mngr.all_steps()
    if not steps:
      raise FileNotFoundError(f"{directory!r} holds no checkpoint")
    step = int(step) if step else max(steps)
    if step not in steps:
      raise ValueError(f"checkpoint step {step} not in {directory!r} (has {sorted(steps)})")
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(setup.abstract_state())))
  params = restored["state"]["params"]
  model = nnx.merge(setup.graphdef, params)
  log.info("Psi: step %d from %s (%.1fM parameters)", step, directory, setup.model_cfg.param_count() / 1e6)
  return model, step


def load_codecs(specs: Mapping[str, object], seq_cfg, *, make_reference: Callable | None = None) -> dict:
  """{modality: codec dir | "reference" | a codec object | "none"} -> {modality: codec}."""
  from p3sim_jax.tokenizer import load_codec

  out = {}
  for m, spec in specs.items():
    if spec is None or spec == "none" or spec == "":
      continue
    if isinstance(spec, str) and spec == "reference":
      if make_reference is None:
        raise ValueError(
          f"{m} codec 'reference' needs make_reference (the entry point passes "
          f"data_pipeline.reference_codec.ReferenceCodec)"
        )
      if m not in seq_cfg["modalities"]:
        raise ValueError(f"{m} codec: the sequence config has no {m} modality")
      mc = seq_cfg["modalities"][m]
      out[m] = make_reference(m, int(mc["n_codes"]), int(mc["codebook_size"]), int(seq_cfg["patch_size"]))
    elif isinstance(spec, str):
      out[m] = load_codec(spec)
    else:
      out[m] = spec
  return out
