"""Where one host's training stream stands: a few integers that continue it exactly, in O(1).

A position (JSON, saved in every checkpoint, one per host) is
  {"format": 1, "process_index": h, "process_count": P, "index": next element of the host's
   stream (the mixture's draw and the augmentation are keyed by it),
   "sources": {source id: {"epoch", "slot", "record": the Location of the first episode of the
               shuffle pool holding the source's next window, "offset": that window's place in
               the pool's order}}}
Resuming a source re-reads only its current pool's episodes (whole files before it are never
opened) and skips `offset` windows without decoding a frame. Every window the frame stage drops
still moves the position, so a resume draws exactly what an uninterrupted run draws next.
"""

from __future__ import annotations

from controlvla_jax.errors import UserError

FORMAT = 1
ORIGIN = {"epoch": 0, "slot": 0, "record": 0, "offset": 0}


def source_ids(specs) -> list[str]:
  """A stable id per dataset of the mixture: `name[split]` (numbered when repeated)."""
  ids = []
  for spec in specs:
    base = f"{spec.name}[{spec.split}]"
    ids.append(base if base not in ids else f"{base}#{len(ids)}")
  return ids


def start(ids: list[str], process_index: int, process_count: int) -> dict:
  """The position of a fresh stream."""
  return {
    "format": FORMAT,
    "process_index": process_index,
    "process_count": process_count,
    "index": 0,
    "sources": {i: dict(ORIGIN) for i in ids},
  }


def advance(position: dict, ids: list[str], window: dict, furthest: dict | None = None) -> None:
  """Moves `position` (in place) past one window of the stream (stages.pooled's fields).

  In order, every window is past the last. Out of order (`data.deterministic=False`), pass a
  dict that `advance` keeps of each source's furthest index: a window that finishes after a
  later one then leaves the position alone, so it never moves back (a resume skips the windows
  still in flight rather than drawing the ones handed out again).
  """
  index = int(window["index"])
  position["index"] = max(position["index"], index + 1)
  if furthest is not None:
    if index < furthest.get(window["source"], -1):
      return
    furthest[window["source"]] = index
  src = position["sources"][ids[window["source"]]]
  if window["offset"] + 1 < window["pool_size"]:
    loc, offset = window["pool"], window["offset"] + 1
  else:  # the pool is done: the next one starts at the episode after it
    loc, offset = window["next"] or (window["pool"].epoch + 1, 0, 0), 0
  src.update(epoch=int(loc[0]), slot=int(loc[1]), record=int(loc[2]), offset=int(offset))


def resume(saved: dict, ids: list[str], process_index: int, process_count: int) -> dict:
  """The saved position checked against this run; datasets new to the mixture start fresh.

  Raises:
    UserError when the number of processes changed (each host's position belongs to its own
    shard of the files, which the process count decides).
  """
  if saved.get("format") != FORMAT:
    raise UserError(
      f"the checkpoint's data position has format {saved.get('format')!r}, this "
      f"version reads {FORMAT}",
      "resume with the version that wrote the run",
    )
  if saved["process_count"] != process_count:
    raise UserError(
      f"the checkpoint's data positions are for {saved['process_count']} processes, this run "
      f"has {process_count}: each process reads its own shard of the files, so the positions "
      "do not carry over",
      f"resume with {saved['process_count']} processes, or start a new "
      "--workdir (fine-tune or initialize from this run's weights)",
    )
  if saved["process_index"] != process_index:
    raise ValueError(
      f"process {process_index} was given process {saved['process_index']}'s position"
    )
  out = start(ids, process_index, process_count)
  out["index"] = int(saved["index"])
  for i in ids:
    if i in saved["sources"]:
      out["sources"][i] = dict(saved["sources"][i])
  return out


def copy(position: dict) -> dict:
  """A copy that later `advance`s of the original leave alone."""
  return {**position, "sources": {k: dict(v) for k, v in position["sources"].items()}}
