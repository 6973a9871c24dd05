"""Multi-step rollouts: every predicted frame is fused into the persistent scene memory, so
the next step's Gamma sees every frame so far (main text, "Persistent Scene Memory Module").

    run = simulator.start(first_frame)            # integrates frame 0 (observed depth)
    out = run.step(target_pose_1, motions_0to1, key=1)
    out = run.step(target_pose_2, motions_1to2, key=2)
    run.memory.frames                             # 3; run.frames[-1] is the latest prediction

Step t uses I_0 in slot 0, the latest frame (I_{t-1}, D_{t-1}) in slot 1 and predicts slot 2
(supplementary: D_2 ~ Psi(I_0, I_1, D_1, F_12, D_2^sparse), "I_1 is continually replaced by
the frame closest to the current target"); the first step is the plain two-slot pathway.
`motions` are always previous frame -> target, as in SceneMemory.integrate.
Several rollouts (clips, or independent futures of one clip) step together in one batched
sampler call with `step_rollouts(runs, poses, motions, keys)`.
"""

from __future__ import annotations

import jax

from geometry import SceneMemory, validation
from p3sim_jax.simulator.frame import Frame, check_frame, check_motions, compose_motions
from p3sim_jax.simulator.types import Observation, StepItem


class Rollout:
  def __init__(self, simulator, first: Frame):
    self.simulator = simulator
    cfg = simulator.config
    first = check_frame(
      first.rgb, first.depth, first.K, first.pose, first.seg, size=simulator.image_size, name="first frame"
    )
    self.memory = SceneMemory(cfg.memory)
    self.memory.integrate(first.depth, first.K, first.pose, first.seg, None, rgb=self._colour(first))
    self.frames: list[Frame] = [first]
    self.motions_since_first = None  # the objects' world motions, first frame -> latest (None: static)
    self.results = []

  def _colour(self, frame: Frame):
    """The frame's colour for the memory when the step renders RGB (evidence or composite):
    the memory keeps colour per fused surface, so Gamma colours a target from every frame so far."""
    return frame.rgb if self.simulator.config.renders_rgb else None

  @property
  def uses_anchor(self) -> bool:
    return self.simulator.config.anchor_first_frame and len(self.frames) > 1 and self.simulator.vocab.max_frames >= 3

  def next_item(self, target_pose, motions=None, *, key=0) -> StepItem:
    """The next step as a StepItem: from the latest frame, Gamma from the scene memory (or
    the frame, per the config), the first frame as the anchor."""
    target_pose = validation.check_se3("target_pose", target_pose)
    motions = check_motions(motions)
    cond = None
    if self.simulator.config.conditioning == "memory":
      cond = self.memory.geometrize(target_pose, motions, beyond_hidden=self.simulator.config.beyond_hidden)
    anchor = self.frames[0].rgb if self.uses_anchor else None
    # The splat fallback's frame: the observed first one (the later sources are Psi's frames).
    observation = Observation(self.frames[0], compose_motions(self.motions_since_first, motions))
    return StepItem(
      self.frames[-1], target_pose, motions, key=key, anchor_rgb=anchor, conditioning=cond, observation=observation
    )

  def accept(self, item: StepItem, out, keep: int = 0) -> None:
    """Continue with sample `keep` of the step `item` predicted: into the memory and the frames."""
    frame = Frame(out.rgb[keep], out.depth[keep], item.source.K, item.target_pose, out.seg)
    self.memory.integrate(frame.depth, frame.K, frame.pose, frame.seg, item.motions, rgb=self._colour(frame))
    self.motions_since_first = compose_motions(self.motions_since_first, item.motions)
    self.frames.append(frame)
    self.results.append(out)

  def step(self, target_pose, motions=None, *, key=0, num_samples: int = 1, keep: int = 0):
    """Predict the next frame, integrate sample `keep` into the memory, return the StepResult."""
    [out] = step_rollouts([self], [target_pose], [motions], [key], num_samples=num_samples, keep=keep)
    return out

  def run(self, target_poses, motions_per_step, *, key=0, num_samples: int = 1, progress=None):
    """Steps over (T, 4, 4) poses and T motions (each previous -> target); key folded per step."""
    base = jax.random.key(key) if isinstance(key, int) else key
    if len(target_poses) != len(motions_per_step):
      raise ValueError(f"{len(target_poses)} target poses but {len(motions_per_step)} motions")
    outs = []
    for i, (pose, motions) in enumerate(zip(target_poses, motions_per_step)):
      outs.append(self.step(pose, motions, key=jax.random.fold_in(base, i), num_samples=num_samples))
      if progress is not None:
        progress(i, outs[-1])
    return outs


def step_rollouts(
  rollouts, target_poses, motions, keys, *, num_samples: int = 1, keep: int = 0, pad_to: int | None = None
) -> list:
  """One step of each rollout (all of one simulator), sampled in one batched call
  (Simulator.step_many); each continues with its sample `keep`. Rollout i gets exactly what
  `rollouts[i].step(target_poses[i], motions[i], key=keys[i], ...)` would give it."""
  if not rollouts:
    raise ValueError("step_rollouts: no rollouts")
  if not len(rollouts) == len(target_poses) == len(motions) == len(keys):
    raise ValueError(
      f"{len(rollouts)} rollouts need as many target poses, motions and keys "
      f"(got {len(target_poses)}, {len(motions)}, {len(keys)})"
    )
  sim = rollouts[0].simulator
  if any(r.simulator is not sim for r in rollouts):
    raise ValueError("step_rollouts: the rollouts must share one simulator")
  if not 0 <= keep < num_samples:
    raise ValueError(f"keep must index one of the {num_samples} samples, got {keep}")
  items = [r.next_item(p, m, key=k) for r, p, m, k in zip(rollouts, target_poses, motions, keys)]
  outs = sim.step_many(items, num_samples=num_samples, pad_to=pad_to)
  for r, item, out in zip(rollouts, items, outs):
    r.accept(item, out, keep)
  return outs
