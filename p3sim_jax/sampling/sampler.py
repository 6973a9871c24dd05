"""Random-access sampling from Psi: evidence + a query pointer order -> values and code grids.

    sampler = Sampler.from_model(psi)                          # or .from_train_state(setup, state)
    prompt = build_prompt(vocab, evidence_segments, query_segments)
    result = sampler.sample([prompt], key, PAPER, num_samples=8)
    depth1 = result.code_grid(vocab, "depth", 1)               # (8, Hp, Wp, n_codes), -1 = absent

The sampler writes every query pointer itself and draws only values, each from its code
position's id range (QueryPlan.value_lo/hi), with per-call temperature / top-k / top-p /
greedy (filters.py). Evidence is prefilled once per prompt (and shared by its samples);
the values are then drawn by one compiled loop over a KV cache. Shapes are bucketed
(length_bucket, step_bucket) so a new prompt of similar size reuses the compiled code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh

from p3sim_jax import parallel
from p3sim_jax.kernels import backend
from p3sim_jax.model import Psi
from p3sim_jax.parallel import batch_shards, logical
from p3sim_jax.sampling import decode as decode_lib
from p3sim_jax.sampling import filters, plan
from p3sim_jax.sampling.keys import as_key
from p3sim_jax.sequence import Prompt, Vocabulary, parse


@dataclasses.dataclass
class SampleResult:
  """Rows are prompt-major: row = prompt * num_samples + sample."""

  tokens: np.ndarray  # int32 (R, L) full sequences (evidence + plan with drawn values), PAD-padded
  lengths: np.ndarray  # int32 (R,)
  values: np.ndarray  # int32 (R, M) drawn vocabulary ids in plan order, -1 past a row's count
  codes: np.ndarray  # int32 (R, M) the same as code indices (id - value_lo), -1 padded
  logprobs: np.ndarray  # float32 (R, M) log p(value) under the unfiltered model
  num_values: np.ndarray  # int32 (R,)
  prompt_index: np.ndarray  # int32 (R,)
  sample_index: np.ndarray  # int32 (R,)
  prefill_s: float  # wall time of the prefill call (incl. compilation on first use)
  decode_s: float  # wall time of the decode loop
  logits: np.ndarray | None = None  # float32 (R, M, width) raw logits over each range
  logit_starts: np.ndarray | None = None  # int32 (R, M) vocabulary id of logits[..., 0]

  def parse(self, vocab: Vocabulary, row: int):
    """ParsedSequence of row `row`: code grids of every (modality, slot), evidence included."""
    return parse(vocab, self.tokens[row, : self.lengths[row]])

  def code_grid(self, vocab: Vocabulary, modality: str, slot: int) -> np.ndarray:
    """(R, Hp, Wp, n_codes) int32 codes of one (modality, slot): evidence and drawn values
    merged (a later value for the same patch wins), -1 where a row has no value."""
    n = vocab.specs[modality].n_codes
    out = np.full((len(self.lengths), vocab.grid, vocab.grid, n), -1, np.int32)
    for r in range(len(self.lengths)):
      grid = self.parse(vocab, r).codes.get((modality, slot))
      if grid is not None:
        out[r] = grid
    return out


def cast_matrices(params, dtype):
  """Blocks' and head's weights -> dtype (they are only ever used cast to it); embeddings,
  norms and biases stay as they are (they enter fp32 sums before any cast). The parameters
  as a Sampler with cast_params stores them; under jax.eval_shape, their abstract serving
  dtypes (experiments.plan_serving)."""

  def cast(path, x):
    names = [getattr(k, "key", None) for k in path]
    matrix = names[0] == "head" or (names[0] == "blocks" and names[1] in ("attn", "mlp"))
    if matrix and jnp.issubdtype(x.dtype, jnp.floating):
      return jax.jit(lambda a: a.astype(dtype))(x)  # keeps a sharded leaf's sharding
    return x

  return jax.tree_util.tree_map_with_path(cast, params)


def place_params(cfg, params, mesh: Mesh, rules=parallel.RULES):
  """Psi's parameters (a pure dict) placed on `mesh` with the training shardings of `rules`."""
  abstract = nnx.state(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(0))), nnx.Param)
  specs = parallel.param_specs(abstract, mesh, tuple(rules))
  return jax.device_put(params, parallel.to_shardings(specs, mesh))


