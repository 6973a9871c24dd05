"""A stand-in token source with the batch structure of docs/interfaces.md "Batches for Psi".

SYNTHETIC pointer-value sequences (not the pipeline's data): used until/unless the grain
loader over the token store is configured, and by tests. Each sequence has a hidden
integer "scene" (an offset and a per-frame horizontal shift); the value codes of a patch are
a fixed function of the scene, the patch's (x, y), the frame and the code index, so a
model that attends to earlier tokens can learn them. Patches appear in random order per
(frame, modality) segment (LRAS-like), each as one pointer then its value codes.

Deterministic and resumable: batch n is a pure function of (seed, n, row), so the whole
iterator state is {"next_index": n}, and each process builds only its own rows.
"""

from __future__ import annotations

import jax
import numpy as np

# token types: 0 = pointer, then one per value modality
MODALITIES = (("rgb", 4), ("depth", 2))
TYPE_NAMES = ("pointer",) + tuple(m for m, _ in MODALITIES)


class SyntheticTokenSource:
  def __init__(
    self, *, seed: int, global_batch: int, grid: int = 4, frames: int = 3, codebook: int = 64, sharding=None
  ):
    self.seed, self.global_batch = int(seed), int(global_batch)
    self.grid, self.frames, self.codebook = int(grid), int(frames), int(codebook)
    self.sharding = sharding
    self.next_index = 0
    self.num_pointers = len(MODALITIES) * frames * grid * grid
    self.vocab_size = self.num_pointers + len(MODALITIES) * codebook
    self.num_token_types = len(TYPE_NAMES)
    self.type_names = TYPE_NAMES

  # -- iterator state (saved in the checkpoint next to the train state) ---------------------
  def get_state(self) -> dict:
    return {"next_index": int(self.next_index), "seed": self.seed}

  def set_state(self, state: dict) -> None:
    if int(state.get("seed", self.seed)) != self.seed:
      raise ValueError(f"checkpointed data seed {state['seed']} != configured seed {self.seed}")
    self.next_index = int(state["next_index"])

  # -- batches --------------------------------------------------------------------------------
  def sequence(self, index: int, row: int, seq_len: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([self.seed, index, row])
    g, cb = self.grid, self.codebook
    offset, shift = rng.integers(0, cb), rng.integers(1, g)
    out = {k: [] for k in ("tokens", "positions", "modality", "loss_weights")}
    n = 0
    while n < seq_len:
      for frame in range(self.frames):
        for m in (1, 0):  # a frame's depth (frames >= 1), then its RGB
          codes = MODALITIES[m][1]
          if m == 1 and frame == 0:
            continue
          for patch in rng.permutation(g * g):
            y, x = divmod(int(patch), g)
            ptr = (m * self.frames + frame) * g * g + patch
            value_base = self.num_pointers + m * cb
            w = 0.0 if frame == 0 else 1.0
            out["tokens"].append(ptr)
            out["positions"].append((x, y, frame, 0))
            out["modality"].append(0)
            out["loss_weights"].append(0.0)
            for c in range(codes):
              v = (offset + 3 * ((x + frame * shift) % g) + 5 * y + 7 * c + 11 * m) % cb
              out["tokens"].append(value_base + v)
              out["positions"].append((x, y, frame, 1 + c + 4 * m))
              out["modality"].append(1 + m)
              out["loss_weights"].append(w)
            n += 1 + codes
      # a long sequence repeats the scene's frames (the grid is small)
    return {
      "tokens": np.asarray(out["tokens"][:seq_len], np.int32),
      "positions": np.asarray(out["positions"][:seq_len], np.int32),
      "modality": np.asarray(out["modality"][:seq_len], np.int32),
      "loss_weights": np.asarray(out["loss_weights"][:seq_len], np.float32),
    }

  def local_rows(self) -> range:
    p, n = jax.process_index(), jax.process_count()
    per = self.global_batch // n
    return range(p * per, (p + 1) * per)

  def host_batch(self, index: int, seq_len: int) -> dict[str, np.ndarray]:
    rows = [self.sequence(index, r, seq_len) for r in self.local_rows()]
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}

  def next_batch(self, seq_len: int) -> dict:
    local = self.host_batch(self.next_index, seq_len)
    self.next_index += 1
    if self.sharding is None:
      return local
    return {k: jax.make_array_from_process_local_data(self.sharding, v) for k, v in local.items()}
