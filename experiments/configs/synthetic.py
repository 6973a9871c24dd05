"""Synthetic world generation (experiments.make_synthetic)."""

from ml_collections import ConfigDict


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.out = "runs/synthetic/clips"
  c.clips = 16
  c.seed = 0  # clip i has seed `seed + i`: the same clip whatever the count
  c.contact_sheet = ""  # PNG path; empty = none
  c.contact_sheet_clips = 4
  # Comma list of clip families, assigned round-robin by clip index: "procedural" (scripted
  # motion, scene.py) and the MuJoCo ones (families.py): collision, drop, agents, deformable.
  c.families = "procedural"
  # Processes rendering clips at once (0: one per CPU). Clips depend only on their seeds, so
  # the output is the same for any count.
  c.workers = 1
  c.world = ConfigDict()
  c.world.size = 128
  c.world.frames = 8
  c.world.min_objects = 2
  c.world.max_objects = 8
  c.world.static_object_prob = 0.3
  c.world.max_speed = 0.1
  c.world.max_spin_deg = 8.0
  c.world.supersample = 2  # RGB anti-aliasing (1 = point-sampled renders, as before)
  c.world.patterns = "checker,noise,stripes,gradient"  # texture patterns drawn from (comma list)
  return c
