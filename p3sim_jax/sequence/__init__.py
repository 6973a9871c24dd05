"""The model's language: vocabulary, pointer-value serialisation, inference prompts.

NumPy only (grain workers import it without jax). See vocabulary.py for the id table.
"""

from p3sim_jax.sequence.prompt import Prompt, QueryPlan, build_prompt
from p3sim_jax.sequence.serialize import ParsedSequence, Segment, TokenSequence, parse, serialize, serialize_blocks
from p3sim_jax.sequence.vocabulary import MODALITIES, PAD_ID, Vocabulary

__all__ = [
  "MODALITIES",
  "PAD_ID",
  "Vocabulary",
  "Segment",
  "TokenSequence",
  "ParsedSequence",
  "serialize",
  "serialize_blocks",
  "parse",
  "Prompt",
  "QueryPlan",
  "build_prompt",
]
