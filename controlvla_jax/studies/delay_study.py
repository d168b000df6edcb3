"""The delay study: success, episode length and smoothness per execution mode and delay.

  python -m controlvla_jax.studies.delay_study --run RUN_DIR --task button-press-topdown-v3 \\
      --rtc-train-run RTC_RUN_DIR --out docs/results/delay_study.jsonl \\
      --plot docs/results/delay_study.png

  # one more cell per mode and seed with the server's real latency at a 10 Hz control rate:
  python -m controlvla_jax.studies.delay_study ... --delays 0,2,4,6,8,real --rate-hz 10

Modes: sync, async, rtc (soft guidance), rtc_hard (inpainting) on the policy of `--run`, and
rtc_train: real-time chunking against the same policy trained with training-time RTC
(`--rtc-train-run`, a run with train.rtc_max_delay > 0, whose server keeps the frozen prefix
clean; the client sends it as for rtc_hard). One server per run serves the whole grid (mode x
delay x seed, each cell `trials` rollouts on held-out layouts through sim/delayed.py). Every
trial is one line of the JSONL file (`trial_line`: study "delay", mode, delay, seed, trial,
success, steps, seam_jump_mm, jerk, ...), a cell's lines written when it finishes, so a stopped
study resumes at the next cell. Files of the earlier format (one line per cell, lists per trial)
read as their trial lines (`trial_lines`).

Delays are control steps injected by the simulation (it pauses while the server computes), or
"real": the environment steps at `--rate-hz` control steps per second of wall time while the
server computes on its own thread, and a reply is used from the first step after it arrived
(`delayed.RealLatencyExecutor`). Such trial lines have delay "real", `rate_hz`, the measured delay
of each reply in control steps (`delay_steps_measured`, with `delay_mean` and `delay_max`), the
mean wall latency, and the steps the simulation could not keep the rate (`overruns`,
`overrun_ms`; the study prints them). The server runs in this process, as for the injected
delays, so what it measures includes sharing the machine with the simulation.
"""

from __future__ import annotations

import argparse
import contextlib
import pathlib

import numpy as np

from controlvla_jax.data import rlds
from controlvla_jax.sim import delayed, evaluate
from controlvla_jax.studies import grid as grid_lib, plots, significance
from controlvla_jax.studies.grid import Grid

# mode -> (the broker's execution, its prefix_mode, the run that serves it: "run" or "rtc_train")
MODES = {
  "sync": ("sync", "soft", "run"),
  "async": ("async", "soft", "run"),
  "rtc": ("rtc", "soft", "run"),
  "rtc_hard": ("rtc", "hard", "run"),
  "rtc_train": ("rtc", "hard", "rtc_train"),
}
DELAYS = (0, 2, 4, 6, 8)
REAL = "real"  # the delay of a cell run with the server's real latency (module docstring)
RATE_HZ = 10.0  # its default control rate


def run(
  run_dir: str,
  task: str,
  out: pathlib.Path,
  *,
  delays=DELAYS,
  modes=("sync", "async", "rtc", "rtc_hard"),
  seeds=(0, 1, 2),
  trials: int = 20,
  max_steps: int = 200,
  camera: str = "gripperPOV",
  rtc_train_run: str | None = None,
  rate_hz: float = RATE_HZ,
) -> list[dict]:
  """Runs (or resumes) every cell; returns all trial lines of `out`. A delay of "real" (`REAL`)
  runs its cells with the server's real latency at `rate_hz` control steps per second."""
  runs = {"run": run_dir, "rtc_train": rtc_train_run}
  _check_modes(modes, runs)
  _check_delays(delays)
  rlds.import_tf()  # before any rendering in this process (see sim/camera.py)
  grid = results(out)
  if REAL in delays:
    _check_rate(grid.rows(), rate_hz)
  done = grid.done()
  todo = [(m, d, s) for d in delays for m in modes for s in seeds if (m, d, s) not in done]
  with contextlib.ExitStack() as stack:
    urls: dict[str, str] = {}
    for mode, delay, seed in todo:
      served = MODES[mode][2]
      if served not in urls:
        urls[served] = stack.enter_context(evaluate.ServedRun(runs[served]))
      cell = {"run": runs[served], "task": task, "mode": mode, "delay": delay, "seed": seed}
      if delay == REAL:
        cell["rate_hz"] = rate_hz
      grid.add(_run_cell(cell, urls[served], trials, camera=camera, max_steps=max_steps))
  return grid.rows()


