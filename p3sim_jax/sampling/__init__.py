"""Random-access sampling from Psi (KV cache, pointer-driven decoding). See docs/interfaces.md
"## Sampling"."""

from p3sim_jax.sampling.decode import DecodeOutput, DecodeState
from p3sim_jax.sampling.filters import GREEDY, PAPER, SamplingSettings, filter_candidates, filter_logits
from p3sim_jax.sampling.sampler import Sampler, SampleResult

__all__ = [
  "Sampler",
  "SampleResult",
  "SamplingSettings",
  "PAPER",
  "GREEDY",
  "filter_logits",
  "filter_candidates",
  "DecodeState",
  "DecodeOutput",
]
