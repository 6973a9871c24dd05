"""Train step: sharded == single device, microbatching, loss weights, config checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh

from p3sim_jax import parallel
from p3sim_jax.train.loss import chunked_cross_entropy, reference_cross_entropy, shift_targets
from p3sim_jax.train.state import build
from p3sim_jax.train.step import jit_train_step, make_loss_fn
from p3sim_jax.train.synthetic_tokens import SyntheticTokenSource
from tests.fixtures.psi import micro_batch, micro_config


def _mesh(data, fsdp, tensor):
  n = data * fsdp * tensor
  return Mesh(np.asarray(jax.devices()[:n]).reshape(data, fsdp, tensor), parallel.MESH_AXES)


@pytest.fixture(scope="module")
def single():
  config = micro_config()
  setup = build(config, _mesh(1, 1, 1))
  return config, setup, setup.init_state(0)


def _loss_and_grads(setup, params, batch):
  from p3sim_jax.parallel import logical

  loss_fn = make_loss_fn(setup, z_loss=0.0, ce_chunk=16)
  t, w, ty = shift_targets(batch)
  data = dict(
    tokens=batch["tokens"], positions=batch["positions"], modality=batch["modality"], targets=t, weights=w, types=ty
  )

  @jax.jit
  def f(params, data):
    with logical.axis_rules(setup.mesh, setup.rules):
      (_, sums), g = jax.value_and_grad(loss_fn, has_aux=True)(params, data)
    return sums["nll"] / sums["weight"], jax.tree.map(lambda x: x / sums["weight"], g)

  return f(params, data)


def test_sharded_loss_and_grads_equal_single_device(single):
  config, setup1, state1 = single
  batch = {k: jnp.asarray(v) for k, v in micro_batch(batch=8).items()}
  loss1, g1 = _loss_and_grads(setup1, state1["params"], batch)
  setup8 = build(config, _mesh(2, 2, 2))
  params8 = jax.device_put(jax.device_get(state1["params"]), setup8.state_shardings["params"])
  assert params8["head"].sharding.spec == jax.sharding.PartitionSpec("fsdp", "tensor")
  bs = parallel.batch_sharding(setup8.mesh)
  loss8, g8 = _loss_and_grads(setup8, params8, jax.device_put(batch, bs))
  np.testing.assert_allclose(float(loss8), float(loss1), rtol=1e-5)
  for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g8)):
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-6, rtol=1e-4)


def test_microbatch_accumulation_gives_the_same_update(single):
  config, setup, state = single
  batch = {k: jnp.asarray(v) for k, v in micro_batch(batch=8).items()}
  outs = []
  for m in (1, 4):
    cfg = micro_config(microbatches=m)
    step = jit_train_step(setup, cfg.train, cfg.schedule)
    st = jax.tree.map(jnp.copy, state)
    new, metrics = step(st, batch)
    outs.append((jax.device_get(new["params"]), jax.device_get(metrics)))
  (p1, m1), (p4, m4) = outs
  np.testing.assert_allclose(m4["loss"], m1["loss"], rtol=1e-5)
  np.testing.assert_allclose(m4["grad_norm"], m1["grad_norm"], rtol=1e-4)
  for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p4)):
    np.testing.assert_allclose(b, a, atol=1e-6, rtol=1e-5)


def test_zero_weight_targets_contribute_nothing():
  rng = np.random.default_rng(0)
  b, length, d, v = 2, 16, 8, 32
  h = jnp.asarray(rng.normal(size=(b, length, d)), jnp.float32)
  head = jnp.asarray(rng.normal(size=(d, v)), jnp.float32)
  targets = jnp.asarray(rng.integers(0, v, size=(b, length)))
  weights = jnp.asarray(rng.random((b, length)) < 0.5, jnp.float32)
  types = jnp.zeros((b, length), jnp.int32)
  f = lambda h, t: chunked_cross_entropy(h, head, t, weights, types, 1, chunk=4)["nll"]
  other = jnp.where(weights > 0, targets, (targets + 7) % v)  # change unsupervised targets
  assert float(f(h, other)) == float(f(h, targets))
  grad_h = jax.grad(f)(h, targets)
  assert np.all(np.asarray(grad_h)[np.asarray(weights) == 0] == 0)
  assert np.abs(np.asarray(grad_h)[np.asarray(weights) > 0]).max() > 0
  logits = jnp.einsum("bld,dv->blv", h, head)
  np.testing.assert_allclose(
    float(f(h, targets)) / float(weights.sum()), float(reference_cross_entropy(logits, targets, weights)), rtol=1e-5
  )


def test_synthetic_batches_supervise_values_after_the_first_frame_only():
  src = SyntheticTokenSource(seed=3, global_batch=2, grid=2, frames=3, codebook=16)
  b = src.host_batch(0, 64)
  pointer = b["modality"] == 0
  first_frame = b["positions"][..., 2] == 0
  assert np.all(b["loss_weights"][pointer] == 0)
  assert np.all(b["loss_weights"][first_frame] == 0)
  assert np.all(b["loss_weights"][~pointer & ~first_frame] == 1)
  np.testing.assert_array_equal(src.host_batch(5, 64)["tokens"], src.host_batch(5, 64)["tokens"])


def test_configs_that_cannot_shard_fail_with_the_numbers():
  mesh = _mesh(2, 2, 2)
  with pytest.raises(parallel.ShardingConfigError, match=r"10 sequences.*= 4 batch shards"):
    parallel.check_batch(20, 2, mesh)
  with pytest.raises(parallel.ShardingConfigError, match="not divisible by microbatches=5"):
    parallel.check_batch(24, 5, mesh)
  with pytest.raises(parallel.ShardingConfigError, match="16 slots but there are 8 devices"):
    parallel.make_mesh(dict(data=2, fsdp=4, tensor=2))
  config = micro_config()
  config.model.num_heads = 3
  config.model.head_dim = 8
  with pytest.raises(parallel.ShardingConfigError, match="num_heads=3 is not divisible by tensor=2"):
    build(config, mesh)


def test_flops_formula_counts_matmul_weights():
  from p3sim_jax.model import PsiConfig
  from p3sim_jax.train import flops

  cfg = PsiConfig.from_config(micro_config().model)
  embed_and_norms = (cfg.vocab_size + cfg.num_token_types + 4 + 1) * cfg.d_model + (
    2 * cfg.num_layers + 1
  ) * cfg.d_model
  assert flops.matmul_params(cfg) == cfg.param_count() - embed_and_norms
  l = 32
  assert flops.flops_per_token(cfg, l) == 6 * flops.matmul_params(cfg) + 6 * 2 * 4 * 8 * l
  assert flops.flops_per_token(cfg, l, causal=False) == 6 * flops.matmul_params(cfg) + 12 * 2 * 4 * 8 * l
