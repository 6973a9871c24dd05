"""Psi, the pointer-value world model (Flax NNX). See docs/interfaces.md "## Psi"."""

from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.psi import Block, Psi, init_psi

__all__ = ["Psi", "PsiConfig", "Block", "init_psi"]
