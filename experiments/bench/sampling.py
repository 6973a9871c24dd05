"""Sampling speed of Psi on this machine: decode throughput, prefill, and the KV cache's gain.

    python -m experiments.bench.sampling [--config experiments/configs/small.py] [--repeats 3]

Model: the config's `model` block (small.py: d_model 512, 8 layers, ~31M parameters), random
weights (speed does not depend on them), vocab_size / num_token_types taken from the
vocabulary used. Vocabularies: the paper's layout (16 px patches; RGB 4 codes, depth 2,
flow 2) with the CPU codebook of data_cpu.py (1000 ids per modality); 128 px for 1024-token
sequences, 256 px for 4096 (2 RGB frames + depth + flow = 4096 exactly).

Figures (medians over --repeats runs after a compile run):
- tokens_per_s: drawn value tokens per second of the decode loop, paper settings
  (temperature 1, top-k 1000, top-p 0.9), in the model's compute dtype (bf16), one prompt
  of the paper's first pathway step at 128 px, D1 ~ Psi(I0, D0, F01, D1_sparse): evidence
  I0, D0, F01 and 30% of D1's patches, query the other 70% of D1 in random order. The
  pointers the sampler writes are not counted (sequence_tokens_per_s counts them).
  values_per_s_8_samples: 8 futures of that prompt in one call. tokens_per_s_fp32: the
  same with the sampler's compute_dtype="float32" (faster on CPU, see Sampler).
- prefill_tokens_per_s: prefilling a 4096-token evidence (256 px, one prompt).
- cache_speedup_L (L = 1024, 4096): seconds per drawn value when recomputing the whole prefix
  with the model's uncached forward pass (what decoding without a cache does) divided by
  seconds per drawn value of the cached decode loop, both at a prefix of ~L tokens. The
  uncached side is timed on --uncached-steps forward passes of the full L-token prefix
  (running it for every token would take hours here); the cached side decodes the last
  RGB patches of the sequence (--query-patches, ~100 values) after prefilling the rest.
The last stdout line is one JSON object with these figures.
"""

from __future__ import annotations

import json
import logging
import os
import time

import jax
import numpy as np
from absl import flags

from experiments import cli
from p3sim_jax.sampling import PAPER, Sampler
from p3sim_jax.sequence import Segment, Vocabulary, build_prompt
from p3sim_jax.simulator.build import random_psi

_CONFIG = cli.define_config("small")
_REPEATS = flags.DEFINE_integer("repeats", 2, "Timed runs per figure (after one compile run).")
_UNCACHED_STEPS = flags.DEFINE_integer("uncached_steps", 2, "Uncached full-prefix forward passes timed per length.")
_QUERY_PATCHES = flags.DEFINE_integer("query_patches", 24, "RGB patches decoded for the cache speedup.")
_CODEBOOK = flags.DEFINE_integer("codebook", 1000, "Value ids per modality (data_cpu.py: 1000; the paper: 64000).")

log = logging.getLogger("bench.sampling")


def vocabulary(image_size: int, codebook: int) -> Vocabulary:
  return Vocabulary(
    image_size=image_size,
    patch_size=16,
    max_frames=4,
    vocab_multiple=128,
    modalities={"rgb": (4, codebook), "depth": (2, codebook), "flow": (2, codebook)},
  )


def random_codes(vocab: Vocabulary, rng, modality: str) -> np.ndarray:
  spec = vocab.specs[modality]
  return rng.integers(0, spec.codebook_size, (vocab.num_patches, spec.n_codes))


def nvs_prompt(vocab: Vocabulary, rng, sparse_fraction: float = 0.3):
  p = vocab.num_patches
  keep = np.zeros(p, bool)
  keep[rng.choice(p, int(sparse_fraction * p), replace=False)] = True
  evidence = [
    Segment("rgb", 0, random_codes(vocab, rng, "rgb"), order=rng.permutation(p)),
    Segment("depth", 0, random_codes(vocab, rng, "depth"), order=rng.permutation(p)),
    Segment("flow", 1, random_codes(vocab, rng, "flow"), order=rng.permutation(p)),
    Segment("depth", 1, random_codes(vocab, rng, "depth"), order=rng.permutation(p), keep=keep),
  ]
  return build_prompt(vocab, evidence, [Segment("depth", 1, order=rng.permutation(p), keep=~keep)])


