"""The token store: HLQ codes of every clip, in tensorstore zarr3 arrays with sharding.

Layout under STORE (a local path or any tensorstore kvstore URL, e.g. gs://bucket/path):

  plan.json               what the store holds: resolution, patch grid, per-modality
                          n_codes / codebook_size / codec identity / dtype, max frames per
                          clip, and the sorted clip names (row r = clip_names[r])
  codes/<modality>/       zarr3 array (num_clips, frames, Hp, Wp, n_codes); flow has one
                          frame fewer (flow t -> t+1 is stored at frame t). One shard per
                          clip (so processes writing different clips never share a file),
                          one inner chunk per frame (a sequence reads only its frames).
  codes/flow@<g>/         (only when the plan's flow has "gaps": G > 1) flow over a gap of g
                          frames, g = 2..G: (num_clips, frames - g, ...), t -> t+g at frame t.
                          A clip whose geometry cannot give it (data_pipeline.pair_flow) has
                          fewer gaps; index.json's clips.flow_gaps says how many.
  codes/rgb_render@<g>/   (only when the plan has the "rgb_render" modality) the RGB codes of
                          frame t rendered into frame t+g by Gamma, g = 1..G (data_pipeline.
                          rgb_render): (num_clips, frames - g, Hp, Wp, n_rgb + 1), the last
                          channel 1 where Gamma renders the patch reliably (the simulator's
                          rgb evidence), else 0. clips.render_gaps says how many gaps a clip has.
  complete/<row>.json     written after a clip's arrays: {name, row, frames, modalities,
                          digests}. A clip without it is not in the store (a killed write
                          is redone).
  index.json              plan + the completed clips' table; written when every planned clip
                          is complete. The loader reads only this.

Codes are stored as uint16 when the codebook fits (else int32).

Integrity (nothing is read silently wrong): every inner chunk (one clip frame) carries a
crc32c checksum that tensorstore verifies on read, and arrays are opened with
`fill_missing_data_reads=False`, so a deleted shard or chunk is an error naming the clip,
never a frame of zeros (chunks equal to the fill value are stored for the same reason).
Each completion marker also records a sha256 per array of the codes as written
(data_pipeline/store_integrity.py re-reads a clip and compares: preprocess --verify).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import tensorstore as ts

from data_pipeline.store_index import index_problem

FORMAT = "p3sim-token-store"
VERSION = 2  # 2: per-chunk crc32c, stored fill-value chunks, digests in the markers


class StoreError(ValueError):
  """A store that is missing, incomplete, or built for another configuration."""


def store_url(path: str) -> str:
  """A kvstore URL (with trailing slash) for a local path or an existing URL."""
  if "://" in path:
    return path.rstrip("/") + "/"
  return "file://" + os.path.abspath(path).rstrip("/") + "/"


def code_dtype(codebook_size: int) -> str:
  return "uint16" if codebook_size <= 1 << 16 else "int32"


RENDER = "rgb_render"  # the store "modality" of Gamma's rendered RGB codes (+ a validity channel)
GAPPED = ("flow", RENDER)  # arrays per frame gap g, stored at the pair's first frame


def flow_array(gap: int) -> str:
  """Name of the store array holding flow over `gap` frames ("flow" for adjacent frames)."""
  return "flow" if int(gap) == 1 else f"flow@{int(gap)}"


def render_array(gap: int) -> str:
  """Name of the store array holding frame t's RGB rendered into frame t + `gap` (codes + valid)."""
  return f"{RENDER}@{int(gap)}"


def gap_array(modality: str, gap: int) -> str:
  return flow_array(gap) if modality == "flow" else render_array(gap)


def stored_arrays(modalities: Mapping[str, Mapping[str, Any]]) -> dict[str, tuple[str, int]]:
  """{array name: (modality, frames fewer than the clip)} for a plan's modalities."""
  out = {}
  for m, spec in modalities.items():
    if m in GAPPED:
      for g in range(1, int(spec.get("gaps", 1)) + 1):
        out[gap_array(m, g)] = (m, g)
    else:
      out[m] = (m, 0)
  return out


def clip_gaps(codes: Mapping[str, Any], modality: str) -> int:
  """How many gaps 1..k of a gapped modality a clip's arrays hold (0: none)."""
  k = 0
  while gap_array(modality, k + 1) in codes:
    k += 1
  return k


