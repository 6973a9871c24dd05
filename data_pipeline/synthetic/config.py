"""Parameters of the synthetic world (all ranges are sampled per clip from the seed)."""

from __future__ import annotations

import dataclasses

from data_pipeline.synthetic.textures import PATTERNS, check_patterns

TRAJECTORIES = ("static", "pan", "dolly", "orbit", "mixed")
# Clip families simulated with MuJoCo (families.py); "procedural" (scene.py) is the scripted one.
PHYSICS_FAMILIES = ("collision", "drop", "agents", "deformable")
CLIP_FAMILIES = ("procedural",) + PHYSICS_FAMILIES  # generate_clip's `family`


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
  size: int = 128  # square resolution, 64-512
  frames: int = 8
  min_objects: int = 2
  max_objects: int = 8
  fov_deg: tuple[float, float] = (50.0, 70.0)
  # Probability of each camera trajectory, in TRAJECTORIES order.
  trajectory_probs: tuple[float, ...] = (0.1, 0.2, 0.2, 0.3, 0.2)
  static_object_prob: float = 0.3  # each object is static with this probability
  tumble_prob: float = 0.25  # a moving object also rotates about a random axis
  max_speed: float = 0.1  # object translation per frame, scene units
  max_spin_deg: float = 8.0  # object rotation per frame
  # RGB anti-aliasing: render at supersample x the size, box-filter down (1 = aliased point
  # samples, the renders before this option existed). Depth, labels and flow are unaffected.
  supersample: int = 2
  # Texture patterns surfaces and objects draw from (textures.PATTERNS: checker, noise,
  # stripes, gradient); a subset isolates one texture statistic (experiments.bench.texture_statistics).
  patterns: tuple[str, ...] = PATTERNS
  znear: float = 0.05
  zfar: float = 50.0

  def __post_init__(self):
    if not 16 <= self.size <= 1024:
      raise ValueError(f"size must be in [16, 1024], got {self.size}")
    if not 1 <= self.supersample <= 8:
      raise ValueError(f"supersample must be in [1, 8], got {self.supersample}")
    object.__setattr__(self, "patterns", check_patterns(self.patterns))
    if self.frames < 2:
      raise ValueError(f"frames must be >= 2 (flow needs two), got {self.frames}")
    if not 1 <= self.min_objects <= self.max_objects:
      raise ValueError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}")
    if len(self.trajectory_probs) != len(TRAJECTORIES) or abs(sum(self.trajectory_probs) - 1) > 1e-6:
      raise ValueError(f"trajectory_probs must be {len(TRAJECTORIES)} probabilities summing to 1")
