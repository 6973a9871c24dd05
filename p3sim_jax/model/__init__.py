"""Psi, the pointer-value world model (Flax NNX). See docs/interfaces.md "## Psi"."""

from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.kv_cache import KVCache
from p3sim_jax.model.psi import Block, Psi, init_psi

__all__ = ["Psi", "PsiConfig", "Block", "KVCache", "init_psi"]