def codes_digest(codes: np.ndarray, dtype: str) -> str:
  """sha256 of a clip's codes as stored (dtype, little endian, C order)."""
  return hashlib.sha256(np.ascontiguousarray(codes, np.dtype(dtype).newbyteorder("<")).tobytes()).hexdigest()


def _array_spec(url: str, modality: str, shape: Sequence[int] | None = None, dtype: str | None = None) -> dict:
  spec: dict[str, Any] = {
    "driver": "zarr3",
    "kvstore": f"{url}codes/{modality}/",
    # A chunk that is not there is an error, not the fill value (a deleted shard is loud).
    "fill_missing_data_reads": False,
    # ... so a chunk that happens to equal the fill value must be written all the same.
    "store_data_equal_to_fill_value": True,
  }
  if shape is not None:
    n, t, hp, wp, c = shape
    spec["metadata"] = {
      "shape": list(shape),
      "data_type": dtype,
      "fill_value": 0,
      "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [1, t, hp, wp, c]}},
      "codecs": [
        {
          "name": "sharding_indexed",
          "configuration": {
            "chunk_shape": [1, 1, hp, wp, c],
            "codecs": [{"name": "bytes", "configuration": {"endian": "little"}}, {"name": "crc32c"}],
            "index_codecs": [{"name": "bytes", "configuration": {"endian": "little"}}, {"name": "crc32c"}],
          },
        }
      ],
      "dimension_names": ["clip", "frame", "row", "col", "code"],
    }
  return spec


