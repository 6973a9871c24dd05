"""Marching cubes of a sampled field on an axis-aligned grid, kept up to date block by block.

    surface = BlockIsosurface()
    verts, faces = surface.update(field)   # index space; only blocks with a changed node rerun

The grid's cells are cut into cubes of `block` cells. Each block's triangles come from
marching cubes on its own nodes (block + 1 per axis, shared with its neighbours). Marching
cubes is cell-local, so the blocks together give the triangles of one pass over the whole
grid: the same faces, wound the same way (front faces towards positive values, as
isosurface.free_space_boundary), with float32 vertices rounded at grid scale as that pass
does (they agree to the last bit or two). A vertex on a block seam is computed once per
block and welded (the vertex order differs from one pass's). An update compares the new field with the previous one and
reruns only the blocks with a changed node, so a view that carves a few percent of a grid
pays for a few of its blocks, not the whole grid.
"""

from __future__ import annotations

import numpy as np
from skimage import measure

_EMPTY = (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
BLOCK = 16  # cells per block side


def _block_marching_cubes(sub: np.ndarray, corner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Triangles of one block (nodes `sub`, first node at grid index `corner`), in grid indices;
  the block has a node above the level and one at or below it (see _crossing_blocks)."""
  try:
    verts, faces, _, _ = measure.marching_cubes(sub, level=0.0, allow_degenerate=False)
  except RuntimeError:  # "No surface found": every crossing triangle was degenerate
    return _EMPTY
  # Whole-grid marching cubes returns float32 grid indices and drops the triangles whose
  # float32 vertices coincide (a node at or within rounding of the level puts the vertices
  # of several edges on one point). Do the same at grid, not block, scale: a vertex 1e-15
  # from a seam is on it.
  verts = (verts.astype(np.float64) + corner).astype(np.float32)
  a, b, c = (verts[faces[:, i]] for i in range(3))
  keep = ~((a == b).all(1) | (b == c).all(1) | (a == c).all(1))
  return verts.astype(np.float64), faces[keep].astype(np.int32)


def _crossing_blocks(field: np.ndarray, block: int) -> np.ndarray:
  """(blocks per axis) bool: blocks that can hold triangles. skimage counts a node exactly at
  the level as below it, so that takes a node above 0 and one at or below 0 (without both,
  marching cubes finds nothing and would raise)."""
  above = field > 0
  return _any_per_block(above, block) & _any_per_block(~above, block)


def _any_per_block(changed: np.ndarray, block: int) -> np.ndarray:
  """(blocks per axis) bool: blocks with a true node, seams (shared nodes) included."""
  out = changed
  for axis in range(3):
    n = out.shape[axis]
    starts = np.arange(0, n - 1, block)
    reduced = np.logical_or.reduceat(out, starts, axis=axis)  # nodes [b*B, (b+1)*B), last to the end
    if len(starts) > 1:  # block b also owns node (b+1)*B, the first node of block b+1
      seam = np.take(out, starts[1:], axis=axis)
      head = [slice(None)] * 3
      head[axis] = slice(0, len(starts) - 1)
      reduced[tuple(head)] |= seam
    out = reduced
  return out


class BlockIsosurface:
  """The zero level set of a field that changes in place, remeshed where it changed."""

  def __init__(self, block: int = BLOCK):
    if int(block) < 1:
      raise ValueError(f"block must be >= 1, got {block}")
    self.block = int(block)
    self._field: np.ndarray | None = None
    self._blocks: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    self._mesh = _EMPTY
    self.blocks_meshed = 0  # marching-cubes calls so far (blocks rerun), for tests and benches

  def update(self, field: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 in index space, faces (F, 3) int32) of field's zero level set.
    The field is kept (not copied) to compare with the next one: do not modify it after."""
    field = np.asarray(field, np.float32)
    if field.ndim != 3 or min(field.shape) < 2:
      raise ValueError(f"field must be 3-D with at least 2 nodes per axis, got shape {field.shape}")
    b = self.block
    if self._field is None or self._field.shape != field.shape:
      self._blocks = {}
      nb = [-(-(n - 1) // b) for n in field.shape]
      dirty = np.ones(nb, bool)
    else:
      dirty = _any_per_block(field != self._field, b)
      if not dirty.any():
        return self._mesh
    self._field = field
    crossing = _crossing_blocks(field, b)
    for i, j, k in zip(*np.nonzero(dirty & ~crossing)):
      self._blocks.pop((int(i), int(j), int(k)), None)
    for i, j, k in zip(*np.nonzero(dirty & crossing)):
      lo = np.array([i, j, k]) * b
      sub = field[lo[0] : lo[0] + b + 1, lo[1] : lo[1] + b + 1, lo[2] : lo[2] + b + 1]
      verts, faces = _block_marching_cubes(sub, lo)
      self.blocks_meshed += 1
      key = (int(i), int(j), int(k))
      if len(faces):
        self._blocks[key] = (verts, faces)
      else:
        self._blocks.pop(key, None)
    self._mesh = self._concatenate(field)
    return self._mesh

  def _concatenate(self, field):
    # As isosurface.free_space_boundary: a field without both signs has no boundary.
    if not self._blocks or not (field.max() > 0 and field.min() < 0):
      return _EMPTY
    parts = [self._blocks[key] for key in sorted(self._blocks)]
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    verts = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + np.int32(o) for (_, f), o in zip(parts, offsets)])
    # A seam vertex comes once from each block that shares it, at exactly the same (float32-
    # rounded) point: weld them, so the mesh is connected across seams as one pass's is (a
    # mesh written and read back, which merges them, keeps its vertex count).
    verts, inverse = np.unique(verts, axis=0, return_inverse=True)
    return verts, inverse.reshape(-1).astype(np.int32)[faces]
