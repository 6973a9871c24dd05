"""Psi's training data from its config: the source config.data.source names (the token store
through the curriculum's loaders, or the synthetic stand-in) and the held-out set of
config.heldout. experiments.pretrain passes them to p3sim_jax.train.loop.train (p3sim_jax never
imports data_pipeline)."""

from __future__ import annotations

import os

from data_pipeline.loader import make_train_loader
from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.token_store import TokenStore
from data_pipeline.training_sequences import check_store_for_recipe
from p3sim_jax import parallel
from p3sim_jax.sequence import Vocabulary
from p3sim_jax.train.curriculum_source import CurriculumSource
from p3sim_jax.train.heldout import HeldoutSet, check_disjoint
from p3sim_jax.train.synthetic_tokens import SyntheticTokenSource


def make_source(config, mesh):
  """The data source named by config.data.source."""
  d = config.data
  sharding = parallel.batch_sharding(mesh, parallel.rules_from_config(config))
  if d.source == "synthetic_tokens":
    s = d.synthetic
    return SyntheticTokenSource(
      seed=d.seed, global_batch=d.global_batch, grid=s.grid, frames=s.frames, codebook=s.codebook, sharding=sharding
    )
  if d.source == "pipeline":
    store = str(d.store)
    if "://" not in store and not os.path.exists(store):
      raise FileNotFoundError(
        f"token store {store!r} not found: build it (make quickstart, or "
        f"python -m experiments.preprocess --clips DIR --out {store}) or train on the "
        f"stand-in with --config.data.source=synthetic_tokens"
      )
    # Before training writes its workdir: a store that cannot feed this recipe is a config error.
    check_store_for_recipe(TokenStore(store), SequenceRecipe.from_config(config))
    vocab = Vocabulary.from_config(config.sequence)
    return CurriculumSource(
      lambda length: make_train_loader(config, mesh, sharding, length=length),
      vocab_size=vocab.vocab_size,
      num_token_types=vocab.num_token_types,
      type_names=vocab.token_type_names,
    )
  raise ValueError(f"unknown data.source {d.source!r} (known: 'pipeline', 'synthetic_tokens')")


def make_heldout(config, mesh, source):
  """The held-out set named by config.heldout (None when heldout.store is empty)."""
  h = config.get("heldout", None)
  if h is None or not h.store or not int(h.every):
    return None
  if config.data.source != "pipeline":
    raise ValueError("config.heldout needs data.source='pipeline' (held-out clips come from a token store)")
  heldout_store = TokenStore(str(h.store))
  check_store_for_recipe(heldout_store, SequenceRecipe.from_config(config))
  check_disjoint(TokenStore(str(config.data.store)).names, heldout_store.names)
  hc = config.copy_and_resolve_references()
  with hc.unlocked():
    hc.data.store, hc.data.seed, hc.data.worker_count = str(h.store), int(h.seed), 0
  sharding = parallel.batch_sharding(mesh, parallel.rules_from_config(config))
  return HeldoutSet(lambda length: make_train_loader(hc, mesh, sharding, length=length), int(h.batches))