def rules_for_rows(mesh: Mesh | None, rules, rows: int):
  """The logical-axis rules for a call of `rows` rows on `mesh`: `rules` when the rows split
  over its batch shards (data x fsdp), else the same with the batch replicated; None without
  a mesh."""
  if mesh is None:
    return None
  if rows % batch_shards(mesh) == 0:
    return tuple(rules)
  return tuple(("batch", None) if name == "batch" else (name, t) for name, t in rules)


def rows_context(mesh: Mesh | None, rules, rows: int):
  """A context that runs a call of `rows` rows under rules_for_rows (a no-op without a mesh)."""
  rules = rules_for_rows(mesh, rules, rows) if rules is not None else None
  return contextlib.nullcontext() if rules is None else logical.axis_rules(mesh, rules)


class _Progress:
  """Host side of the decode loop's progress callback: one log line per step reached (the
  callback may fire once per device under a mesh), with the rate and an ETA."""

  def start(self, rows: int):
    self.t0, self.rows, self.last = time.perf_counter(), rows, -1

  def __call__(self, j, total):
    j, total = int(j), int(total)
    if j <= self.last or j == 0:
      return
    self.last = j
    dt = time.perf_counter() - self.t0
    rate = j / max(dt, 1e-9)
    logging.info("decode step %d/%d (%d rows): %.1f steps/s, ETA %.0fs", j, total, self.rows, rate, (total - j) / rate)


