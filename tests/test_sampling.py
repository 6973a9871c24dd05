"""The sampler on a tiny Psi trained for a few steps (on the training mesh of 8 CPU devices).

Checks: cached decoding reproduces a full forward pass (fp32 compute: 1e-4; bf16 compute,
the training dtype: 0.05 absolute on logits of magnitude ~5), greedy determinism and
argmax consistency, same key -> same draws, values always inside the queried code
position's id range, per-row keys, batched prompts of different lengths, known values
inside a query plan, top_k=1 == greedy, and the decode loop under the training mesh.
"""

import jax
import numpy as np
import optax
import pytest
from flax import nnx
from ml_collections import ConfigDict

from p3sim_jax import parallel
from p3sim_jax.model import Psi, PsiConfig
from p3sim_jax.sampling import GREEDY, PAPER, Sampler, SamplingSettings
from p3sim_jax.sequence import Segment, Vocabulary, build_prompt, serialize
from p3sim_jax.train.loss import reference_cross_entropy, shift_targets
from p3sim_jax.train.state import build

VOCAB = Vocabulary(
  image_size=64, patch_size=16, max_frames=2, modalities={"rgb": (4, 16), "depth": (2, 16)}, vocab_multiple=8
)
P = VOCAB.num_patches  # 16 patches (4 x 4)
MODEL = dict(
  vocab_size=VOCAB.vocab_size,
  num_token_types=VOCAB.num_token_types,
  d_model=32,
  num_layers=2,
  num_heads=4,
  num_kv_heads=2,
  head_dim=8,
  mlp_dim=64,
  rope_theta=100.0,
  attention="xla",
  remat="none",
  coord_scale=(4.0, 4.0, 2.0, 8.0),
)
BUCKETS = dict(length_bucket=32, step_bucket=32, prefill_chunk=64)


def scene(rng):
  """Frame 0 codes random; depth a function of the RGB codes; frame 1 = frame 0 moved one column."""
  rgb0 = rng.integers(0, 16, (4, 4, 4))
  rgb1 = np.roll(rgb0, 1, axis=1)
  depth = lambda rgb: np.stack([rgb[..., 0], (rgb[..., 1] + rgb[..., 2]) % 16], -1)
  return rgb0, depth(rgb0), rgb1, depth(rgb1)


def training_sequence(rng):
  rgb0, d0, rgb1, d1 = scene(rng)
  segs = [
    Segment("rgb", 0, rgb0, order=rng.permutation(P)),
    Segment("depth", 0, d0, order=rng.permutation(P)),
    Segment("depth", 1, d1, order=rng.permutation(P)),
    Segment("rgb", 1, rgb1, order=rng.permutation(P)),
  ]
  return serialize(VOCAB, segs)  # 80 + 48 + 48 + 80 = 256 tokens


def nvs_prompt(rng, sparse: int, query_rgb: int):
  """I0, D0 and `sparse` patches of D1 as evidence; query the rest of D1, then query_rgb RGB patches."""
  rgb0, d0, _, d1 = scene(rng)
  keep = np.zeros(P, bool)
  keep[rng.choice(P, sparse, replace=False)] = True
  rgb_keep = np.zeros(P, bool)
  rgb_keep[rng.choice(P, query_rgb, replace=False)] = True
  evidence = [
    Segment("rgb", 0, rgb0, order=rng.permutation(P)),
    Segment("depth", 0, d0),
    Segment("depth", 1, d1, order=rng.permutation(P), keep=keep),
  ]
  queries = [
    Segment("depth", 1, order=rng.permutation(P), keep=~keep),
    Segment("rgb", 1, order=rng.permutation(P), keep=rgb_keep),
  ]
  return build_prompt(VOCAB, evidence, queries)


def numpy_init(cfg: PsiConfig, seed: int):
  """Parameters drawn in NumPy (eager NNX init compiles every op: ~30 s on this machine)."""
  abstract = nnx.state(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(0))), nnx.Param)
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    name = jax.tree_util.keystr(path)
    if "scale" in name:
      return np.ones(leaf.shape, np.float32)
    if "bias" in name:
      return np.zeros(leaf.shape, np.float32)
    fan_in = leaf.shape[-2] if leaf.ndim >= 2 else leaf.shape[-1]
    std = cfg.init_std if ("embed" in name) else 1 / np.sqrt(fan_in)
    return (std * rng.standard_normal(leaf.shape)).astype(np.float32)

  return jax.tree_util.tree_map_with_path(draw, nnx.to_pure_dict(abstract))


