"""HLQ RGB tokenizer: 4 codes per 16x16 patch, l1 + LPIPS perceptual + coarse l1 (1e-2).

  python -m experiments.train_tokenizer --config experiments/configs/hlq_rgb.py
  python -m experiments.train_tokenizer --config experiments/configs/hlq_rgb.py:quick

`base_config(modality)` is shared by hlq_depth.py and hlq_flow.py. Variants:
  (none)  the default CPU run (3000 steps, ~30 min on this 2-core machine when it is not shared)
  quick   a few minutes: a smaller net, fewer clips and steps (the README's quickstart; RGB keeps LPIPS)
  v5e     (RGB only) the paper's settings on a TPU v5e-8: batch 512 of 256 px random resized
          crops from an image dataset, the default networks, 4 codes of (8,8,8,5,5,5), l1 +
          DINOv2; data parallel over the 8 chips. `python -m experiments.plan --config
          experiments/configs/hlq_rgb.py:v5e` compiles its step ahead of time (docs/tokenizers.md)

Training runs on Psi's stack (p3sim_jax/train/): `mesh` is the same (data, fsdp, tensor) mesh and
logical-axis rules as experiments/configs/base.py's, `checkpoint` the same orbax Checkpointer.
"""

from ml_collections import ConfigDict

V5E_HBM_BYTES = int(15.75 * 2**30)  # what libtpu lets a v5e chip's program use (of its 16 GiB)

N_CODES = {"rgb": 4, "depth": 2, "flow": 2}


def base_config(modality: str, variant: str | None = None) -> ConfigDict:
  c = ConfigDict()
  c.workdir = f"runs/hlq_{modality}"
  c.codec_dir = ""  # "" = <workdir>/codec
  c.seed = 0

  c.model = ConfigDict(
    dict(
      modality=modality,
      patch=16,
      n_codes=N_CODES[modality],
      levels=(8, 8, 8, 5, 5, 5),
      encoder_widths=(32, 64, 128),
      encoder_blocks=(1, 1, 0),
      encoder_hidden=256,
      decoder_grid_width=192,
      decoder_grid_blocks=1,
      decoder_widths=(128, 64),
      coarse_cells=2,
      coarse_hidden=128,
      disparity_scale=0.6,
      min_disparity=1e-3,
      flow_scale=0.125,
      compute_dtype="bfloat16",
    )
  )

  c.loss = ConfigDict(
    dict(
      recon="l2" if modality == "flow" else "l1",
      coarse_weight=1e-2,
      perceptual_weight=0.1 if modality == "rgb" else 0.0,
      # "dinov2:DIR" (a local transformers save_pretrained DINOv2, as the paper), "lpips" or
      # "lpips_alexnet:PATH"; "" = perceptual_network / perceptual_checkpoint (LPIPS AlexNet)
      perceptual="",
      perceptual_network="lpips_alexnet",
      perceptual_checkpoint="",
      relative_weight=1.0 if modality == "depth" else 0.0,
      relative_floor=0.02,
    )
  )

  c.data = ConfigDict(
    dict(
      clips_dir="",  # "" = generate synthetic clips (cached in cache_dir)
      # rgb: an image dataset (a folder such as ImageNet's train/, a file list, or ArrayRecord
      # shards from experiments.pack_images); alone it replaces the clips (see mix)
      images="",
      image_heldout=64,  # images set aside for evaluation (centre crops at `size`)
      image_scale=(0.25, 1.0),  # random resized crops to `crop` (else `size`): area fraction
      image_ratio=(0.75, 1.3333),  # and aspect-ratio range
      image_threads=2,  # grain's reading threads (the order does not depend on them)
      mix="",  # "images=0.8,clips=0.2": per-row source weights ("" = images if given, else clips)
      heldout_fraction=0.125,  # with clips_dir: seeded split of the listed clips
      max_clips=0,  # with clips_dir: use a seeded subset of this many clips (0 = all)
      flow_gaps=1,  # flow: also frames t -> t+g for g = 2..flow_gaps (as data.flow_gaps stores them)
      size=128,
      frames=8,
      train_clips=48,
      train_seed=0,  # synthetic: seeds [train_seed, train_seed + n)
      heldout_clips=6,
      heldout_seed=1_000_000,
      cache_dir="runs/synthetic_cache",
      flip=True,
      crop=64,
    )
  )  # train on random 64x64 crops (0 = full frames); eval full

  c.train = ConfigDict(
    dict(
      # The run is `steps` steps and the lr schedule follows steps alone, so the same config
      # and data give the same codec bit for bit whatever the machine's load. 3000 steps are
      # about 30 minutes on this 2-core CPU (0.4-0.6 s per step).
      steps=3000,
      batch_size=16,
      lr=2e-3,
      warmup=100,
      weight_decay=0.0,
      grad_clip=1.0,
      log_every=50,
      eval_every=500,
      eval_batch_size=16,
      # > 0: a wall-time budget that picks the number of steps once, before training (it
      # times budget_probe_steps steps; `steps` stays the cap) and records the choice in
      # WORKDIR/step_plan.json and summary.json; a resumed run reuses it.
      max_minutes=0.0,
      budget_probe_steps=5,
      # > 0: stop at the first step boundary past this many minutes (checkpointed, resumable;
      # the schedule is not annealed then, and summary.json says so).
      stop_after_minutes=0.0,
      image_frames=4,  # held-out frames in the reconstruction image
    )
  )

  # Device mesh (p3sim_jax/parallel/, as Psi's): sizes of the (data, fsdp, tensor) axes,
  # one of them -1 (all remaining devices). The batch goes over (data, fsdp) by the "batch"
  # rule. The HLQ's weights carry no logical names: each one's widest channel dimension that
  # divides is named "embed", which the "embed" rule sends to fsdp, so fsdp > 1 shards the
  # parameters and optimizer state (FSDP, for large decoders) and fsdp = 1 replicates them
  # (data parallel). Weights of fewer than fsdp_min_size elements stay replicated. The network
  # has no tensor-parallel layers (tensor must be 1).
  c.mesh = ConfigDict(
    dict(
      data=-1,
      fsdp=1,
      tensor=1,
      fsdp_min_size=2**14,
      logical_axis_rules=dict(batch=("data", "fsdp"), embed="fsdp"),
    )
  )
  # Orbax checkpoints in WORKDIR/checkpoints (p3sim_jax/train/checkpoint.py): every `every`
  # steps and at the end, the newest `keep` kept (a resume falls back to an older one that
  # restores), written in the background when async_save; the data state is saved beside.
  c.checkpoint = ConfigDict(dict(every=500, keep=3, async_save=True))

  if variant == "quick":
    c.workdir = f"runs/hlq_{modality}_quick"
    c.model.encoder_widths, c.model.encoder_blocks = (32, 64, 96), (1, 1, 0)
    c.model.decoder_grid_width, c.model.decoder_widths = 128, (64, 32)
    c.data.train_clips, c.data.heldout_clips = 12, 2
    c.train.steps, c.train.batch_size, c.train.warmup = 200, 8, 20
    c.train.eval_every = c.checkpoint.every = 100
    # RGB keeps the LPIPS term (weight 0.1): on the quickstart's held-out frames it takes the
    # codec's LPIPS from 0.46 to 0.36 at equal training time (docs/tokenizers.md).
    if modality != "rgb":
      c.loss.perceptual_weight = 0.0
  elif variant == "v5e":
    if modality != "rgb":
      raise ValueError(f"the v5e variant is the RGB codec's (image datasets, DINOv2), not {modality!r}'s")
    set_v5e(c)
  elif variant not in (None, ""):
    raise ValueError(f"unknown variant {variant!r} (use nothing, 'quick' or 'v5e')")
  return c


