"""Finding damaged clips in a token store (the writer side of its integrity rules).

`missing_shards` lists complete clips whose shard files are gone (one listing per array:
cheap enough for every preprocess run); `verify_clip` re-reads one clip, so tensorstore
checks every chunk's crc32c, and compares the codes with the sha256 digests its completion
marker recorded (experiments.preprocess --verify).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from data_pipeline.token_store import RENDER, StoreWriter, codes_digest


def clip_arrays(record: Mapping[str, Any], layout: Mapping[str, tuple[str, int]]) -> dict[str, int]:
  """{array: frames stored} of one clip, from its completion record (empty arrays left out)."""
  gaps = {
    "flow": int(record.get("flow_gaps", int("flow" in record["modalities"]))),
    RENDER: int(record.get("render_gaps", 0)),
  }
  out = {}
  for a, (m, fewer) in layout.items():
    held = m in record["modalities"] and (m not in gaps or fewer <= gaps[m])
    if held and int(record["frames"]) - fewer > 0:
      out[a] = int(record["frames"]) - fewer
  return out


def shard_rows(writer: StoreWriter, array: str) -> set[int]:
  """Rows whose `array` shard file exists."""
  prefix = f"codes/{array}/c/"
  return {int(p) for p in (k[len(prefix) :].split("/", 1)[0] for k in writer.kv.list(prefix)) if p.isdigit()}


def missing_shards(writer: StoreWriter, rows: Iterable[int]) -> dict[int, list[str]]:
  """{row: [arrays whose shard is gone]} for complete rows (their markers say what they hold)."""
  rows = sorted(rows)
  if not rows:
    return {}
  present = {a: shard_rows(writer, a) for a in writer.layout}
  records = writer.kv.read_json_many([f"complete/{r:09d}.json" for r in rows])
  out = {}
  for r, record in zip(rows, records):
    gone = [a for a in clip_arrays(record, writer.layout) if r not in present[a]]
    if gone:
      out[r] = gone
  return out


def verify_clip(writer: StoreWriter, row: int) -> str | None:
  """Re-read a complete clip and compare with its marker's digests; what is wrong, or None."""
  record = writer.kv.read_json(f"complete/{row:09d}.json")
  if record is None:
    return "no completion marker"
  for a, t in clip_arrays(record, writer.layout).items():
    try:
      data = writer.arrays[a][row, :t].read().result()
    except ValueError as e:  # tensorstore: missing chunk (NOT_FOUND) or checksum (DATA_LOSS)
      return f"{a}: {e}"
    want = record.get("digests", {}).get(a)
    if want is None:
      return f"{a}: the completion marker has no digest"
    if codes_digest(data, writer.plan["modalities"][writer.layout[a][0]]["dtype"]) != want:
      return f"{a}: codes differ from the digest recorded when the clip was written"
  return None
