"""Amodal completion (main text, "Amodal Completion"): remove an object and predict what lies
behind it, in the same view; and the object-centric novel views that complete the object.

Removing label L from the source frame: its pixels lose their depth (that space becomes
unobserved, so Gamma cannot see through it: target rays that pass there are invalid and
their depth is queried), its patches leave the RGB and depth context (the model must not
copy the object), and its pixels become background (label 0). In the same view with a
static scene the flow is known everywhere (zero: nothing moves, not even what is hidden),
so the prompt is I_src and D_src off the object, zero flow on every patch, Gamma's sparse
depth; queries: the target depth Gamma lacks (the hidden surface), then every RGB patch.

    out = amodal_step(partial_dynamics, frame, label=3, key=0, num_samples=2)
    out.rgb[:, removed]  # what the model puts where the object was

`orbit_poses` gives the cameras of the object-centric novel views (a Rollout around the
object, known dynamics: the scene is static), whose memory completes the object's mesh.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from p3sim_jax.simulator.frame import Frame, check_frame
from p3sim_jax.simulator.partial import PartialDynamics
from p3sim_jax.simulator.types import PartialStepResult


@dataclasses.dataclass
class AmodalResult:
  step: PartialStepResult
  removed: np.ndarray  # (H, W) bool: the object's source pixels
  hidden_patches: np.ndarray  # (G, G) bool: context patches withheld (they showed the object)

  @property
  def rgb(self):
    return self.step.rgb

  @property
  def depth(self):
    return self.step.depth


def remove_object(source: Frame, label: int) -> tuple[Frame, np.ndarray]:
  """(the frame with `label` removed: depth 0 and label 0 on its pixels, its pixel mask)."""
  if source.seg is None:
    raise ValueError("amodal completion needs the source labels (seg) to know what to remove")
  label = int(label)
  if label == 0:
    raise ValueError("label 0 is the background: pick an object label to remove")
  removed = source.seg == label
  if not removed.any():
    raise ValueError(f"label {label} is not in the source labels {sorted(int(v) for v in np.unique(source.seg))}")
  depth = np.where(removed, 0.0, source.depth).astype(np.float32)
  seg = np.where(removed, 0, source.seg).astype(np.int32)
  return Frame(source.rgb, depth, source.K, source.pose, seg), removed


def amodal_step(pd: PartialDynamics, source: Frame, label: int, *, key=0, num_samples: int = 1) -> AmodalResult:
  """Remove `label` and predict the same view without it."""
  sim = pd.sim
  source = check_frame(source.rgb, source.depth, source.K, source.pose, source.seg, size=sim.image_size)
  frame, removed = remove_object(source, label)
  patch, g = sim.vocab.patch_size, sim.vocab.grid
  hidden = removed.reshape(g, patch, g, patch).any(axis=(1, 3))
  known = {int(lab): np.eye(4) for lab in np.unique(frame.seg)}
  cond = sim.condition(frame, frame.pose, known)
  # Same camera, static scene: every source pixel stays where it is, seen or not.
  cond = dataclasses.replace(cond, flow=np.zeros_like(cond.flow), flow_valid=np.ones_like(cond.flow_valid))
  step = pd.step(
    frame,
    frame.pose,
    known,
    key=key,
    num_samples=num_samples,
    context_keep=~hidden,
    conditioning=cond,
    sample_flow=False,
  )
  return AmodalResult(step, removed, hidden)


def orbit_poses(source_pose: np.ndarray, centre: np.ndarray, degrees, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """(N, 4, 4) cameras that orbit `centre` about the world `up` axis by each angle, looking at it."""
  source_pose = np.asarray(source_pose, np.float64)
  up = np.asarray(up, np.float64) / np.linalg.norm(up)
  out = []
  for deg in np.atleast_1d(degrees):
    a = np.deg2rad(float(deg))
    # Rodrigues rotation about `up` through `centre`: the rig turns, keeping its look at the centre.
    k = np.array([[0, -up[2], up[1]], [up[2], 0, -up[0]], [-up[1], up[0], 0]])
    R = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    pose = np.eye(4)
    pose[:3, :3] = R @ source_pose[:3, :3]
    pose[:3, 3] = centre + R @ (source_pose[:3, 3] - centre)
    out.append(pose)
  return np.stack(out)


def object_centre(frame: Frame, label: int) -> np.ndarray:
  """World centroid of an object's visible pixels (back-projected depth)."""
  if frame.seg is None or not ((frame.seg == label) & (frame.depth > 0)).any():
    raise ValueError(f"label {label} has no pixels with depth in the frame")
  rows, cols = np.nonzero((frame.seg == label) & (frame.depth > 0))
  cam = np.stack([cols, rows, np.ones_like(rows)], -1) @ np.linalg.inv(frame.K).T * frame.depth[rows, cols][:, None]
  return (cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]).mean(axis=0)
