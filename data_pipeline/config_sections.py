"""The `sequence` and `data` config sections: the model's language and the loader's recipe.

They live in the library, beside what reads them (p3sim_jax.sequence.Vocabulary.from_config,
data_pipeline.loader), so that library code and the test fixtures (tests/fixtures/data.py)
build them without importing the experiments package. Config files use them through
experiments/configs/common_sequence.py.
"""

from __future__ import annotations

from ml_collections import ConfigDict


def sequence_config(
  *,
  image_size: int = 256,
  patch_size: int = 16,
  length: int = 4096,
  max_frames: int = 4,
  codebook_size: int = 64000,
  rgb_codes: int = 4,
  depth_codes: int = 2,
  flow_codes: int = 2,
  value_ids: str = "per_modality",
) -> ConfigDict:
  return ConfigDict(
    dict(
      image_size=image_size,
      patch_size=patch_size,
      length=length,  # tokens per training sequence, exactly (no padding)
      max_frames=max_frames,  # frame slots t in [0, max_frames)
      # codebook_size = prod(FSQ levels): 64000 for the paper's (8, 8, 8, 5, 5, 5).
      modalities=dict(
        rgb=dict(n_codes=rgb_codes, codebook_size=codebook_size),
        depth=dict(n_codes=depth_codes, codebook_size=codebook_size),
        flow=dict(n_codes=flow_codes, codebook_size=codebook_size),
      ),
      value_ids=value_ids,  # "per_modality": code positions share ids; "per_code": disjoint
      vocab_multiple=128,  # vocab_size padded up to a multiple (TPU-friendly embedding/head)
      unsupervised_slots=1,  # frame slots whose tokens are never targets (the first frame)
    )
  )


def keep_caps(
  rgb_first=(1.0, 1.0), rgb_rest=(0.25, 1.0), depth_first=(0.25, 1.0), depth_rest=(0.0, 1.0), flow=(0.1, 1.0)
) -> dict:
  """Hard caps on the kept fraction of a segment's patches (the allocator stays inside them)."""
  return dict(rgb_first=rgb_first, rgb_rest=rgb_rest, depth_first=depth_first, depth_rest=depth_rest, flow=flow)


def rgb_render_rule(data) -> dict | bool:
  """experiments.preprocess's rgb_render argument from a data section: False, or the rule's fields."""
  if not data.get("rgb_evidence", False):
    return False
  from geometry import EvidenceRule

  return EvidenceRule.from_fields(data.get("rgb_gap_px", 1), data.get("rgb_depth_jump", 0.0)).as_dict()


def data_config(*, store: str = "runs/quickstart/store", global_batch: int = 16, seed: int = 0) -> ConfigDict:
  return ConfigDict(
    dict(
      store=store,  # token store path or kvstore URL (gs://...)
      seed=seed,  # example = f(seed, epoch, index)
      global_batch=global_batch,  # sequences per step over all hosts
      num_epochs=0,  # 0: repeat forever (each epoch reshuffled)
      # experiments.preprocess: also store flow over 2..flow_gaps frames (clips whose geometry
      # gives it); modes with flow then draw their gaps from the regimes below, up to this.
      flow_gaps=1,
      # What the flow codes are relative to (geometry.flow_reference): "image", the paper's image
      # flow; "static", the flow minus that of a still world (the camera's share, from the depth
      # and poses), so zero codes mean "still in the world". The store, the training sequences
      # and the simulator (simulator.flow_reference) must agree; each checks.
      flow_reference="image",
      # Target-RGB evidence rendered by Gamma (data_pipeline/rgb_render.py): experiments.
      # preprocess stores it over gaps 1..flow_gaps, and modes with an `rgb_evidence`
      # (source slot, target slot) pair give Psi those codes on the patches Gamma renders
      # reliably, as the simulator's rgb_evidence="geometry" prompt does.
      rgb_evidence=False,
      # The evidence rule the renders are stored under (geometry.EvidenceRule; the simulator's
      # rgb_gap_px / rgb_depth_jump must match): gaps up to 2 x rgb_gap_px pixels closed,
      # rgb_depth_jump > 0 refuses patches with a larger relative depth step.
      rgb_gap_px=1,
      rgb_depth_jump=0.0,
      worker_count=2,  # grain worker processes per host (0: in the main process)
      worker_buffer_size=2,  # batches each worker prefetches
      read_threads=2,  # threads per worker reading and building examples
      depth_before_rgb_prob=0.5,  # per frame: depth segment before (else after) its RGB
      modes=dict(
        # P3Sim's conditioning chain: I0, D0, F01, D1, I1 (+ more frames), partial keeps.
        rgb_depth_flow=dict(prob=0.4, modalities="rgb,depth,flow", frames=(2, 3, 4), keep=keep_caps()),
        rgb_depth=dict(prob=0.3, modalities="rgb,depth", frames=(2, 3, 4), keep=keep_caps()),
        rgb_flow=dict(prob=0.1, modalities="rgb,flow", frames=(2, 3, 4), keep=keep_caps()),
        # Mostly RGB video. No exact-length RGB-only sequence exists at 4096 or 8192
        # (not multiples of 5), so a sliver of depth closes the count.
        rgb_video=dict(
          prob=0.2,
          modalities="rgb,depth",
          frames=(3, 4),
          keep=keep_caps(rgb_rest=(0.5, 1.0), depth_first=(0.0, 0.25), depth_rest=(0.0, 0.25)),
        ),
        # Partial dynamics (simulator/partial.py): flow on a few patches, very sparse target
        # depth, as the collision / agents / deformable prompts give (data_pipeline/recipe_stats.py).
        partial_dynamics=dict(
          prob=0.1, modalities="rgb,depth,flow", frames=(3, 4), keep=keep_caps(depth_rest=(0.0, 0.15), flow=(0.0, 0.25))
        ),
      ),
      # Gap between consecutive chosen clip frames, uniform in [min, max] (shrunk to fit the
      # clip). Modes with flow always use gap 1 (the store has flow between adjacent frames).
      regimes=dict(
        adjacent=dict(prob=0.4, gap=(1, 1)),
        near=dict(prob=0.4, gap=(1, 3)),
        far=dict(prob=0.2, gap=(2, 6)),
      ),
    )
  )


def vocab_fields(seq_cfg: ConfigDict) -> tuple[int, int]:
  """(vocab_size, num_token_types) for the model config."""
  from p3sim_jax.sequence import Vocabulary

  v = Vocabulary.from_config(seq_cfg)
  return v.vocab_size, v.num_token_types