def long_prompt(vocab: Vocabulary, rng, query_patches: int):
  """I0, D0, F01, I1 (= 4096 tokens at 256 px, 1024 at 128 px); the last query_patches RGB
  patches of I1 are queried, the rest is evidence."""
  p = vocab.num_patches
  order = rng.permutation(p)
  keep = np.zeros(p, bool)
  keep[order[:-query_patches]] = True
  evidence = [
    Segment("rgb", 0, random_codes(vocab, rng, "rgb"), order=rng.permutation(p)),
    Segment("depth", 0, random_codes(vocab, rng, "depth"), order=rng.permutation(p)),
    Segment("flow", 1, random_codes(vocab, rng, "flow"), order=rng.permutation(p)),
    Segment("rgb", 1, random_codes(vocab, rng, "rgb"), order=order, keep=keep),
  ]
  return build_prompt(vocab, evidence, [Segment("rgb", 1, order=order, keep=~keep)])


def model_for(config, vocab: Vocabulary):
  model = random_psi(config.model, vocab)
  cfg = model.cfg
  log.info(
    "model: d_model %d, %d layers, %.1fM parameters, vocab %d",
    cfg.d_model,
    cfg.num_layers,
    cfg.param_count() / 1e6,
    cfg.vocab_size,
  )
  return model


def median_runs(fn, repeats: int, label: str):
  fn()  # compile
  runs = []
  for i in range(repeats):
    runs.append(fn())
    log.info("%s: run %d/%d %s", label, i + 1, repeats, runs[-1])
  return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


def time_sampling(sampler: Sampler, prompt, num_samples: int, repeats: int, label: str):
  drawn = int((prompt.query.tokens == -1).sum())
  written = len(prompt.query.tokens)

  def run():
    c0 = time.process_time()
    res = sampler.sample([prompt], int(time.time_ns() % 2**31), PAPER, num_samples=num_samples)
    return {"prefill_s": res.prefill_s, "decode_s": res.decode_s, "cpu_s": time.process_time() - c0}

  med = median_runs(run, repeats, label)
  med.update(values=drawn * num_samples, written=written * num_samples, prefill_tokens=len(prompt.evidence.tokens))
  return med


def time_uncached(model, prompt, steps: int, label: str):
  """Seconds per full forward over the whole prompt (evidence + query plan), logits of the last token."""
  toks = np.concatenate(
    [prompt.evidence.tokens, np.where(prompt.query.tokens < 0, prompt.query.value_lo, prompt.query.tokens)]
  )[None]
  pos = np.concatenate([prompt.evidence.positions, prompt.query.positions])[None]
  mod = np.concatenate([prompt.evidence.modality, prompt.query.modality])[None]

  @jax.jit
  def next_logits(tokens, positions, modality):
    h, _ = model.hidden(tokens, positions, modality)
    return model.logits(h[:, -1:])

  jax.block_until_ready(next_logits(toks, pos, mod))
  times = []
  for i in range(steps):
    t0 = time.perf_counter()
    jax.block_until_ready(next_logits(toks, pos, mod))
    times.append(time.perf_counter() - t0)
    log.info("%s: uncached forward %d/%d over %d tokens: %.3fs", label, i + 1, steps, toks.shape[1], times[-1])
  return float(np.median(times)), int(toks.shape[1])