def _run_cell(cell: dict, url: str, trials: int, **kwargs) -> list[dict]:
  """A cell's rollouts against the server at `url` (`kwargs`: evaluate's); -> its trial lines,
  after printing its summary."""
  execution, prefix_mode, _ = MODES[cell["mode"]]
  real = cell["delay"] == REAL
  res, stats = delayed.evaluate_delayed(
    cell["run"],
    cell["task"],
    trials,
    execution=execution,
    delay_steps=None if real else cell["delay"],
    rate_hz=cell["rate_hz"] if real else None,
    seed=cell["seed"],
    prefix_mode=prefix_mode,
    url=url,
    progress=False,
    **kwargs,
  )
  print(
    f"{cell['mode']} d={cell['delay']} seed {cell['seed']}: {res.successes}/{len(res.trials)}, "
    f"{delayed.describe(stats)}",
    flush=True,
  )
  return [
    trial_line(cell, i, t, st) for i, (t, st) in enumerate(zip(res.trials, stats, strict=True))
  ]


def _check_modes(modes, runs: dict) -> None:
  """Unknown modes, a missing training-time-RTC run, or runs of the wrong kind are refused."""
  from controlvla_jax.training import checkpoints

  unknown = [m for m in modes if m not in MODES]
  if unknown:
    raise ValueError(f"unknown modes {unknown}; use {list(MODES)}")
  for name, run in runs.items():
    kind = [m for m in modes if MODES[m][2] == name]
    if not kind:
      continue
    if run is None:
      raise ValueError(f"modes {kind} need a run trained with train.rtc_max_delay > 0")
    trained = checkpoints.read_run_config(run)[0].train.rtc_max_delay > 0
    prefixed = [m for m in kind if MODES[m][0] == "rtc"]
    if prefixed and trained != (name == "rtc_train"):
      raise ValueError(
        f"{run}: modes {prefixed} need a policy "
        + ("trained with" if name == "rtc_train" else "not trained with")
        + " train.rtc_max_delay > 0"
      )


def _check_delays(delays) -> None:
  bad = [d for d in delays if d != REAL and not (isinstance(d, int) and d >= 0)]
  if bad:
    raise ValueError(f"delays are control steps >= 0 or {REAL!r}; got {bad}")


def _check_rate(rows: list[dict], rate_hz: float) -> None:
  """Real-latency cells already in the file ran at one rate: a resume at another is refused
  (a cell's key holds no rate, so its cells would count as done)."""
  rates = {r.get("rate_hz") for r in rows if r["delay"] == REAL}
  if rates - {rate_hz}:
    raise ValueError(
      f"the file's real-latency cells ran at {sorted(rates - {rate_hz})} Hz, not {rate_hz} Hz: "
      "use their rate or another --out"
    )


def parse_delays(text: str) -> tuple:
  """--delays' text, as `run` takes it: "0,2,real" -> (0, 2, "real")."""
  return tuple(REAL if x.strip() == REAL else int(x) for x in text.split(","))


def trial_line(cell: dict, trial: int, result: evaluate.TrialResult, stats) -> dict:
  """One rollout's line: the cell's run, task, mode, delay and seed (and a real-latency cell's
  rate_hz), then study "delay", the trial's index, layout, noise base, success, steps, time to
  success, smoothness (jerk of the commanded and reached xyz, mm per step^3; seam jump, mm;
  sim/smoothness.py), motion per step and held steps (sim/delayed.TrialStats), and with real
  latency the measured delays (`measured_fields`)."""
  execution, prefix_mode, _ = MODES[cell["mode"]]
  return {
    "study": "delay",
    **cell,
    "execution": execution,
    "prefix_mode": prefix_mode,
    "trial": trial,
    "layout_seed": result.seed,
    "noise": "per_trial",  # query k: seed delayed.NOISE_BASE * seed + 1000 trial + k
    "success": result.success,
    "steps": result.steps,
    "time_to_success": result.time_to_success,
    "seam_jump_mm": stats.seam_jump_mm,
    "seams": stats.seams,
    "jerk": result.jerk,
    "jerk_achieved": result.jerk_achieved,
    "step_mm": stats.step_mm,
    "held_steps": stats.held_steps,
    **measured_fields(stats),
  }