@pytest.fixture(scope="module")
def trained():
  """A tiny Psi trained 20 Adam steps on the scene task (weighted next-token CE on values)."""
  cfg = PsiConfig(**MODEL)
  gdef = graph()
  params = numpy_init(cfg, 0)
  opt = optax.adam(optax.warmup_constant_schedule(0.0, 1e-2, 5))

  @jax.jit
  def step(params, opt_state, batch):
    def loss(p):
      logits = nnx.merge(gdef, p)(batch["tokens"], batch["positions"], batch["modality"])
      targets, weights, _ = shift_targets(batch)
      return reference_cross_entropy(logits, targets, weights)

    value, grads = jax.value_and_grad(loss)(params)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, value

  rng = np.random.default_rng(0)
  opt_state = opt.init(params)
  losses = []
  for _ in range(20):
    seqs = [training_sequence(rng) for _ in range(8)]
    batch = {k: np.stack([getattr(s, k) for s in seqs]) for k in ("tokens", "positions", "modality", "loss_weights")}
    params, opt_state, value = step(params, opt_state, batch)
    losses.append(value)
  return dict(params=jax.device_get(params), losses=[float(v) for v in losses])


def graph(**kw):
  return nnx.split(nnx.eval_shape(lambda: Psi(PsiConfig(**{**MODEL, **kw}), rngs=nnx.Rngs(0))))[0]


GRAPH16, GRAPH32 = graph(), graph(compute_dtype="float32")
_FORWARD = {}


