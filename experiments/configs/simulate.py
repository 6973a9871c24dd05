"""One simulator task (experiments/simulate.py): known dynamics (nvs, rigid, joint), partial
dynamics (collision, agents, deformable), amodal completion, scene and object extraction.

    python -m experiments.simulate --task collision --workdir runs/tiny --out runs/simulate_collision

The model blocks are the rollout config's (experiments/configs/rollout.py): `pretrain` must
match the pretraining run, `codecs` its token store.
"""

from ml_collections import ConfigDict

from experiments.configs import rollout


def get_config() -> ConfigDict:
  base = rollout.get_config()
  c = ConfigDict()
  c.pretrain = base.pretrain
  c.workdir = base.workdir
  c.step = 0  # checkpoint step; 0 = latest
  c.codecs = base.codecs
  c.simulator = base.simulator
  c.sampler_mesh = base.sampler_mesh
  c.task = "collision"  # nvs | rigid | joint | deformable | collision | agents | amodal | scene | object
  c.index = 0  # which held-out synthetic clip of the task's family
  c.frames = 4  # clip frames (the rollout predicts frames 1..steps)
  c.steps = 2  # rollout steps (GIF); partial tasks: chained steps from each prediction
  c.samples = 2  # futures per step (S)
  c.seed = 0
  c.source_depth = True  # partial dynamics: prompt D_0 (the paper's partial pathway omits it)
  c.mesh_format = "ply"  # scene / object / amodal exports: ply | glb
  c.out = ""  # default: WORKDIR/simulate_<task>_<index>
  # A user's frame instead of a synthetic clip (all paths; empty rgb = use the synthetic clip).
  c.input = ConfigDict(
    dict(
      rgb="",  # PNG/JPEG, resized to the model's size is NOT done: it must be image_size square
      depth="",  # .npy (H, W) z-depth, same units as the motions
      seg="",  # .npy (H, W) int labels (0 = background); needed for labels / amodal / object
      K="",  # .npy (3, 3); empty: from fov_deg
      fov_deg=60.0,
      points="",  # JSON [[x, y, dx, dy, dz], ...]: pixel and world displacement (deformable, pushes)
      known="",  # JSON {"label": [16 numbers, row-major 4x4 SE(3)]}: motions that are given
      deformable="",  # comma list of labels without an SE(3)
      label=-1,  # object of interest (amodal, object); -1: the largest
      camera_move="0,0,0",  # camera translation per step in its own frame (x right, y down, z forward)
    )
  )
  return c