class _Kv:
  """JSON documents in the store's kvstore (works for file:// and gs:// alike)."""

  def __init__(self, url: str):
    self.url = url
    self.kv = ts.KvStore.open(url).result()

  def read_json(self, key: str) -> Any | None:
    r = self.kv.read(key).result()
    if r.state != "value":
      return None
    return self._parse(key, r.value)

  def _parse(self, key: str, value: bytes) -> Any:
    try:
      return json.loads(value.decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
      raise StoreError(f"{self.url}{key} is not valid JSON ({e}); the store is damaged") from e

  def read_json_many(self, keys: Sequence[str], chunk: int = 4096) -> list[Any]:
    """Concurrent reads (a store's millions of completion markers on gs:// in minutes, not hours)."""
    out = []
    for i in range(0, len(keys), chunk):
      futures = [self.kv.read(k) for k in keys[i : i + chunk]]
      for k, f in zip(keys[i : i + chunk], futures):
        r = f.result()
        if r.state != "value":
          raise StoreError(f"{self.url}{k} vanished while reading the completion markers")
        out.append(self._parse(k, r.value))
    return out

  def write_json(self, key: str, obj: Any) -> None:
    self.kv.write(key, json.dumps(obj, sort_keys=True).encode()).result()

  def delete(self, key: str) -> None:
    self.kv.delete_range(ts.KvStore.KeyRange(key, key + "\0")).result()

  def list(self, prefix: str) -> list[str]:
    keys = self.kv.list(ts.KvStore.KeyRange(prefix, prefix[:-1] + chr(ord(prefix[-1]) + 1))).result()
    return sorted(k.decode() for k in keys)


def make_plan(
  *,
  image_size: int,
  patch_size: int,
  max_frames: int,
  clip_names: Sequence[str],
  modalities: Mapping[str, Mapping[str, Any]],
  flow_gaps: int = 1,
) -> dict:
  """modalities: {m: {"n_codes", "codebook_size", "codec"}} for every modality stored
  ("rgb_render": n_codes is the RGB codec's + 1, the validity channel).

  flow_gaps: G > 1 also stores flow over 2..G frames (codes/flow@g, see the module doc);
  rgb_render is stored over gaps 1..G.
  """
  flow_gaps = int(flow_gaps)
  if not 1 <= flow_gaps < max(int(max_frames), 2):
    raise ValueError(f"flow_gaps={flow_gaps}: need 1 <= flow_gaps < max_frames={max_frames}")
  plan = {
    "format": FORMAT,
    "version": VERSION,
    "image_size": int(image_size),
    "patch_size": int(patch_size),
    "grid": int(image_size // patch_size),
    "max_frames": int(max_frames),
    "modalities": {
      m: {
        "n_codes": int(v["n_codes"]),
        "codebook_size": int(v["codebook_size"]),
        "codec": str(v["codec"]),
        "dtype": code_dtype(int(v["codebook_size"])),
        **({"rule": dict(v["rule"])} if "rule" in v else {}),
        **({"reference": str(v["reference"])} if "reference" in v else {}),
      }
      for m, v in modalities.items()
    },
    "clip_names": list(clip_names),
  }
  if flow_gaps > 1 and "flow" in plan["modalities"]:
    plan["modalities"]["flow"]["gaps"] = flow_gaps
  if RENDER in plan["modalities"]:
    plan["modalities"][RENDER]["gaps"] = flow_gaps
  return plan


def _plan_mismatch(a: dict, b: dict) -> list[str]:
  diffs = []
  for k in ("format", "version", "image_size", "patch_size", "max_frames", "modalities"):
    if a.get(k) != b.get(k):
      diffs.append(f"{k}: store has {a.get(k)!r}, this run wants {b.get(k)!r}")
  if a.get("clip_names") != b.get("clip_names"):
    sa, sb = set(a.get("clip_names", [])), set(b.get("clip_names", []))
    missing, extra = sorted(sa - sb), sorted(sb - sa)
    diffs.append(
      f"clip list: store was planned for {len(sa)} clips, this run lists {len(sb)}"
      + (f"; missing clips {missing[:5]}{' ...' if len(missing) > 5 else ''}" if missing else "")
      + (f"; new clips {extra[:5]}{' ...' if len(extra) > 5 else ''}" if extra else "")
      + " (restore the missing clips, or write a new store for a different clip set)"
    )
  return diffs


class StoreWriter:
  """Creates (or reopens, after checking it matches) a store and writes clips into it."""

  def __init__(self, path: str, plan: dict):
    self.url = store_url(path)
    self.kv = _Kv(self.url)
    existing = self.kv.read_json("plan.json")
    if existing is None:
      self.kv.write_json("plan.json", plan)  # same content from every process: a benign race
    else:
      diffs = _plan_mismatch(existing, plan)
      if diffs:
        raise StoreError(f"store {path} does not match this run: " + "; ".join(diffs))
    self.plan = plan
    self.rows = {name: i for i, name in enumerate(plan["clip_names"])}
    n, t, g = len(plan["clip_names"]), plan["max_frames"], plan["grid"]
    self.arrays = {}
    self.layout = stored_arrays(plan["modalities"])
    for name, (m, fewer) in self.layout.items():
      spec = plan["modalities"][m]
      self.arrays[name] = ts.open(
        _array_spec(self.url, name, (n, t - fewer, g, g, spec["n_codes"]), spec["dtype"]), create=True, open=True
      ).result()

  def completed_rows(self) -> set[int]:
    return {int(os.path.basename(k).split(".")[0]) for k in self.kv.list("complete/")}

  def write_clip(self, name: str, codes: Mapping[str, np.ndarray]) -> None:
    """codes: {array: (frames, Hp, Wp, n_codes) int}; rgb required. Marks the clip complete last.

    Arrays are modalities, plus flow@g (g = 2..gaps) for flow over g frames: a clip may give
    flow@2..flow@k for any k <= gaps (those its geometry allows), never a gap without the
    smaller ones.
    """
    row = self.rows[name]
    if "rgb" not in codes:
      raise StoreError(f"clip {name!r}: rgb codes are required")
    unknown = sorted(set(codes) - set(self.layout))
    if unknown:
      raise StoreError(f"clip {name!r}: arrays {unknown} are not in the store's plan ({sorted(self.layout)})")
    gaps = {m: clip_gaps(codes, m) for m in GAPPED}
    for m in GAPPED:
      if sum(1 for a in codes if self.layout[a][0] == m) != gaps[m]:
        raise StoreError(f"clip {name!r}: {m} gaps must be 1..k without holes, got {sorted(codes)}")
    frames = int(codes["rgb"].shape[0])
    futures, digests = [], {}
    for a, c in codes.items():
      m, fewer = self.layout[a]
      spec = self.plan["modalities"][m]
      want_t = max(frames - fewer, 0)
      g = self.plan["grid"]
      if c.shape != (want_t, g, g, spec["n_codes"]):
        raise StoreError(f"clip {name!r}: {a} codes have shape {c.shape}, expected {(want_t, g, g, spec['n_codes'])}")
      if c.size and (c.min() < 0 or c.max() >= spec["codebook_size"]):
        raise StoreError(f"clip {name!r}: {a} codes outside [0, {spec['codebook_size']})")
      stored = c.astype(spec["dtype"])
      digests[a] = codes_digest(stored, spec["dtype"])
      if want_t:
        futures.append(self.arrays[a][row, :want_t].write(stored))
    for f in futures:
      f.result()
    mods = sorted({self.layout[a][0] for a in codes})
    record = {"name": name, "row": row, "frames": frames, "modalities": mods, "digests": digests}
    if gaps["flow"] > 1:
      record["flow_gaps"] = gaps["flow"]
    if gaps[RENDER]:
      record["render_gaps"] = gaps[RENDER]
    self.kv.write_json(f"complete/{row:09d}.json", record)
    self.kv.delete(f"bad/{row:09d}.json")

  def invalidate(self, row: int) -> None:
    """Forget that a clip is complete (its next preprocess run rewrites it)."""
    self.kv.delete(f"complete/{row:09d}.json")

  def mark_bad(self, name: str, reason: str) -> None:
    """Record a clip skipped as unreadable (--skip-bad): the index then leaves it out."""
    row = self.rows[name]
    self.kv.write_json(f"bad/{row:09d}.json", {"name": name, "row": row, "reason": reason})

  def finalize(self) -> bool:
    """Write index.json once every planned clip is complete or marked bad; True if it exists now."""
    done = self.kv.list("complete/")
    bad = {os.path.basename(k) for k in self.kv.list("bad/")} - {os.path.basename(k) for k in done}
    if len(done) + len(bad) < len(self.plan["clip_names"]):
      return False
    records = self.kv.read_json_many(done)
    records.sort(key=lambda r: r["row"])
    write_index(self.kv, self.plan, records, bad=sorted(self.plan["clip_names"][int(b.split(".")[0])] for b in bad))
    return True


def write_index(kv: _Kv, plan: dict, records: Sequence[dict], bad: Sequence[str] = ()) -> None:
  mods = list(plan["modalities"])
  index = dict(plan, bad_clips=list(bad))
  index["clips"] = {
    "row": [r["row"] for r in records],
    "frames": [r["frames"] for r in records],
    **{f"has_{m}": [int(m in r["modalities"]) for r in records] for m in mods},
  }
  if "gaps" in plan["modalities"].get("flow", {}):
    index["clips"]["flow_gaps"] = [int(r.get("flow_gaps", int("flow" in r["modalities"]))) for r in records]
  if RENDER in plan["modalities"]:
    index["clips"]["render_gaps"] = [int(r.get("render_gaps", 0)) for r in records]
  kv.write_json("index.json", index)


class TokenStore:
  """Read side. Cheap to construct and to pickle; arrays open lazily in each process."""

  def __init__(self, path: str, cache_bytes: int = 32 << 20):
    self.path = path
    self.url = store_url(path)
    self.cache_bytes = int(cache_bytes)  # tensorstore cache (keeps shard indexes); 0 disables
    index = _Kv(self.url).read_json("index.json")
    if index is None:
      raise StoreError(
        f"{path}: no index.json (not a token store, or preprocessing has not finished "
        f"every clip; rerun experiments.preprocess)"
      )
    if not isinstance(index, dict) or index.get("format") != FORMAT or index.get("version") != VERSION:
      got = (index.get("format"), index.get("version")) if isinstance(index, dict) else type(index).__name__
      raise StoreError(
        f"{path}: index.json is not a {FORMAT} v{VERSION} index (got {got}); stores of older versions lack "
        f"per-chunk checksums: rebuild with experiments.preprocess"
      )
    problem = index_problem(index)
    if problem:
      raise StoreError(f"{path}: index.json is damaged: {problem} (rerun experiments.preprocess to rewrite it)")
    self.index = index
    self.image_size, self.patch_size, self.grid = index["image_size"], index["patch_size"], index["grid"]
    self.modalities = dict(index["modalities"])
    clips = index["clips"]
    self.rows = np.asarray(clips["row"], np.int64)
    self.frames = np.asarray(clips["frames"], np.int64)
    self.has = {m: np.asarray(clips[f"has_{m}"], bool) for m in self.modalities}
    # Longest flow gap stored per clip (0: no flow; 1: adjacent frames only).
    has_flow = self.has.get("flow", np.zeros(len(self.rows), bool))
    self.flow_gaps = np.asarray(clips.get("flow_gaps", has_flow.astype(np.int64)), np.int64)
    # Longest gap of Gamma's rendered RGB per clip (0: none, e.g. a store built without it).
    self.render_gaps = np.asarray(clips.get("render_gaps", np.zeros(len(self.rows), np.int64)), np.int64)
    # What the flow codes are relative to (geometry.flow_reference): a plan without one is image flow.
    self.flow_reference = str(self.modalities.get("flow", {}).get("reference", "image"))
    self.layout = stored_arrays(self.modalities)
    self.names = [index["clip_names"][r] for r in self.rows]
    self._arrays = None

  def __len__(self) -> int:
    return len(self.rows)

  def __getstate__(self):
    d = dict(self.__dict__)
    d["_arrays"] = None  # tensorstore handles are reopened in each worker
    # Workers need the arrays above, not the index's per-clip lists (large for big stores).
    d["index"] = {k: v for k, v in self.index.items() if k not in ("clip_names", "clips")}
    return d

  def check_compatible(self, vocab) -> None:
    """Fail clearly if this store's codes do not fit the sequence vocabulary."""
    problems = []
    if (self.image_size, self.patch_size) != (vocab.image_size, vocab.patch_size):
      problems.append(
        f"store is {self.image_size}px/{self.patch_size}, sequence config {vocab.image_size}px/{vocab.patch_size}"
      )
    for m, spec in vocab.specs.items():
      s = self.modalities.get(m)
      if s is None:
        continue
      if (s["n_codes"], s["codebook_size"]) != (spec.n_codes, spec.codebook_size):
        problems.append(
          f"{m}: store has {s['n_codes']} codes x {s['codebook_size']}, sequence config "
          f"{spec.n_codes} x {spec.codebook_size}"
        )
    if "rgb" not in self.modalities:
      problems.append("store has no rgb codes")
    render, rgb = self.modalities.get(RENDER), self.modalities.get("rgb")
    if (
      render is not None
      and rgb is not None
      and ((render["n_codes"], render["codebook_size"]) != (rgb["n_codes"] + 1, rgb["codebook_size"]))
    ):
      problems.append(f"{RENDER} has {render['n_codes']} channels x {render['codebook_size']}, rgb needs n_codes + 1")
    if problems:
      raise StoreError(f"token store {self.path} does not fit the sequence config: " + "; ".join(problems))

  def _open(self):
    if self._arrays is None:
      ctx = ts.Context({"cache_pool": {"total_bytes_limit": self.cache_bytes}})
      self._arrays = {a: ts.open(_array_spec(self.url, a), open=True, context=ctx).result() for a in self.layout}
    return self._arrays

  def read(self, requests: Iterable[tuple[str, int, Sequence[int]]]) -> list[np.ndarray]:
    """[(array, clip i, frame indices)] -> [(len(frames), Hp, Wp, n_codes)], read concurrently.

    An array is a modality or flow@g (`flow_array`). `i` is the clip's position in this store
    (0..len-1), frames are clip frame indices (flow: the pair's first frame).
    """
    requests = list(requests)
    arrays = self._open()
    futures = []
    for m, i, frames in requests:
      frames = [int(f) for f in frames]
      if not frames:
        futures.append(None)
        continue
      row = int(self.rows[i])
      lo, hi = min(frames), max(frames) + 1
      # A contiguous span reads faster than an index array (one request, chunks in
      # order) unless it would fetch many frames that are not needed.
      if hi - lo <= 2 * len(frames) + 4:
        futures.append((arrays[m][row, lo:hi].read(), [f - lo for f in frames]))
      else:
        futures.append((arrays[m][row][frames].read(), None))
    out = []
    for (m, i, frames), f in zip(requests, futures):
      if f is None:
        n_codes = self.modalities[self.layout[m][0]]["n_codes"]
        out.append(np.zeros((0, self.grid, self.grid, n_codes), np.int64))
        continue
      try:
        data = f[0].result()
      except ValueError as e:  # tensorstore: a missing chunk (NOT_FOUND) or a bad checksum (DATA_LOSS)
        raise StoreError(
          f"token store {self.path}: clip {self.names[i]!r} (row {int(self.rows[i])}), {m} frames "
          f"{list(frames)[:8]}: {e}. Rerun experiments.preprocess with --verify to rewrite damaged clips."
        ) from e
      out.append(data if f[1] is None else data[f[1]])
    return out
