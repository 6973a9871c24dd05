"""Model configs over experiments/configs/base.py: the same resolved values as before the base
existed (tests/golden/model_configs_before_base.json, written from the configs that inherited
from tiny.py), except for the listed, intended changes; the MFU chip table; logical-axis rules
from the config."""

import json
import os

import pytest

from experiments import cli
from p3sim_jax import parallel
from p3sim_jax.train import chips

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden", "model_configs_before_base.json")
CONFIGS = (
  "tiny",
  "small",
  "world_cpu:s",
  "world_cpu:m",
  "world_cpu:l",
  "world_cpu:gpu",
  "p3sim_7b_v5e256",
  "quickstart",
)

# Intended changes, field -> value in every config now. The MFU denominators were hard-coded
# figures; they now come from the chip table (p3sim_jax/train/chips.py) by device kind, which
# gives the same figure on the chips the configs were written for (checked below), and a CPU
# is measured instead of assuming one laptop's 900 GFLOP/s.
INTENDED = {
  "train.chip": "auto",
  "train.peak_flops_per_device": 0.0,
  "plan.peak_flops_per_device": 0.0,
  # The rules every config used (sharding.RULES), now a field a config can change.
  "mesh.logical_axis_rules": {name: (list(t) if isinstance(t, tuple) else t) for name, t in parallel.RULES},
}
# The 7B now has the stand-in source's settings too (read only with data.source="synthetic_tokens").
# Every config has data.rgb_evidence (Gamma's rendered target RGB in the training sequences);
# the world_cpu recipe (and the quickstart built on it) turns it on for its simulator modes.
# Every config has data.flow_reference (geometry/flow_reference.py): the paper's image flow, except
# the world_cpu recipe (and the quickstart), whose flow codes are relative to a still world.
_RULE = {"data.rgb_gap_px": 1, "data.rgb_depth_jump": 0.0, "data.flow_reference": "image"}
_RGB_EVIDENCE = {
  **_RULE,
  "data.flow_reference": "static",
  "data.rgb_evidence": True,
  "data.modes.sim_step.rgb_evidence": [0, 1],
  "data.modes.anchor_step.rgb_evidence": [1, 2],
}
ADDED = {
  "p3sim_7b_v5e256": {"data.synthetic": {"codebook": 64, "frames": 3, "grid": 4}, "data.rgb_evidence": False, **_RULE},
  **{spec: {"data.rgb_evidence": False, **_RULE} for spec in ("tiny", "small")},
  **{spec: _RGB_EVIDENCE for spec in ("world_cpu:s", "world_cpu:m", "world_cpu:l", "world_cpu:gpu", "quickstart")},
}


def _resolved(spec: str) -> dict:
  name, _, arg = spec.partition(":")
  return json.loads(cli.load_config_file(cli.config_path(name) + (f":{arg}" if arg else "")).to_json_best_effort())


def _flat(d: dict, prefix="") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, dict) and f"{prefix}{k}" not in INTENDED and f"{prefix}{k}" != "data.synthetic":
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[f"{prefix}{k}"] = v
  return out


@pytest.fixture(scope="module")
def before():
  with open(GOLDEN) as f:
    return json.load(f)


@pytest.mark.parametrize("spec", CONFIGS)
def test_configs_resolve_as_before_except_the_intended_changes(spec, before):
  now, was = _flat(_resolved(spec)), _flat(before[spec])
  expected = dict(was, **INTENDED, **ADDED.get(spec, {}))
  assert sorted(now) == sorted(expected)
  diff = {k: (expected[k], now[k]) for k in now if now[k] != expected[k]}
  assert not diff, f"{spec}: fields that changed unintentionally (expected, now): {diff}"


def test_the_chip_table_gives_the_figures_the_configs_hard_coded(before):
  # v5e (the 7B's plan and train figure), H100 SXM (world_cpu:gpu), the 7B plan's topology.
  assert chips.peak_flops_per_device("TPU v5 lite") == before["p3sim_7b_v5e256"]["train"]["peak_flops_per_device"]
  assert chips.peak_flops_per_device("TPU v5 lite") == before["p3sim_7b_v5e256"]["plan"]["peak_flops_per_device"]
  assert (
    chips.peak_flops_per_device("NVIDIA H100 80GB HBM3") == before["world_cpu:gpu"]["train"]["peak_flops_per_device"]
  )
  kinds = {
    "TPU v4": "tpu_v4",
    "TPU v5 lite": "tpu_v5e",
    "TPU v5": "tpu_v5p",
    "TPU v5p": "tpu_v5p",
    "TPU v6 lite": "tpu_v6e",
    "NVIDIA H100 80GB HBM3": "h100",
    "NVIDIA H100 PCIe": "h100_pcie",
    "NVIDIA H200": "h200",
    "NVIDIA A100-SXM4-80GB": "a100",
    "cpu": "cpu",
    "Some New Accelerator": None,
  }
  assert {k: chips.chip_name(k) for k in kinds} == kinds


def test_peak_overrides_off_switch_and_bad_names():
  assert chips.peak_flops_per_device("Some New Accelerator") == 0.0  # unknown: no MFU, no guess
  assert chips.peak_flops_per_device("TPU v4", override=1e12) == 1e12
  assert chips.peak_flops_per_device("TPU v4", chip="none") == 0.0
  assert chips.peak_flops_per_device("Some New Accelerator", chip="h200") == 989e12
  with pytest.raises(ValueError, match="not in the chip table"):
    chips.peak_flops_per_device("cpu", chip="v5e")


def test_a_cpu_is_measured_on_its_simulated_devices(monkeypatch):
  assert chips.peak_flops_per_device("cpu", local_devices=2) > 1e8  # GFLOP/s, whatever the machine
  seen = []
  monkeypatch.setattr(chips, "host_matmul_peak", lambda n: seen.append(n) or 1e9)
  assert chips.peak_flops_per_device("cpu", local_devices=8) == 1e9 and seen == [8]


def _tiny(**rules):
  c = cli.load_config_file(cli.config_path("tiny"))
  with c.unlocked():
    c.mesh.logical_axis_rules.update(rules)
  return c


def test_logical_axis_rules_come_from_the_config():
  import jax

  from p3sim_jax.train.state import build

  mesh = parallel.make_mesh(dict(data=1, fsdp=-1, tensor=1), jax.devices()[:8])
  default = build(_tiny(), mesh)
  assert dict(default.rules) == dict(parallel.RULES)

  def fsdp_sharded(setup):
    specs = jax.tree.leaves(setup.state_specs["params"], is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec))
    return sum("fsdp" in tuple(s) for s in specs), len(specs)

  sharded, total = fsdp_sharded(default)
  assert sharded >= total // 2  # every weight matrix over fsdp (norms replicated)
  # Weights replicated (embed -> None): no parameter is split over "fsdp" any more.
  replicated = build(_tiny(embed=None), mesh)
  assert dict(replicated.rules)["embed"] is None
  assert fsdp_sharded(replicated) == (0, total)


def test_bad_logical_axis_rules_fail_naming_the_rule():
  with pytest.raises(parallel.ShardingConfigError, match="embed.*not mesh axes"):
    parallel.rules_from_config(_tiny(embed="model"))
  with pytest.raises(parallel.ShardingConfigError, match="'embd' is not a logical axis name"):
    parallel.rules_from_config(_tiny(embd="fsdp"))
