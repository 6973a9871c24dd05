"""SimulatorConfig: how a step turns Gamma's conditioning into a prompt and samples it."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from geometry import GeometrizerConfig, MemoryConfig
from geometry.flow_reference import check_reference

CONDITIONING = ("memory", "frame")
RGB_EVIDENCE = ("none", "geometry")
COMPOSITE = ("none", "covisible", "observed")
READOUTS = ("sample", "mean")
SEAMS = ("inside", "outside")  # composite.seam_composite
FALLBACKS = ("none", "splat")  # geometry.splat_fallback (composite.with_splat_fallback)


def sampling_preset(name: str) -> dict:
  """Sampling fields of a named setting: "paper" (temperature 1, top-p 0.9, top-k 1000, the
  supplementary's "Inference settings"), "greedy" (arg-max), or "t<x>" (temperature x with the
  paper's top-p and top-k, e.g. "t0.5")."""
  paper = dict(temperature=1.0, top_k=1000, top_p=0.9, greedy=False)
  if name == "paper":
    return paper
  if name == "greedy":
    return {**paper, "greedy": True}
  if name.startswith("t"):
    try:
      t = float(name[1:])
    except ValueError:
      t = -1.0
    if t > 0:
      return {**paper, "temperature": t}
  raise ValueError(f"unknown sampling preset {name!r}: 'paper', 'greedy' or 't<temperature>' (e.g. 't0.5')")


@dataclasses.dataclass(frozen=True)
class SimulatorConfig:
  # Sampling (supplementary "Inference settings": temperature 1.0, top-p 0.9, top-k 1000).
  temperature: float = 1.0
  top_k: int = 1000
  top_p: float = 0.9
  greedy: bool = False
  # Pathway (main text, "Flexible inference pathways"): D_1 ~ Psi(I_0, D_0, F, D_1^sparse)
  # for the depth patches Gamma could not supply, then I_1 ~ Psi(I_0, D_0, F, D_1).
  use_flow: bool = True  # prompt F_{0->1} (valid patches); False: depth-only pathway
  use_sparse_depth: bool = True  # prompt D_1^sparse (valid patches)
  sample_depth: bool = True  # query the missing D_1 patches before I_1 (else I_1 sees sparse D_1 only)
  # Multi-step (supplementary, scene description): I_0 stays in slot 0, the latest frame
  # (I_{t-1}, D_{t-1}) in slot 1, the target in slot 2: D_2 ~ Psi(I_0, I_1, D_1, F_12, D_2^sparse).
  # Needs max_frames >= 3; otherwise (or False) the latest frame is the only context.
  anchor_first_frame: bool = True
  # Where Gamma's exact sparse depth is valid, the output depth keeps it instead of its
  # codec reconstruction (the memory then fuses exact geometry there).
  paste_evidence_depth: bool = True
  # A median of this many pixels (square) over Psi's decoded depth where Gamma gave none
  # (fill.median_smoothed; beyond the paper): the codec's pixel noise there tears the surfaces
  # the scene memory fuses from predicted frames. 0: off.
  depth_median_px: int = 0
  # Target-RGB evidence (docs/results.md §2). "none": the paper's pathway,
  # Psi draws every target RGB patch. "geometry": Gamma renders the source pixels into the
  # target through the same surfaces and z-test as the sparse depth (the scene memory: from
  # every frame seen so far), and the RGB codes of the patches it renders reliably are
  # evidence (rgb_sparse); Psi draws only the others, the disoccluded and uncertain ones.
  rgb_evidence: str = "none"
  # Which rendered pixels and patches are evidence (geometry.rgb_evidence.EvidenceRule): gaps
  # of Gamma's coloured pixels up to 2 x rgb_gap_px wide (silhouettes) closed with their
  # nearest colours; rgb_depth_jump > 0 also refuses patches with a larger relative depth
  # step. Must equal the rule the training store was rendered with (data.rgb_gap_px,
  # data.rgb_depth_jump; docs/results.md §2 measures the choice).
  rgb_gap_px: int = 1
  rgb_depth_jump: float = 0.0
  # Readout, beyond the paper (composite.py). "none": Psi's decoded frame. "covisible":
  # Gamma's rendered pixels where it marks RGB valid, Psi's elsewhere, blended over
  # `composite_blend` pixels on `composite_seam`'s side of the rendered region's edge
  # ("inside": Gamma's edge pixels mix with Psi's; "outside": Gamma's pixels stay as
  # rendered, Psi's next to them mix with the nearest rendered colour). "observed": also, where
  # Gamma's first hit is hidden space (the unseen volume behind an object, which might hold
  # more of it), the observed surface behind it in Gamma's colour (geometry BeyondHidden).
  composite: str = "none"
  composite_blend: float = 1.0
  composite_seam: str = "inside"
  # "splat": the composite also pastes, on the target pixels it would leave to Psi although
  # the source sees them (silhouette pixels between Gamma's meshes), the source's forward
  # point splat where it agrees with Gamma's first hit (geometry.splat_fallback). "none":
  # Gamma's mesh render alone.
  composite_fallback: str = "none"
  # With composite="observed": > 0 shows the surface behind hidden space only in the samples
  # whose own predicted depth is within this relative tolerance of that surface's (Psi
  # decides whether something unseen stands in front); 0 shows it wherever Gamma has it.
  hidden_gate_tol: float = 0.0
  # Partial dynamics with a composite, beyond the paper (composite.carry_unknown): the source
  # pixels of unknown motion, carried along the flow Psi sampled for them, replace Psi's
  # decoded pixels where they land (Gamma's nearer known surfaces win).
  carry_unknown: bool = False
  # Readout of Psi's target RGB, beyond the paper (readout.py). "sample": the codec decodes
  # the drawn codes. "mean": each queried code position decodes from its expected FSQ latent
  # under Psi's distribution (the squared-error-optimal latent; the drawn values still
  # condition the later ones).
  rgb_readout: str = "sample"
  # The same for the flow partial dynamics samples (the flow it returns, carries colour and
  # labels along): "mean" decodes each drawn flow position from its expected latent.
  flow_readout: str = "sample"
  # Partial dynamics, beyond the paper (fill.snap_static): the flow of patches Psi draws as the
  # codes of a zero flow field is exactly 0 (the codec decodes that field a fraction of a
  # pixel off, and carried colour then shifts static objects by a pixel).
  flow_static_snap: bool = False
  # What the flow codes are relative to (geometry.flow_reference): "image" (the paper's image
  # flow) or "static" (minus the flow of a still world). A property of the Psi, not a choice
  # at rollout time: it must equal the data.flow_reference Psi was trained with
  # (build.build_simulator checks the run's config.json).
  flow_reference: str = "image"
  # "memory": Gamma from the persistent scene memory (every frame so far); "frame": from
  # the latest frame alone (geometry.geometrize).
  conditioning: str = "memory"
  geometrizer: GeometrizerConfig = GeometrizerConfig()
  memory: MemoryConfig = MemoryConfig(resolution=96)
  # Sampler shape buckets (compiled shapes are reused across prompts of similar size).
  length_bucket: int = 128
  step_bucket: int = 64
  prefill_chunk: int = 4096  # evidence prefilled in one pass up to this length (the sampler's default)

  def __post_init__(self):
    if self.conditioning not in CONDITIONING:
      raise ValueError(f"conditioning must be one of {CONDITIONING}, got {self.conditioning!r}")
    if self.rgb_evidence not in RGB_EVIDENCE:
      raise ValueError(f"rgb_evidence must be one of {RGB_EVIDENCE}, got {self.rgb_evidence!r}")
    if self.composite not in COMPOSITE:
      raise ValueError(f"composite must be one of {COMPOSITE}, got {self.composite!r}")
    if not (isinstance(self.depth_median_px, int) and self.depth_median_px >= 0):
      raise ValueError(f"depth_median_px must be an int >= 0, got {self.depth_median_px!r}")
    if not (np.isfinite(self.hidden_gate_tol) and self.hidden_gate_tol >= 0):
      raise ValueError(f"hidden_gate_tol must be a finite number >= 0, got {self.hidden_gate_tol}")
    if self.hidden_gate_tol > 0 and self.composite != "observed":
      raise ValueError("hidden_gate_tol gates what lies behind hidden space: it needs composite='observed'")
    if self.carry_unknown and self.composite == "none":
      raise ValueError("carry_unknown pastes into the composite: it needs composite='covisible' or 'observed'")
    for name in ("rgb_readout", "flow_readout"):
      if getattr(self, name) not in READOUTS:
        raise ValueError(f"{name} must be one of {READOUTS}, got {getattr(self, name)!r}")
    check_reference(self.flow_reference)
    self.evidence_rule()  # validates rgb_gap_px / rgb_depth_jump
    if self.composite_fallback not in FALLBACKS:
      raise ValueError(f"composite_fallback must be one of {FALLBACKS}, got {self.composite_fallback!r}")
    if self.composite_fallback != "none" and self.composite == "none":
      raise ValueError("composite_fallback adds pixels to the composite: it needs composite='covisible' or 'observed'")
    if self.composite_seam not in SEAMS:
      raise ValueError(f"composite_seam must be one of {SEAMS}, got {self.composite_seam!r}")
    if not self.composite_blend >= 0:
      raise ValueError(f"composite_blend must be >= 0 pixels, got {self.composite_blend}")
    if not (self.use_flow or self.use_sparse_depth):
      raise ValueError("a step needs some geometric evidence: use_flow or use_sparse_depth")
    if not 0 < self.top_p <= 1:
      raise ValueError(f"top_p must be in (0, 1], got {self.top_p}")

  def evidence_rule(self):
    from geometry import EvidenceRule

    return EvidenceRule.from_fields(self.rgb_gap_px, self.rgb_depth_jump)

  @property
  def needs_logits(self) -> bool:
    """The sampler must return its logits (a mean readout)."""
    return "mean" in (self.rgb_readout, self.flow_readout)

  @property
  def beyond_hidden(self) -> bool:
    """Gamma must also render what lies behind hidden space (the observed composite)."""
    return self.composite == "observed"

  @property
  def renders_rgb(self) -> bool:
    """Gamma (and the scene memory) must carry colour: for evidence or for the composite."""
    return self.rgb_evidence != "none" or self.composite != "none"

  def sampling(self):
    from p3sim_jax.sampling import SamplingSettings

    return SamplingSettings(temperature=self.temperature, top_k=self.top_k, top_p=self.top_p, greedy=self.greedy)

  @classmethod
  def from_config(cls, c: Mapping[str, Any] | None) -> SimulatorConfig:
    """From a ConfigDict / dict; `geometrizer` and `memory` may be sub-dicts. Unknown keys are errors."""
    if c is None:
      return cls()
    d = dict(c.to_dict() if hasattr(c, "to_dict") else c)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
      raise ValueError(f"unknown simulator config keys {unknown}; known: {sorted(names)}")
    if isinstance(d.get("geometrizer"), Mapping) or hasattr(d.get("geometrizer"), "to_dict"):
      d["geometrizer"] = GeometrizerConfig(**dict(d["geometrizer"]))
    if isinstance(d.get("memory"), Mapping) or hasattr(d.get("memory"), "to_dict"):
      m = dict(d["memory"])
      b = m.get("bounds")
      if isinstance(b, Mapping) or hasattr(b, "to_dict"):  # config files: {"lo": xyz, "hi": xyz}
        b = (tuple(b["lo"]), tuple(b["hi"]))
        b = None if not any(b[0]) and not any(b[1]) else b  # all zeros: from the first frame
      m["bounds"] = None if b is None else tuple(tuple(v) for v in b)
      d["memory"] = MemoryConfig(**m)
    return cls(**d)