def main(argv):
  del argv
  config = _CONFIG.value
  repeats = _REPEATS.value
  rng = np.random.default_rng(0)
  result = {
    "device": jax.devices()[0].device_kind,
    "backend": jax.default_backend(),
    "cpu_count": os.cpu_count(),
    "load_avg_1min_start": round(os.getloadavg()[0], 1),
  }

  # ---- decode throughput at 128 px (the CPU data config) ---------------------------------------
  vocab128 = vocabulary(128, _CODEBOOK.value)
  model128 = model_for(config, vocab128)
  sampler128 = Sampler.from_model(model128)
  nvs = nvs_prompt(vocab128, rng)
  one = time_sampling(sampler128, nvs, 1, repeats, "D1 step 128px, 1 sample")
  eight = time_sampling(sampler128, nvs, 8, repeats, "D1 step 128px, 8 samples")
  fp32 = time_sampling(
    Sampler.from_model(model128, compute_dtype="float32"), nvs, 1, repeats, "D1 step 128px, 1 sample, fp32 compute"
  )
  result.update(
    tokens_per_s=round(one["values"] / one["decode_s"], 1),
    tokens_per_s_fp32=round(fp32["values"] / fp32["decode_s"], 1),
    sequence_tokens_per_s=round(one["written"] / one["decode_s"], 1),
    values_per_s_8_samples=round(eight["values"] / eight["decode_s"], 1),
    d1_step_prompt={
      "evidence_tokens": one["prefill_tokens"],
      "values": int(one["values"]),
      "process_cpu_s_per_call": round(one["cpu_s"], 2),
      "decode_s": round(one["decode_s"], 3),
      "decode_s_8_samples": round(eight["decode_s"], 3),
      "prefill_s": round(one["prefill_s"], 3),
    },
  )
  print(
    f"128 px D1 step ({one['prefill_tokens']} evidence tokens, {one['values']} values): "
    f"{result['tokens_per_s']} values/s (1 sample), {result['values_per_s_8_samples']} values/s (8 samples), "
    f"{result['tokens_per_s_fp32']} values/s (1 sample, fp32 compute)"
  )

  # ---- cache speedup at 1024 (128 px) and 4096 (256 px); prefill at 4096 -------------------------
  vocab256 = vocabulary(256, _CODEBOOK.value)
  model256 = model_for(config, vocab256)
  sampler256 = Sampler.from_model(model256)
  for length, vocab, model, sampler in ((1024, vocab128, model128, sampler128), (4096, vocab256, model256, sampler256)):
    prompt = long_prompt(vocab, rng, _QUERY_PATCHES.value)
    cached = time_sampling(sampler, prompt, 1, repeats, f"{length}: cached")
    cached_per_value = cached["decode_s"] / cached["values"]
    uncached_per_value, n = time_uncached(model, prompt, _UNCACHED_STEPS.value, f"{length}")
    speedup = uncached_per_value / cached_per_value
    result[f"cache_speedup_{length}"] = round(speedup, 1)
    result[f"cached_ms_per_value_{length}"] = round(1e3 * cached_per_value, 2)
    result[f"uncached_ms_per_value_{length}"] = round(1e3 * uncached_per_value, 1)
    result[f"prefill_tokens_per_s_{length}"] = round(cached["prefill_tokens"] / cached["prefill_s"], 1)
    print(
      f"{length} tokens: cached {1e3 * cached_per_value:.2f} ms/value ({cached['values']} values after a "
      f"{cached['prefill_tokens']}-token prefill), uncached {1e3 * uncached_per_value:.1f} ms/value "
      f"(median of {_UNCACHED_STEPS.value} full forward passes over {n} tokens): speedup {speedup:.1f}x"
    )
  result["prefill_tokens_per_s"] = result["prefill_tokens_per_s_4096"]
  result["load_avg_1min_end"] = round(os.getloadavg()[0], 1)  # other processes share this CPU
  result["note"] = (
    f"uncached = median of {_UNCACHED_STEPS.value} full forward passes over the whole ~L-token "
    "sequence (not every token of it); cached = the decode loop's seconds per drawn value at "
    "the same prefix length; medians of %d runs; random weights" % repeats
  )
  print(json.dumps(result))


if __name__ == "__main__":
  cli.run(main)