def full_forward_logits(gdef, params, prompts, result):
  """Teacher-forced full forward over each row's final sequence: the logits before each drawn
  value, sliced like the sampler's (result.logit_starts), -inf where the sampler has -inf."""
  if gdef not in _FORWARD:
    _FORWARD[gdef] = jax.jit(lambda p, t, x, m: nnx.merge(gdef, p)(t, x, m))
  rows = len(result.lengths)
  length = 32 * -(-int(result.lengths.max()) // 32)  # few distinct shapes to compile
  tok = np.zeros((rows, length), np.int32)
  pos = np.zeros((rows, length, 4), np.int32)
  mod = np.zeros((rows, length), np.int32)
  drawn_at = []
  for r in range(rows):
    pr = prompts[result.prompt_index[r]]
    n = result.lengths[r]
    tok[r, :n] = result.tokens[r, :n]
    pos[r, :n] = np.concatenate([pr.evidence.positions, pr.query.positions])
    mod[r, :n] = np.concatenate([pr.evidence.modality, pr.query.modality])
    drawn_at.append(len(pr.evidence.tokens) + np.flatnonzero(pr.query.tokens == -1))
  logits = np.asarray(_FORWARD[gdef](params, tok, pos, mod))
  width = result.logits.shape[-1]
  ref = np.full_like(result.logits, -np.inf)
  for r in range(rows):
    for j, i in enumerate(drawn_at[r]):
      s = result.logit_starts[r, j]
      ref[r, j] = logits[r, i - 1, s : s + width]
  ref[~np.isfinite(result.logits)] = -np.inf
  return ref


@pytest.fixture(scope="module")
def sampler32(trained):
  """The trained parameters with fp32 compute: cached and full logits agree to ~1e-6."""
  return Sampler(GRAPH32, trained["params"], **BUCKETS)


def with_known_values(pr, every: int = 3, code: int = 7):
  """Fix every `every`-th queried value (e.g. a known coarse code): a plan with known values."""
  q = pr.query
  tokens = q.tokens.copy()
  fixed = np.flatnonzero(tokens == -1)[::every]
  tokens[fixed] = q.value_lo[fixed] + code
  return pr._replace(query=q._replace(tokens=tokens)), fixed


@pytest.fixture(scope="module")
def prompts_and_fixed():
  """Two prompts of different evidence and query lengths; the second fixes some queried values."""
  rng = np.random.default_rng(1)
  first = nvs_prompt(rng, sparse=5, query_rgb=3)
  second, fixed = with_known_values(nvs_prompt(rng, sparse=9, query_rgb=6))
  return [first, second], fixed


@pytest.fixture(scope="module")
def prompts(prompts_and_fixed):
  return prompts_and_fixed[0]


@pytest.fixture(scope="module")
def greedy32(sampler32, prompts):
  """2 prompts x 4 samples = 8 rows (so they split over the 8 devices in the mesh test)."""
  return sampler32.sample(prompts, 0, GREEDY, num_samples=4, return_logits=True)


@pytest.fixture(scope="module")
def paper32(sampler32, prompts):
  return sampler32.sample(prompts, 5, PAPER, num_samples=4, return_logits=True)


def test_training_reduced_the_loss(trained):
  first, last = np.mean(trained["losses"][:3]), np.mean(trained["losses"][-3:])
  assert last < first - 0.3, trained["losses"]


def test_cached_logits_equal_full_forward_fp32(paper32, trained, prompts):
  res = paper32
  ref = full_forward_logits(GRAPH32, trained["params"], prompts, res)
  valid = res.values >= 0
  assert valid.sum() == sum(int((p.query.tokens == -1).sum()) * 4 for p in prompts)
  np.testing.assert_array_equal(np.isfinite(res.logits[valid]), np.isfinite(ref[valid]))
  fin = np.isfinite(ref) & valid[..., None]
  np.testing.assert_allclose(res.logits[fin], ref[fin], atol=1e-4, rtol=0)


def test_cached_logits_equal_full_forward_bf16(trained, prompts):
  """bf16 compute (the training dtype): the cache holds bf16 keys/values like the model's own."""
  res = Sampler(GRAPH16, trained["params"], **BUCKETS).sample(prompts, 3, PAPER, num_samples=4, return_logits=True)
  ref = full_forward_logits(GRAPH16, trained["params"], prompts, res)
  fin = np.isfinite(ref) & (res.values >= 0)[..., None]
  assert np.abs(ref[fin]).max() > 1.0  # trained logits are far from zero
  np.testing.assert_allclose(res.logits[fin], ref[fin], atol=5e-2, rtol=0)


def test_values_lie_in_the_queried_code_positions_range(sampler32, prompts):
  res = sampler32.sample(
    prompts, 1, SamplingSettings(temperature=2.0, top_k=0, top_p=1.0), num_samples=4, return_logits=True
  )
  for r in range(len(res.lengths)):
    q = prompts[res.prompt_index[r]].query
    drawn = q.tokens == -1
    vals = res.values[r, : res.num_values[r]]
    assert np.all(vals >= q.value_lo[drawn]) and np.all(vals < q.value_hi[drawn])
    assert np.all(res.codes[r, : res.num_values[r]] < 16) and np.all(res.codes[r, : res.num_values[r]] >= 0)
  # code grids: evidence kept, every queried depth patch filled, pointers written by the sampler
  assert np.all(res.code_grid(VOCAB, "depth", 1) >= 0)
  rgb1 = res.code_grid(VOCAB, "rgb", 1)
  assert (rgb1[res.prompt_index == 0, ..., 0] >= 0).sum(axis=(1, 2)).tolist() == [3, 3, 3, 3]
  ev = prompts[0].evidence
  assert np.array_equal(res.tokens[0, : len(ev.tokens)], ev.tokens)
  ptr = prompts[0].query.tokens >= 0
  assert np.array_equal(res.tokens[0, len(ev.tokens) : res.lengths[0]][ptr], prompts[0].query.tokens[ptr])


def test_greedy_is_deterministic_and_is_the_argmax(greedy32, sampler32, trained, prompts):
  a = greedy32
  b = sampler32.sample(prompts, 123, GREEDY, num_samples=4, return_logits=True)
  np.testing.assert_array_equal(a.values, b.values)
  ref = full_forward_logits(GRAPH32, trained["params"], prompts, a)
  valid = a.values >= 0
  np.testing.assert_array_equal((ref.argmax(-1) + a.logit_starts)[valid], a.values[valid])
  # top_k = 1 through the sampling path is greedy too
  c = sampler32.sample(
    prompts, 7, SamplingSettings(temperature=1.0, top_k=1, top_p=0.9), num_samples=4, return_logits=True
  )
  np.testing.assert_array_equal(a.values, c.values)


def test_same_key_same_samples_and_rows_use_their_own_keys(paper32, sampler32, prompts):
  a = paper32
  b = sampler32.sample(prompts, 5, PAPER, num_samples=4, return_logits=True)
  c = sampler32.sample(prompts, 6, PAPER, num_samples=4, return_logits=True)
  np.testing.assert_array_equal(a.values, b.values)
  np.testing.assert_array_equal(a.tokens, b.tokens)
  assert not np.array_equal(a.values, c.values)
  assert not np.array_equal(a.values[0], a.values[1])  # samples of one prompt differ
  # row r draws with fold_in(key, r) whatever the other rows hold: change the second prompt's
  # evidence codes (same lengths) and the first prompt's rows do not move
  ev = prompts[1].evidence
  is_value = ev.tokens >= VOCAB.pointer_range[1]
  other = prompts[1]._replace(
    evidence=ev._replace(tokens=np.where(is_value, ev.tokens + 1 - 2 * (ev.tokens % 2), ev.tokens).astype(np.int32))
  )
  d = sampler32.sample([prompts[0], other], 5, PAPER, num_samples=4, return_logits=True)
  np.testing.assert_array_equal(d.values[:4], a.values[:4])
  assert not np.array_equal(d.values[4:], a.values[4:])


def test_known_values_inside_a_query_plan(paper32, prompts_and_fixed):
  """Known values in a plan are written, not drawn, and the drawn ones condition on them (their
  logits are checked against the full forward pass in test_cached_logits_equal_full_forward_fp32)."""
  pr, fixed = prompts_and_fixed[0][1], prompts_and_fixed[1]
  n_ev = len(pr.evidence.tokens)
  for r in np.flatnonzero(paper32.prompt_index == 1):
    np.testing.assert_array_equal(paper32.tokens[r, n_ev + fixed], pr.query.value_lo[fixed] + 7)
    assert paper32.num_values[r] == int((pr.query.tokens == -1).sum())
  assert len(fixed) > 5 and int((pr.query.tokens == -1).sum()) > 10


def test_decode_under_the_training_mesh_matches_one_device(trained, greedy32, prompts):
  """Parameters placed with the training shardings (FSDP over 8 devices), rows split over the
  batch axes, every activation constrained by the training rules."""
  mesh = parallel.make_mesh(ConfigDict(dict(data=1, fsdp=-1, tensor=1)))
  sharded = Sampler(GRAPH32, trained["params"], mesh=mesh, **BUCKETS)
  c = ConfigDict(
    dict(
      model=ConfigDict(dict(MODEL)),
      optimizer=ConfigDict(dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.1, grad_clip=1.0)),
      schedule=ConfigDict(
        dict(peak_lr=1e-3, init_lr=0.0, final_lr=0.0, total_steps=10, warmup_steps=1, decay_steps=1, decay="linear")
      ),
    )
  )
  train_shardings = build(c, mesh).state_shardings["params"]
  for got, want in zip(
    jax.tree.leaves(jax.tree.map(lambda a: a.sharding, sharded.params)), jax.tree.leaves(train_shardings)
  ):
    assert got == want
  assert not sharded.params["token_embed"].sharding.is_fully_replicated
  a = sharded.sample(prompts, 0, GREEDY, num_samples=4, return_logits=True)
  valid = greedy32.values >= 0
  np.testing.assert_array_equal(a.values, greedy32.values)
  np.testing.assert_allclose(a.logits[valid], greedy32.logits[valid], atol=1e-4)
  # S = 8 futures of one prompt: the prefill's single row is replicated (1 does not divide the
  # 8 batch shards), its cache repeated, and the 8 rows decode split over the devices
  assert dict(sharded._rules_for(1))["batch"] is None
  assert dict(sharded._rules_for(8))["batch"] == ("data", "fsdp")
  futures = sharded.sample(prompts[:1], 9, PAPER, num_samples=8)
  q = prompts[0].query
  assert np.all(futures.values >= q.value_lo[q.tokens == -1]) and np.all(futures.values < q.value_hi[q.tokens == -1])
  assert len({tuple(v) for v in futures.values}) == 8


def test_bad_prompts_are_rejected(sampler32, prompts):
  pr = prompts[0]
  bad = pr._replace(query=pr.query._replace(value_hi=pr.query.value_lo.copy()))
  with pytest.raises(ValueError, match="value range"):
    sampler32.sample([bad], 0)
  bad = pr._replace(query=pr.query._replace(tokens=np.where(pr.query.tokens >= 0, 10_000, -1).astype(np.int32)))
  with pytest.raises(ValueError, match="token ids"):
    sampler32.sample([bad], 0)
  with pytest.raises(ValueError, match="num_samples"):
    sampler32.sample([pr], 0, num_samples=0)