def set_v5e(c: ConfigDict) -> None:
  """The paper's RGB quantizer run on a TPU v5e-8 (docs/tokenizers.md has its plan)."""
  c.workdir = "runs/hlq_rgb_v5e"
  # ArrayRecord shards (experiments.pack_images) on the TPU VM's disk: ImageNet's train set
  c.data.update(images="/mnt/data/imagenet_ar", size=256, crop=0, image_heldout=64, image_threads=32)
  c.loss.perceptual = "dinov2:/mnt/data/dinov2-small"  # a transformers save_pretrained copy
  # Not tuned: the paper trains until convergence and gives no schedule for the quantizers.
  c.train.update(steps=100_000, batch_size=512, lr=1e-3, warmup=2_000, log_every=100, eval_every=5_000)
  c.train.eval_batch_size = 64
  c.checkpoint.every = 2_000
  c.mesh.update(data=-1, fsdp=1)  # data parallel: 1.5M parameters fit every chip many times over
  # experiments.plan: the topology compiled for, the HBM per chip the plan is checked against,
  # the peak FLOP/s of a chip (0.0: the chip table's, by the topology's device kind), and the
  # DINOv2 the plan assumes when loss.perceptual's directory is not on this host (its
  # published architecture: shapes only, no weights are needed to compile)
  c.plan = ConfigDict(
    dict(topology="v5e:2x4", hbm_bytes=V5E_HBM_BYTES, peak_flops_per_device=0.0, perceptual_architecture="small")
  )


def get_config(variant: str | None = None) -> ConfigDict:
  return base_config("rgb", variant)
