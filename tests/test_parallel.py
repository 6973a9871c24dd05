"""p3sim_jax.parallel: the batch-shard rule, and that the package stands alone."""

import ast
import math
import os
import subprocess
import sys

import jax
import pytest

from p3sim_jax import parallel


@pytest.mark.parametrize("data,fsdp,tensor", [(1, 1, 1), (2, 1, 1), (1, 4, 2), (2, 2, 2), (1, 1, 8)])
def test_batch_shards_are_data_times_fsdp(data, fsdp, tensor):
  mesh = parallel.make_mesh(dict(data=data, fsdp=fsdp, tensor=tensor), jax.devices()[: data * fsdp * tensor])
  assert parallel.batch_shards(mesh) == data * fsdp
  # the rule the default "batch" logical axis follows: a batch splits over the same pieces
  spec = parallel.batch_sharding(mesh).spec
  axes = () if spec[0] is None else ((spec[0],) if isinstance(spec[0], str) else spec[0])
  assert math.prod(mesh.shape[a] for a in axes) == data * fsdp


def test_check_batch_names_the_batch_shards():
  mesh = parallel.make_mesh(dict(data=2, fsdp=2, tensor=2), jax.devices()[:8])
  parallel.check_batch(8, 2, mesh)
  with pytest.raises(parallel.ShardingConfigError, match=r"data\*fsdp = 2\*2 = 4 batch shards"):
    parallel.check_batch(12, 2, mesh)


def test_parallel_imports_nothing_else_of_ours():
  here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "p3sim_jax", "parallel")
  bad = []
  for name in sorted(os.listdir(here)):
    if name.endswith(".py"):
      with open(os.path.join(here, name)) as f:
        tree = ast.parse(f.read())
      for node in ast.walk(tree):
        mods = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        mods += [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
        bad += [f"{name}: {m}" for m in mods if m.startswith("p3sim_jax") and not m.startswith("p3sim_jax.parallel")]
  assert not bad, bad


def test_the_rules_load_without_jax():
  code = "import sys\nfrom p3sim_jax.parallel.rules import RULES, MESH_AXES\nprint('jax' in sys.modules)\n"
  r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.getcwd())
  assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr[-2000:]
