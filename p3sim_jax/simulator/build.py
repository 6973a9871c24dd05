"""Build a Simulator from files: a pretraining workdir (orbax checkpoints of Psi) and codecs.

    sim, step = build_simulator(rollout_config, make_reference=ReferenceCodec)   # what entry points call
    mesh, rules = sampler_mesh(rollout_config)                                  # the mesh it samples on
    mesh = device_mesh()                                                       # the same from a mesh config
    model, step = load_psi(pretrain_config, "runs/tiny", mesh=mesh)            # latest checkpoint, params only
    codecs = load_codecs({"rgb": "runs/hlq_rgb/codec", ...}, seq_cfg, make_reference=...)
    model = random_psi(config.model, vocab)                                    # benchmarks: random weights

`pretrain_config` is the run's --config (experiments/configs/tiny.py etc.): its `model`
block rebuilds Psi, its mesh block gives the parameters' logical-axis rules. Loading restores
the checkpoint's parameters alone: no optimizer or schedule is built and the Adam moments
are never read (they are twice the parameters' bytes; a serving host need not hold them).
p3sim_jax never imports data_pipeline, so the training-free reference codec is passed in
(`make_reference(modality, n_codes, codebook_size, patch)`) by the entry point.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Mapping

import jax
from flax import nnx

log = logging.getLogger(__name__)

# The sampler's (data, fsdp, tensor) mesh over this process's devices (one -1: the rest).
# Rows (items x futures) split over data x fsdp. The default replicates Psi on every device
# and splits rows over all of them: no gather of parameters per decode step. A model too
# large for one device shards its parameters instead (fsdp=-1, data=1), as in training.
DEFAULT_SAMPLER_MESH = {"data": -1, "fsdp": 1, "tensor": 1}


def _checkpoints(workdir: str) -> str:
  directory = os.path.join(workdir, "checkpoints")
  return directory if "://" in directory else os.path.abspath(directory)


def latest_step(workdir: str) -> int | None:
  """The newest checkpoint step in WORKDIR/checkpoints (None: there is none)."""
  import orbax.checkpoint as ocp

  directory = _checkpoints(workdir)
  if "://" not in directory and not os.path.isdir(directory):
    return None
  with ocp.CheckpointManager(directory) as mngr:
    return mngr.latest_step()


def abstract_psi(pretrain_config, mesh, rules=None):
  """(PsiConfig, graphdef, params' shardings as a pure dict) of the config's Psi on `mesh`
  under `rules` (default: the config's): what a restore or an ahead-of-time compile needs,
  without materialising a parameter."""
  from p3sim_jax import parallel
  from p3sim_jax.model import Psi, PsiConfig

  rules = parallel.rules_from_config(pretrain_config) if rules is None else tuple(rules)
  model_cfg = PsiConfig.from_config(pretrain_config.model)
  parallel.check_model(model_cfg, mesh)
  graphdef, abstract = nnx.split(nnx.eval_shape(lambda: Psi(model_cfg, rngs=nnx.Rngs(0))))
  specs = parallel.param_specs(abstract, mesh, rules)
  shapes = nnx.to_pure_dict(abstract)
  parallel.check_divisible(shapes, specs, mesh)
  shardings = parallel.to_shardings(specs, mesh)
  params = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), shapes, shardings)
  return model_cfg, graphdef, params


def load_psi(pretrain_config, workdir: str, step: int | None = None, *, mesh=None, rules=None):
  """(Psi with the checkpoint's parameters, step). step None/0: the latest in WORKDIR/checkpoints.
  mesh/rules: where the parameters are restored (default: one device, the config's rules)."""
  import orbax.checkpoint as ocp

  from p3sim_jax import parallel
  from p3sim_jax.train import run_config

  directory = _checkpoints(workdir)
  if "://" not in directory and not os.path.isdir(directory):
    raise FileNotFoundError(
      f"no checkpoints under {directory!r}: train first (python -m experiments.pretrain "
      f"--workdir {workdir}) or point the config's workdir at a pretraining run"
    )
  run_config.check_same_model(workdir, pretrain_config.model, "the rollout's config.pretrain")
  # One device is enough at rollout time; orbax reshards the saved arrays onto it.
  mesh = mesh or parallel.make_mesh(dict(data=1, fsdp=1, tensor=1), devices=jax.devices()[:1])
  model_cfg, graphdef, params = abstract_psi(pretrain_config, mesh, rules)
  # The train state's "params" subtree of the Checkpointer's "state" item (p3sim_jax/train/
  # checkpoint.py); partial_restore leaves its step and optimizer state unread.
  item = {"params": params}
  restore = ocp.args.PyTreeRestore(
    item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item), partial_restore=True
  )
  with ocp.CheckpointManager(directory) as mngr:
    steps = mngr.all_steps()
    if not steps:
      raise FileNotFoundError(f"{directory!r} holds no checkpoint")
    step = int(step) if step else max(steps)
    if step not in steps:
      raise ValueError(f"checkpoint step {step} not in {directory!r} (has {sorted(steps)})")
    restored = mngr.restore(step, args=ocp.args.Composite(state=restore))
  model = nnx.merge(graphdef, restored["state"]["params"])
  log.info("Psi: step %d from %s (%.1fM parameters)", step, directory, model_cfg.param_count() / 1e6)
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


def device_mesh(mesh_cfg=None):
  """The sampler's (data, fsdp, tensor) mesh over this process's devices (DEFAULT_SAMPLER_MESH
  when None); a mesh without -1 may use fewer of them (data=1: one)."""
  from p3sim_jax import parallel

  mesh_cfg = mesh_cfg or DEFAULT_SAMPLER_MESH
  devices = jax.local_devices()
  sizes = [int(mesh_cfg[a]) for a in parallel.MESH_AXES]
  if -1 not in sizes and 0 < math.prod(sizes) <= len(devices):
    devices = devices[: math.prod(sizes)]
  return parallel.make_mesh(mesh_cfg, devices)


def sampler_mesh(config):
  """(mesh, logical-axis rules) the simulator samples under: `device_mesh` of config.sampler_mesh
  (the default when absent), the pretraining run's (config.pretrain) own rules."""
  from p3sim_jax import parallel

  return device_mesh(config.get("sampler_mesh", None)), parallel.rules_from_config(config.pretrain)


def random_psi(model_config, vocab, seed: int = 0):
  """Psi of a config's `model` block sized to `vocab`, with random weights (seed): what the
  benchmarks sample from (speed does not depend on the weights)."""
  from p3sim_jax.model import PsiConfig, init_psi

  cfg = PsiConfig.from_config(
    dict(model_config.to_dict(), vocab_size=vocab.vocab_size, num_token_types=vocab.num_token_types)
  )
  return init_psi(cfg, seed=seed)


def check_flow_reference(workdir: str, reference: str) -> str:
  """The simulator's flow_reference: the Psi run's data.flow_reference (WORKDIR/config.json; a
  run without the field trained on image flow). "" takes it; another value must equal it, since
  the flow codes mean what Psi learnt."""
  from p3sim_jax.train import run_config

  trained = str(run_config.saved_data_field(workdir, "flow_reference", "image"))
  if reference and trained != reference:
    raise ValueError(
      f"Psi in {workdir!r} was trained with data.flow_reference={trained!r}, but the simulator's flow_reference is "
      f"{reference!r}: its flow codes would be read as another flow (--config.simulator.flow_reference={trained})"
    )
  return trained


def build_simulator(config, *, make_reference: Callable | None = None):
  """(Simulator, checkpoint step) from a rollout config (experiments/configs/rollout.py): Psi
  from config.workdir (config.step, 0 = latest) on the sampler mesh, codecs from config.codecs,
  the simulator from config.simulator."""
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator.config import SimulatorConfig
  from p3sim_jax.simulator.simulator import Simulator

  simulator = dict(config.simulator)
  simulator["flow_reference"] = check_flow_reference(config.workdir, simulator.get("flow_reference") or "")
  sim_cfg = SimulatorConfig.from_config(simulator)
  vocab = Vocabulary.from_config(config.pretrain.sequence)
  codecs = load_codecs(dict(config.codecs), config.pretrain.sequence, make_reference=make_reference)
  mesh, rules = sampler_mesh(config)
  model, step = load_psi(config.pretrain, config.workdir, config.step or None, mesh=mesh, rules=rules)
  return Simulator.from_model(model, vocab, codecs, sim_cfg, mesh=mesh, rules=rules), step