def measured_fields(stats) -> dict:
  """A real-latency trial's measurements: each reply's delay in control steps (from the step of
  its request to the first it was seen at), their mean and largest, the mean wall latency, and
  the steps that began late with their lateness in all; {} for an injected delay."""
  d = stats.delay_steps_measured
  if d is None:
    return {}
  return {
    "delay_steps_measured": list(d),
    "delay_mean": float(np.mean(d)) if d else None,
    "delay_max": max(d, default=None),
    "latency_ms_mean": float(np.mean(stats.latency_ms)) if stats.latency_ms else None,
    "overruns": stats.overruns,
    "overrun_ms": stats.overrun_ms,
  }


def label(row: dict) -> str:
  """A cell line's mode (the earlier format): its execution, "rtc_hard" for hard prefixes."""
  return (
    "rtc_hard" if row["execution"] == "rtc" and row["prefix_mode"] == "hard" else row["execution"]
  )


def trial_lines(row: dict) -> list[dict]:
  """A line of either format as trial lines: a trial line as it is; a cell line of the earlier
  format (lists per trial, no jerk) as one line per trial."""
  if "trial" in row:
    return [row]
  n = len(row["success"])
  return [
    {
      "study": "delay",
      "run": row["run"],
      "task": row["task"],
      "mode": label(row),
      "delay": row["delay_steps"],
      "seed": row["seed"],
      "trial": i,
      "success": row["success"][i],
      "steps": row["trial_steps"][i],
      "time_to_success": row["trial_steps"][i] if row["success"][i] else None,
      "seam_jump_mm": row["seam_jump_mm"][i],
      "seams": row["seams"][i],
      "jerk": None,
      "jerk_achieved": None,
      "step_mm": row["step_mm"][i],
      "held_steps": row["held_steps"][i],
    }
    for i in range(n)
  ]


class _Trials(Grid):
  """The study's file, read as trial lines whatever format its lines have."""

  def rows(self) -> list[dict]:
    return [t for r in grid_lib.read(self.path) for t in trial_lines(r)]


def results(path: pathlib.Path) -> Grid:
  """The study's JSONL file: trial lines, a cell per (mode, delay, seed)."""
  return _Trials(path, lambda r: (r["mode"], r["delay"], r["seed"]))


def _mean(values) -> float | None:
  values = [v for v in values if v is not None]
  return float(np.mean(values)) if values else None


def _delay_order(delay) -> tuple:
  """Injected delays by size, then "real"."""
  return (1, 0) if delay == REAL else (0, delay)


def cells(rows: list[dict]) -> dict[tuple[str, int | str], dict]:
  """(mode, delay) -> pooled figures over the seeds' trial lines, modes in MODES order, each
  mode's delays by size and "real" last (with its rate and measured delays pooled over the
  replies)."""
  order = {m: i for i, m in enumerate(MODES)}
  out = {}
  keys = sorted(
    {(r["mode"], r["delay"]) for r in rows}, key=lambda k: (order[k[0]], _delay_order(k[1]))
  )
  for key in keys:
    rs = [r for r in rows if (r["mode"], r["delay"]) == key]
    out[key] = {
      "k": int(sum(r["success"] for r in rs)),
      "n": len(rs),
      "seeds": len({r["seed"] for r in rs}),
      "steps": float(np.mean([r["steps"] for r in rs])),
      "steps_success": _mean(r["steps"] for r in rs if r["success"]),
      "seam_mm": _mean(r["seam_jump_mm"] for r in rs),
      "jerk": _mean(r.get("jerk") for r in rs),
      "jerk_achieved": _mean(r.get("jerk_achieved") for r in rs),
      "step_mm": float(np.mean([r["step_mm"] for r in rs])),
      "held": float(np.mean([r["held_steps"] for r in rs])),
    }
    if key[1] == REAL:
      measured = [d for r in rs for d in r["delay_steps_measured"]]
      out[key].update(
        rate_hz=rs[0]["rate_hz"],
        delay_measured=_mean(measured),
        delay_measured_max=max(measured, default=None),
        overruns=int(sum(r["overruns"] for r in rs)),
      )
  return out


