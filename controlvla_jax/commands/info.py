"""`controlvla info --config NAME`: parameter counts by component, the token layout, and for an
experiment its task, objects, fine-tuning mode and step budget."""

from __future__ import annotations

import argparse

from controlvla_jax.commands import data_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--config",
    default="paper",
    help="a model size (tiny, paper), an experiment in configs/ or a .py file",
  )
  data_args.add_overrides(parser, "model.denoiser.depth=4")


def _experiment(name: str, overrides):
  """-> (experiment config or None, policy config)."""
  from controlvla_jax import config as experiment
  from controlvla_jax.models import config as mc

  if name in mc.VARIANTS:  # a model size; its overrides are typed like an experiment's
    base = experiment.ExperimentConfig(model=mc.VARIANTS[name]())
    return None, experiment.validate(experiment.override(base, overrides)).model
  if name not in experiment.available() and not name.endswith(".py") and "/" not in name:
    raise experiment.UserError(
      f"unknown config {name!r}", experiment.unknown_config_hint(name, list(mc.VARIANTS))
    )
  exp = experiment.get(name, overrides)
  return exp, exp.model


def _head(cfg) -> str:
  if cfg.head == "flow":
    f = cfg.flow
    return (
      f"flow (velocity of x_t = t noise + (1 - t) actions; t ~ {f.time_min:g} + "
      f"{1 - f.time_min:g} Beta({f.time_beta_a:g}, {f.time_beta_b:g}); "
      f"{f.euler_steps} Euler steps)"
    )
  d = cfg.diffusion
  return (
    f"diffusion (DDPM epsilon, {d.train_steps} steps {d.beta_schedule}; "
    f"{d.inference_steps} DDIM steps)"
  )


def _row(width: int, name: str, n: int) -> str:
  return f"{name:<{width}}{n:>14,d}  ({n / 1e6:.2f}M)"


def _print_branch(cfg, counts: dict[str, int], width: int) -> None:
  from controlvla_jax.models import param_counts

  d, depth = cfg.denoiser.width, cfg.denoiser.depth
  live = counts[param_counts.CONTROL_KV]
  packed = depth * 3 * (d * d + d)
  branch = param_counts.branch_params(cfg)
  print(_row(width, "fine-tuning adds (the object branch)", branch))
  print(
    f"  of which the live control K_z, V_z: {live:,d} ({live / 1e6:.2f}M) = {depth} layers x 2 x "
    f"({d} x {d} + {d}); the released packed control projection holds a Q third more, computed "
    f'and discarded: {packed:,d} ({packed / 1e6:.2f}M), the paper\'s "~5M"'
  )


def _print_experiment(name: str, exp) -> None:
  from controlvla_jax import experiments

  print(f"\nexperiment {name!r}")
  if exp.task:
    print(f"  instruction   {exp.task}")
  if exp.object_names:
    print(f"  objects       {', '.join(exp.object_names)} (mask order)")
  task = experiments.paper_task(name)
  if task is not None:
    rate = (
      f"{task.success_rate:.1%} ({task.success_note})"
      if task.success_rate is not None
      else "not published per task"
    )
    print(f"  paper task    {task.title}, {task.kind}; {task.demos} demos; success {rate}")
  print(f"  finetune mode {exp.finetune.mode}")
  print(f"  step budget   {_budget(exp, task)}")
  d = exp.data
  rates = (
    f" (demos at {d.source_rate_hz:g} Hz run at {d.target_rate_hz:g} Hz)"
    if d.source_rate_hz > 0 and d.target_rate_hz > 0
    else ""
  )
  print(f"  frame stride  {d.frame_stride}{rates}")
  print(
    f"  optimizer     lr {exp.optim.lr:g}, vision + object encoder lr {exp.optim.vision_lr:g}, "
    f"warm-up {exp.optim.warmup_steps}, grad clip {exp.optim.grad_clip or 'off'}"
  )


def _budget(exp, task) -> str:
  """How many steps the run takes and how that was computed: from the data's windows when it
  is there (train.epochs), else the configured or estimated steps."""
  from controlvla_jax import experiments
  from controlvla_jax.data import budget

  if exp.train.epochs <= 0:
    return f"{exp.train.steps:,d} steps at batch {exp.data.batch_size}"
  where = ", ".join(f"{s.data_dir}/{s.name}" for s in exp.data.datasets)
  try:
    plan = budget.budget(exp)
  except Exception as e:  # noqa: BLE001 - the data is not there (yet): say so and estimate
    reason = str(e).splitlines()[0] if str(e) else type(e).__name__
    text = (
      f"{exp.train.epochs:g} epochs x the windows of {where} (one per recorded step) / batch "
      f"{exp.data.batch_size}, counted when the run starts; the data cannot be read now ({reason})"
    )
    if task is not None:
      text += (
        f"; at ~{experiments.ASSUMED_DEMO_SECONDS:g} s a demo and "
        f"{experiments.FINETUNE_SOURCE_HZ:g} Hz the paper's {task.demos} demos hold "
        f"~{task.assumed_windows:,d} windows: ~{task.estimated_steps:,d} steps"
      )
    return text
  return f"{plan.describe()}, counted in {where}"


def run(args: argparse.Namespace) -> int:
  from controlvla_jax.models import param_counts

  exp, cfg = _experiment(args.config, args.set)
  with_branch = cfg.with_object_branch(cfg.zero_init_control)
  counts = param_counts.count_by_component(with_branch)
  width = max(len(k) for k in counts) + 2
  print(
    f"policy {cfg.name!r}: T_o={cfg.obs_horizon} T_a={cfg.action_horizon} "
    f"action_dim={cfg.action_dim} proprio_dim={cfg.proprio_dim} text_dim={cfg.text_dim}"
  )
  print(f"action head {_head(cfg)}")
  print(
    f"memory tokens {cfg.memory_length} (T_o x {cfg.vision.num_tokens} vision + T_o x "
    f"{cfg.proprio_tokens} proprio + text + time); control tokens {with_branch.control_length} "
    f"({cfg.objects.num_objects} objects x 2 of the current frame + time)\n"
  )
  print(f"{'component':<{width}}{'parameters':>14}")
  for name, n in counts.items():
    print(_row(width, name, n))
  branch = param_counts.branch_params(with_branch)
  total = sum(counts.values())
  print(_row(width, "total with object branch", total))
  print(_row(width, "pre-training policy", total - branch))
  _print_branch(with_branch, counts, width)
  if exp is not None:
    _print_experiment(args.config, exp)
  return 0
