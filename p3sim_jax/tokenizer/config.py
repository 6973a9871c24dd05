"""HLQConfig: everything that fixes an HLQ model's parameters and its codec behaviour.

A frozen dataclass so that it hashes, compares field by field (checkpoint mismatch
messages name the differing fields) and round-trips through JSON (`to_dict` /
`from_dict`) inside codec directories and training workdirs.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

MODALITY_CHANNELS = {"rgb": 3, "depth": 1, "flow": 2}


@dataclasses.dataclass(frozen=True)
class HLQConfig:
  modality: str = "rgb"  # "rgb" | "depth" | "flow"
  patch: int = 16  # patch side in pixels; codes are per patch
  n_codes: int = 4  # code positions per patch; code 0 is the coarse one
  levels: tuple[int, ...] = (8, 8, 8, 5, 5, 5)  # FSQ levels, shared by every code position
  # Encoder stages run at P/2, P/4, ... (the wavelet halves the patch); a 2x2 stride-2
  # conv joins stages; each stage has encoder_blocks[i] 3x3 residual blocks.
  encoder_widths: tuple[int, ...] = (32, 64, 128)
  encoder_blocks: tuple[int, ...] = (1, 1, 0)  # no 3x3 conv at 2x2: slow on XLA:CPU, the MLP mixes it
  encoder_hidden: int = 256  # MLP from the last stage to the codes
  decoder_grid_width: int = 192  # width of the non-local stage on the patch grid
  decoder_grid_blocks: int = 1  # residual blocks on the patch grid (3x3: sees neighbours)
  decoder_widths: tuple[int, ...] = (128, 64)  # one residual block after each 2x upsampling;
  # the output conv upsamples the rest of the way
  compute_dtype: str = "bfloat16"  # conv/matmul inputs; params and accumulation fp32
  coarse_cells: int = 2  # preview cells per patch side (paper: 32x32 at 256 px)
  coarse_hidden: int = 128  # hidden width of the coarse head
  # depth: normalised disparity d = disparity_scale / z, clipped to [0, 1]; the paper's
  # conditioning disparity has a maximum of 0.6, so disparity_scale = 0.6 * nearest depth.
  disparity_scale: float = 0.6
  min_disparity: float = 1e-3  # decoded disparity below this means "no measurement"
  # flow: model space = flow / (flow_scale * image size); l2 on it is l2 on the
  # displacement normalised by image size, up to a constant.
  flow_scale: float = 0.125

  def __post_init__(self):
    if self.modality not in MODALITY_CHANNELS:
      raise ValueError(f"modality must be one of {sorted(MODALITY_CHANNELS)}, got {self.modality!r}")
    object.__setattr__(self, "levels", tuple(int(l) for l in self.levels))
    object.__setattr__(self, "encoder_widths", tuple(int(w) for w in self.encoder_widths))
    object.__setattr__(self, "encoder_blocks", tuple(int(w) for w in self.encoder_blocks))
    object.__setattr__(self, "decoder_widths", tuple(int(w) for w in self.decoder_widths))
    half = self.patch // 2
    if self.patch % 2 or half % (2 ** (len(self.encoder_widths) - 1)):
      raise ValueError(f"patch {self.patch} is not divisible by the encoder's downsampling")
    if len(self.encoder_blocks) != len(self.encoder_widths):
      raise ValueError("encoder_blocks needs one entry per encoder width")
    if half % (2 ** len(self.decoder_widths)) or 2 ** len(self.decoder_widths) > half:
      raise ValueError(f"decoder_widths {self.decoder_widths}: 2**len must divide patch/2 = {half}")
    if self.compute_dtype not in ("float32", "bfloat16"):
      raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype!r}")
    if self.n_codes < 1:
      raise ValueError(f"n_codes must be >= 1, got {self.n_codes}")
    if self.patch % self.coarse_cells:
      raise ValueError(f"coarse_cells {self.coarse_cells} must divide patch {self.patch}")

  @property
  def channels(self) -> int:
    return MODALITY_CHANNELS[self.modality]

  @property
  def code_dim(self) -> int:
    return len(self.levels)

  def to_dict(self) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> HLQConfig:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
      raise ValueError(f"unknown HLQConfig fields {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

  def to_json(self) -> str:
    return json.dumps(self.to_dict(), sort_keys=True)

  def diff(self, other: HLQConfig) -> dict[str, tuple[Any, Any]]:
    """Fields that differ: {name: (self's value, other's value)}."""
    a, b = self.to_dict(), other.to_dict()
    return {k: (a[k], b[k]) for k in a if a[k] != b[k]}