def _delay_text(delay, c: dict) -> str:
  """The table's delay: the injected steps, or the real latency's rate and measured delay."""
  if delay != REAL:
    return str(delay)
  return (
    f"real, {c['rate_hz']:g} Hz: {_fmt(c['delay_measured'], '.1f')} "
    f"(max {_fmt(c['delay_measured_max'], 'd')}, {c['overruns']} steps late)"
  )


def _fmt(x: float | None, spec: str = ".2f") -> str:
  return "-" if x is None else format(x, spec)


def table(rows: list[dict]) -> str:
  lines = [
    "| mode | delay (steps) | success | 95% interval | episode length (all / successes) "
    "| seam jump (mm) | jerk, commanded / reached (mm/step^3) | motion per step (mm) "
    "| held steps |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for (mode, delay), c in cells(rows).items():
    lo, hi = evaluate.wilson_interval(c["k"], c["n"])
    lines.append(
      f"| {mode} | {_delay_text(delay, c)} | {c['k']}/{c['n']} ({c['k'] / c['n']:.0%}) "
      f"| [{lo:.0%}, {hi:.0%}] | {c['steps']:.0f} / {_fmt(c['steps_success'], '.0f')} "
      f"| {_fmt(c['seam_mm'])} | {_fmt(c['jerk'])} / {_fmt(c['jerk_achieved'])} "
      f"| {c['step_mm']:.2f} | {c['held']:.1f} |"
    )
  return "\n".join(lines)


def _paired(a: list[dict], b: list[dict], field: str) -> list[float]:
  """Per trial index, a's field minus b's, where both have it (trial i of both modes shares its
  layout and noise seeds)."""
  bi = {r["trial"]: r for r in b}
  return [
    r[field] - bi[r["trial"]][field]
    for r in a
    if r["trial"] in bi and r.get(field) is not None and bi[r["trial"]].get(field) is not None
  ]


def _interval(diffs: list[float]) -> str:
  if not diffs:
    return "-"
  mean = float(np.mean(diffs))
  half = 1.96 * float(np.std(diffs, ddof=1)) / np.sqrt(len(diffs)) if len(diffs) > 1 else np.nan
  return f"{mean:+.1f} [{mean - half:+.1f}, {mean + half:+.1f}] (n={len(diffs)})"


def comparisons(rows: list[dict], against: str = "rtc") -> str:
  """`against` vs each other mode over the delays > 0 (and "real") that both ran: success by a
  CMH test stratified by (delay, seed), and the paired differences of the per-trial seam jump and
  jerk (the trials of a stratum share layouts and noise seeds, so trial i of one mode pairs with
  trial i of the other), with normal 95% intervals."""
  by: dict[tuple, list[dict]] = {}
  for r in rows:
    by.setdefault((r["mode"], r["delay"], r["seed"]), []).append(r)
  modes = [m for m in dict.fromkeys(r["mode"] for r in rows) if m != against]
  lines = [
    f"| {against} vs | strata (delay, seed) | success | CMH p | seam jump difference (mm) "
    "| jerk difference (mm/step^3) |",
    "| --- | --- | --- | --- | --- | --- |",
  ]
  for mode in modes:
    keys = sorted(
      ((d, s) for (m, d, s) in by if m == mode and d != 0 and (against, d, s) in by),
      key=lambda k: (_delay_order(k[0]), k[1]),
    )
    if not keys:
      continue
    tables, seams, jerks, ka, kb, na, nb = {}, [], [], 0, 0, 0, 0
    for d, s in keys:
      a, b = by[(against, d, s)], by[(mode, d, s)]
      sa, sb = sum(r["success"] for r in a), sum(r["success"] for r in b)
      tables[(d, s)] = [[sa, len(a) - sa], [sb, len(b) - sb]]
      ka, kb, na, nb = ka + sa, kb + sb, na + len(a), nb + len(b)
      seams += _paired(a, b, "seam_jump_mm")
      jerks += _paired(a, b, "jerk")
    test = significance.cmh_test(tables)
    lines.append(
      f"| {mode} | {len(keys)} | {ka}/{na} vs {kb}/{nb} | {test.p_value:.3g} "
      f"| {_interval(seams)} | {_interval(jerks)} |"
    )
  return "\n".join(lines)


def plot(rows: list[dict], path: pathlib.Path) -> pathlib.Path:
  """Success rate (with 95% intervals), seam jump and commanded jerk against the delay, one line
  per mode; a real-latency cell is a star at its mean measured delay, in its mode's colour."""
  fig, (ax1, ax2, ax3) = plots.pyplot().subplots(1, 3, figsize=(13, 3.5))
  by = cells(rows)
  nan = lambda x: np.nan if x is None else x
  for mode in dict.fromkeys(m for m, _ in by):
    keys = [k for k in by if k[0] == mode and k[1] != REAL]
    d = np.array([k[1] for k in keys])
    plots.success_curve(ax1, d, [(by[k]["k"], by[k]["n"]) for k in keys], mode)
    ax2.plot(d, [nan(by[k]["seam_mm"]) for k in keys], marker="o", label=mode)
    ax3.plot(d, [nan(by[k]["jerk"]) for k in keys], marker="o", label=mode)
    real = by.get((mode, REAL))
    if real is not None and real["delay_measured"] is not None:
      x, p = [real["delay_measured"]], real["k"] / real["n"]
      lo, hi = evaluate.wilson_interval(real["k"], real["n"])
      style = dict(color=ax2.lines[-1].get_color(), marker="*", markersize=10, linestyle="none")
      ax1.errorbar(x, [p], yerr=[[p - lo], [hi - p]], capsize=3, label=f"{mode}, real", **style)
      ax2.plot(x, [nan(real["seam_mm"])], **style)
      ax3.plot(x, [nan(real["jerk"])], **style)
  ax1.set(xlabel="delay (control steps)", ylabel="success rate", ylim=(0, 1))
  ax2.set(xlabel="delay (control steps)", ylabel="seam jump (mm)")
  ax3.set(xlabel="delay (control steps)", ylabel="jerk of the targets (mm/step^3)")
  for ax in (ax1, ax2, ax3):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  return plots.save(fig, path)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--run", required=True)
  parser.add_argument("--task", required=True)
  parser.add_argument("--out", required=True, type=pathlib.Path, help="JSONL, one line per trial")
  parser.add_argument("--plot", type=pathlib.Path, help="write the figure here")
  parser.add_argument(
    "--delays",
    default=",".join(map(str, DELAYS)),
    help=f"control steps (default %(default)s), and {REAL!r} for one cell per mode and seed with the server's real "
    "latency at --rate-hz (the environment steps at that rate while the server computes)",
  )
  parser.add_argument(
    "--rate-hz",
    type=float,
    default=RATE_HZ,
    help=f"control steps per second of the {REAL!r} cells (default {RATE_HZ:g})",
  )
  parser.add_argument(
    "--modes", help=f"of {', '.join(MODES)} (default: all; rtc_train with --rtc-train-run)"
  )
  parser.add_argument(
    "--rtc-train-run", help="the policy trained with train.rtc_max_delay > 0, for rtc_train"
  )
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--trials", type=int, default=20)
  parser.add_argument("--max-steps", type=int, default=200)
  parser.add_argument("--camera", default="gripperPOV")
  args = parser.parse_args(argv)
  ints = lambda s: tuple(int(x) for x in s.split(","))
  modes = [m for m in MODES if m != "rtc_train" or args.rtc_train_run]
  rows = run(
    args.run,
    args.task,
    args.out,
    delays=parse_delays(args.delays),
    modes=tuple(args.modes.split(",")) if args.modes else tuple(modes),
    seeds=ints(args.seeds),
    trials=args.trials,
    max_steps=args.max_steps,
    camera=args.camera,
    rtc_train_run=args.rtc_train_run,
    rate_hz=args.rate_hz,
  )
  print(table(rows))
  print()
  print(comparisons(rows))
  if args.plot:
    print(f"wrote {plot(rows, args.plot)}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