def _row_keys(key, num_prompts: int, num_samples: int) -> jax.Array:
  """(R,) keys: fold_in(key, r) for one key, fold_in(key[p], s) for one key per prompt."""
  per_prompt = isinstance(key, (list, tuple)) or (
    isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.ndim == 1
  )
  if not per_prompt:
    base = as_key(key)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(num_prompts * num_samples))
  keys = jnp.stack([as_key(k) for k in key]) if isinstance(key, (list, tuple)) else key
  if keys.shape[0] != num_prompts:
    raise ValueError(f"got {keys.shape[0]} keys for {num_prompts} prompts (one key, or one per prompt)")
  rows = jnp.arange(num_prompts * num_samples)
  return jax.vmap(lambda p, s: jax.random.fold_in(keys[p], s))(rows // num_samples, rows % num_samples)


class Sampler:
  """Compiled prefill + decode for one Psi; reusable across calls, prompts and settings.

  mesh/rules: run under the training mesh and logical-axis rules (parameters are placed with
  the training shardings; rows are split over the batch axes when they divide evenly,
  otherwise replicated). length_bucket: prefill and cache lengths are rounded up to a
  multiple of it; step_bucket: the number of values per row likewise (the loop runs only
  the real number of steps). prefill_chunk: evidence up to this many tokens is prefilled by
  one causal self-attention pass (the model's xla kernel, attention memory O(chunk^2) per
  head); longer evidence in near-equal chunks, each after the first attending to the cache
  (O(chunk * cache length)). The default covers the paper's 4096 tokens; lower it where
  chunk^2 * heads fp32 logits do not fit (a 7B model at 8192 on a 16 GiB chip: 1024). progress_every: log a line with the
  rate and ETA every this many decode steps (0: only the summary line after each call).
  compute_dtype: run the sampler in another compute dtype than the model's config (e.g.
  "float32": more exact; on CPU, with its f32 cache, about as fast as bf16 in decoding). cast_params: store the block and head matrices
  in the compute dtype (every use casts them to it anyway, so the numbers are the same and
  a step reads half the bytes); None = on accelerators only (XLA:CPU's bf16 matrix-vector
  products are slower than converting fp32 weights on the fly).
  """

  def __init__(
    self,
    graphdef,
    params,
    *,
    mesh: Mesh | None = None,
    rules=parallel.RULES,
    length_bucket: int = 128,
    step_bucket: int = 64,
    prefill_chunk: int = 4096,
    compute_dtype: str | None = None,
    cast_params: bool | None = None,
    progress_every: int = 256,
  ):
    model = nnx.merge(graphdef, params)
    if not isinstance(model, Psi):
      raise TypeError(f"Sampler needs a Psi graph, got {type(model).__name__}")
    self.cfg = model.cfg
    if compute_dtype is not None and jnp.dtype(compute_dtype) != self.cfg.dtype:
      self.cfg = dataclasses.replace(self.cfg, compute_dtype=str(jnp.dtype(compute_dtype)))
      graphdef = nnx.split(nnx.eval_shape(lambda: Psi(self.cfg, rngs=nnx.Rngs(0))))[0]
    self.graphdef = graphdef
    self.mesh, self.rules = mesh, tuple(rules)
    self.length_bucket, self.step_bucket = int(length_bucket), int(step_bucket)
    self.prefill_chunk = int(prefill_chunk)
    self.progress_every = int(progress_every)
    self._progress = _Progress()
    if min(self.length_bucket, self.step_bucket, self.prefill_chunk) < 1:
      raise ValueError("length_bucket, step_bucket and prefill_chunk must be >= 1")
    if mesh is not None:
      params = place_params(self.cfg, params, mesh, self.rules)
    if cast_params is None:
      cast_params = backend.platform(mesh) != "cpu"
    if cast_params:
      params = cast_matrices(params, self.cfg.dtype)
    self.params = params
    self._prefill = jax.jit(self._prefill_impl, static_argnames=("cache_len", "chunk", "num_samples"))
    self._decode = jax.jit(
      self._decode_impl, static_argnames=("k_cap", "value_width", "return_logits"), donate_argnums=(1,)
    )

  @classmethod
  def from_model(cls, model: Psi, **kw) -> Sampler:
    graphdef, _ = nnx.split(model)
    return cls(graphdef, nnx.to_pure_dict(nnx.state(model, nnx.Param)), **kw)

  @classmethod
  def from_train_state(cls, setup, state, **kw) -> Sampler:
    """From p3sim_jax.train's TrainSetup and a (restored) train state: same mesh and rules."""
    kw.setdefault("mesh", setup.mesh)
    kw.setdefault("rules", setup.rules)
    return cls(setup.graphdef, state["params"], **kw)

  # ---- compiled halves ----------------------------------------------------------------------
  def _rules_for(self, rows: int):
    return rules_for_rows(self.mesh, self.rules, rows)

  def _ctx(self, rows: int):
    return rows_context(self.mesh, self.rules, rows)

  def _prefill_impl(self, params, arrays, *, cache_len, chunk, num_samples):
    model = nnx.merge(self.graphdef, params)
    b = arrays.prefill_tokens.shape[0]
    with self._ctx(b):  # the prompts' rows (may not split over the mesh) ...
      state = decode_lib.prefill(model, arrays, cache_len=cache_len, chunk=chunk)
    with self._ctx(b * num_samples):  # ... then all R rows (usually do)
      return decode_lib.repeat_rows(state, num_samples)

  def _decode_impl(self, params, state, arrays, keys, settings, *, k_cap, value_width, return_logits):
    model = nnx.merge(self.graphdef, params)
    progress = (self.progress_every, self._progress) if self.progress_every > 0 else None
    with self._ctx(keys.shape[0]):
      return decode_lib.decode(
        model,
        state,
        arrays,
        keys,
        settings,
        k_cap=k_cap,
        value_width=value_width,
        return_logits=return_logits,
        progress=progress,
      )

  # ---- public API ---------------------------------------------------------------------------
  def sample(
    self,
    prompts: Prompt | Sequence[Prompt],
    key,
    settings: filters.SamplingSettings = filters.PAPER,
    *,
    num_samples: int = 1,
    return_logits: bool = False,
  ) -> SampleResult:
    """Draw every queried value of every prompt, num_samples times each.

    prompts: one Prompt or a list (B); rows = B * num_samples, prompt-major. key: int seed
    or PRNG key; row r draws with fold_in(key, r), so a row's samples do not depend on
    how many rows share the call. Or one key per prompt (a list of B, or a (B,) key array):
    sample s of prompt p draws with fold_in(key[p], s), so B prompts sampled in one call
    draw exactly what B one-prompt calls with those keys draw. settings: scalars or
    per-row arrays of length R.
    """
    if isinstance(prompts, Prompt):
      prompts = [prompts]
    num_samples = int(num_samples)
    if num_samples < 1:
      raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    cfg = self.cfg
    bucket = self.length_bucket
    a, layout, width = plan.build(
      prompts,
      vocab_size=cfg.vocab_size,
      num_token_types=cfg.num_token_types,
      length_bucket=bucket,
      step_bucket=self.step_bucket,
    )
    n = a.prefill_tokens.shape[1]
    # chunks of at most prefill_chunk tokens, as equal as the bucket allows (768 -> 2 x 384,
    # not 2 x 512 with a padded quarter)
    pieces = -(-n // self.prefill_chunk)
    chunk = plan.round_up(-(-n // pieces), bucket) if pieces > 1 else n
    grow = pieces * chunk - n
    if grow:
      a = a._replace(
        prefill_tokens=np.pad(a.prefill_tokens, ((0, 0), (0, grow))),
        prefill_positions=np.pad(a.prefill_positions, ((0, 0), (0, grow), (0, 0))),
        prefill_modality=np.pad(a.prefill_modality, ((0, 0), (0, grow))),
      )
    cache_len = plan.cache_length(a, bucket)
    b = len(prompts)
    rows = b * num_samples
    st = filters.settings_arrays(settings, rows)
    k_cap = filters.candidate_cap(st, width)
    steps = (
      a
      if num_samples == 1
      else a._replace(
        **{
          f: np.repeat(getattr(a, f), num_samples, axis=0)
          for f in (
            "step_tokens",
            "step_positions",
            "step_modality",
            "step_count",
            "value_lo",
            "value_hi",
            "num_values",
          )
        }
      )
    )
    keys = _row_keys(key, b, num_samples)

    t0 = time.perf_counter()
    state = self._prefill(self.params, a, cache_len=cache_len, chunk=chunk, num_samples=num_samples)
    jax.block_until_ready(state)
    t1 = time.perf_counter()
    self._progress.start(rows)
    out, state = self._decode(
      self.params, state, steps, keys, st, k_cap=k_cap, value_width=width, return_logits=return_logits
    )
    out = jax.device_get(out)
    t2 = time.perf_counter()
    del state

    prompt_of_row = np.repeat(np.arange(b), num_samples).astype(np.int32)
    counts = steps.num_values.astype(np.int32)
    m = int(counts.max()) if counts.size else 0
    values = np.asarray(out.values)[:, :m]
    lo = np.full_like(values, -1)
    for r, p in enumerate(prompt_of_row):
      lo[r, : counts[r]] = layout.value_lo[p]
    codes = np.where(values >= 0, values - lo, -1).astype(np.int32)
    tokens, lengths = plan.assemble(layout, values, prompt_of_row)
    total = int(counts.sum())
    logging.info(
      "sampled %d values in %d rows: prefill %.3fs (%d tokens), decode %.3fs (%.1f values/s)",
      total,
      rows,
      t1 - t0,
      int(a.prefill_count.sum()),
      t2 - t1,
      total / max(t2 - t1, 1e-9),
    )
    return SampleResult(
      tokens=tokens,
      lengths=lengths,
      values=values,
      codes=codes,
      logprobs=np.asarray(out.logprobs)[:, :m],
      num_values=counts,
      prompt_index=prompt_of_row,
      sample_index=np.tile(np.arange(num_samples), b).astype(np.int32),
      prefill_s=t1 - t0,
      decode_s=t2 - t1,
      logits=None if out.logits is None else np.asarray(out.logits)[:, :m],
      logit_starts=None if out.starts is None else np.asarray(out.starts)[:, :m],
    )
