"""The tiny HLQ networks the tokenizer tests share: small enough to compile quickly on 2 cores,
with every stage of the full networks (encoder stages, grid block, upsampling) present."""

TINY_HLQ = dict(
  encoder_widths=(8, 16, 16),
  encoder_blocks=(1, 1, 0),
  encoder_hidden=16,
  decoder_grid_width=16,
  decoder_widths=(8, 8),
  coarse_hidden=8,
  compute_dtype="float32",
)
