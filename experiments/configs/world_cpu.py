"""The reference recipe: a Psi that learns the synthetic world on a 2-core CPU, and the same
recipe scaled to one GPU (the scaling study of docs/results.md §3).

    make world-cpu                                   # clips, codecs, stores, Psi, evaluation
    python -m experiments.pretrain --config experiments/configs/world_cpu.py:s \
        --workdir runs/world/psi_s --cpu_devices=1   # the Psi stage alone (resumable)

Variants are model sizes (one recipe, only the width and depth change): `s` (1.8M
parameters, the default: the scaling study's best at every budget measured here), `m`
(7.0M), `l` (18.2M), and `gpu` (98M, same data and code, for one GPU: `--cpu_devices=0`
there). `experiments.scaling` trains s/m/l at several FLOP budgets (docs/results.md §3.1). The
default 1,500 steps of `s` (3.5e14 FLOPs) take about 80 minutes on this 2-core CPU.

The data is what the simulator asks of Psi (experiments/configs/common_sequence.py has the
generic recipe): 128 px, 2048-token sequences (so the simulator's whole step prompt fits:
1216 tokens for the two-slot step, 1536 with the anchor frame), flow stored over 1-7 frames
(data.flow_gaps: the benchmark jumps 3 and 7 frames), and two modes that reproduce the
simulator's prompts slot for slot (`sim_step`, `anchor_step`), beside the generic ones; with
data.rgb_evidence (on) those two give Psi Gamma's rendered target RGB on the patches it renders
reliably, as the simulator's rgb_evidence="geometry" does (docs/results.md §2). The flow codes
are relative to a still world (data.flow_reference="static", docs/design.md §8): a store built
before that (image flow) needs --config.data.flow_reference=image or a rebuild.
"""

from ml_collections import ConfigDict

from experiments.configs import base
from experiments.configs import common_sequence as cs

SIZES = {
  "s": dict(d_model=128, num_layers=4, num_heads=4, head_dim=32, mlp_dim=384),
  "m": dict(d_model=256, num_layers=6, num_heads=4, head_dim=64, mlp_dim=768),
  "l": dict(d_model=384, num_layers=8, num_heads=6, head_dim=64, mlp_dim=1152),
  "gpu": dict(d_model=768, num_layers=12, num_heads=12, head_dim=64, mlp_dim=2304),
}
FULL = (1.0, 1.0)
NONE = (0.0, 0.0)
# The simulator setting of the rollout / evaluation configs of this recipe (quickstart.py,
# rollout_world.py): Gamma's rendered target RGB as evidence (the model trains with it,
# data.rgb_evidence); the composite readout with the observed surfaces behind Gamma's hidden
# space, its seam blended over the 2 px outside the rendered pixels (which stay as rendered), and
# the source's point splat on the silhouette pixels between Gamma's meshes;
# Psi's target RGB decoded from its expected latents; in partial dynamics the colour of
# unknown-motion pixels carried along Psi's sampled flow, exactly still where Psi draws the
# zero field's flow codes; a 9 px median over Psi's decoded depth.
# docs/results.md §2 "Target RGB from the geometry" measures each against the paper's pathway
# (rgb_evidence="none", composite="none", rgb_readout="sample", depth_median_px=0) and chose the
# hidden-space gate (none), the seam, the static snap, the splat fallback and the median's size on
# a validation set.
BEST_SIMULATOR = dict(
  rgb_evidence="geometry",
  composite="observed",
  composite_seam="outside",
  composite_blend=2.0,
  composite_fallback="splat",
  rgb_readout="mean",
  carry_unknown=True,
  flow_static_snap=True,
  depth_median_px=9,
)


def data_modes() -> dict:
  keep = cs.keep_caps
  return dict(
    # I0 D0 | F01 D1 I1 | two more slots: Simulator.step's prompt, then more evidence.
    # Gamma's flow covers 5-100% of the patches; D1 is all there (evidence + queries).
    sim_step=dict(
      prob=0.35,
      modalities="rgb,depth,flow",
      frames=(4,),
      keep=dict(keep(), rgb_0=FULL, depth_0=FULL, flow_1=(0.05, 1.0), depth_1=FULL, rgb_1=FULL),
      depth_before_rgb=(0.0, 1.0, 0.5, 0.5),  # the simulator's order: I0 D0 | F D1 I1
      # With data.rgb_evidence: I1's patches Gamma renders from frame 0 are evidence (their
      # rendered codes), the rest are targets: I0 D0 | F [I1 rendered] D1 [I1 holes].
      rgb_evidence=(0, 1),
    ),
    # I_anchor | I_t-1 D_t-1 | F D_t I_t | one more slot: a rollout step after the first.
    anchor_step=dict(
      prob=0.2,
      modalities="rgb,depth,flow",
      frames=(4,),
      keep=dict(
        keep(),
        rgb_0=FULL,
        depth_0=NONE,
        flow_1=NONE,
        rgb_1=FULL,
        depth_1=FULL,
        flow_2=(0.05, 1.0),
        depth_2=FULL,
        rgb_2=FULL,
      ),
      depth_before_rgb=(0.5, 0.0, 1.0, 0.5),
      rgb_evidence=(1, 2),
    ),
    rgb_depth_flow=dict(prob=0.2, modalities="rgb,depth,flow", frames=(4,), keep=keep()),
    # (no RGB-video mode: with depth capped at 25% no 4-frame sequence fills 2048 tokens)
    rgb_depth=dict(prob=0.25, modalities="rgb,depth", frames=(4,), keep=keep()),
  )


def get_config(size: str = "s") -> ConfigDict:
  size = size or "s"
  if size not in SIZES:
    raise ValueError(f"unknown size {size!r}: one of {sorted(SIZES)}")
  c = base.get_config()  # experiments/configs/base.py documents every field
  # remat "none" and unrolled layers: host memory is plentiful, recomputation and the layer
  # scan's stacked residuals are pure overhead on a CPU (experiments/configs/small.py).
  c.model.update(dict(rope_theta=1000.0, coord_scale=(8.0, 8.0, 4.0, 11.0), remat="none", scan_layers=False))
  c.model.update(SIZES[size])
  base.set_sequence(c, image_size=128, length=2048, codebook_size=1000)
  c.data = cs.data_config(store="runs/world/store", global_batch=8)
  c.data.update(dict(source="pipeline", final_seq_len=0, final_seq_len_steps=0, worker_count=1, flow_gaps=7))
  # Target-RGB evidence rendered by Gamma in sim_step / anchor_step (docs/results.md §2 "Target RGB from
  # the geometry"); False trains the paper's pathway, where Psi sees no target RGB.
  c.data.rgb_evidence = True
  # Flow codes relative to a still world (geometry/flow_reference.py): Psi draws an object's own
  # motion, the camera's share comes from the geometry. On the quickstart's partial cases it lifts
  # collision / deformable by 2.9 / 4.9 dB, the known-motion cases within 0.1 dB (docs/results.md
  # §2.3.4); "image" trains the paper's flow tokens.
  c.data.flow_reference = "static"
  c.data.synthetic = base.get_config().data.synthetic
  c.data.modes = data_modes()
  c.data.regimes = dict(
    adjacent=dict(prob=0.3, gap=(1, 1)), near=dict(prob=0.4, gap=(1, 3)), far=dict(prob=0.3, gap=(2, 7))
  )
  c.train.update(dict(steps=1500, ce_chunk=512, log_every=10))
  c.schedule.update(dict(peak_lr=2e-3, total_steps=1500, warmup_steps=10, decay_steps=300))
  c.checkpoint.update(dict(every=100, keep=3))
  c.heldout.update(dict(store="runs/world/heldout_store", every=20, batches=4, seed=1))
  c.plan.topology = "v5e:2x2"
  # The clips behind the two stores (make world-cpu): seeds [train_seed, train_seed + train_clips)
  # for training, [heldout_seed, ...) for the held-out loss; both far from the synthetic
  # held-out cases' seeds (data_pipeline.synthetic.heldout.HELDOUT_CASES). tests/test_world_recipe.py
  # checks that no range overlaps another.
  c.world = ConfigDict(dict(train_seed=0, train_clips=2400, heldout_seed=5_000_000, heldout_clips=64, frames=8))
  if size == "gpu":  # MFU against the GPU's entry in the chip table (train.chip="auto")
    c.data.global_batch = 32
    c.schedule.peak_lr = 1e-3
  return c
