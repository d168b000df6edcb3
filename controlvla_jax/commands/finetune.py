"""`controlvla finetune --config NAME --pretrained RUN_DIR`: few-shot fine-tune with the object
branch.

The model is the pre-trained run's (its config.json), with the fine-tune config's object branch
(model.object_branch, model.zero_init_control, model.objects) added; any other model key comes
from --pretrained, so a pre-training made with model overrides needs none repeated here. A
`--set model.KEY=...` that changes the pre-trained tensors is refused, by key. What trains is
finetune.mode (`full`, the paper's recipe, by default).

Before anything loads or is written, every fine-tune dataset is checked from its files: DROID's
schema, object masks for model.objects.num_objects objects, and, where `controlvla masks` made
them (masks.json), `object_names` equal to the masks' names in their order.

  controlvla finetune --config tiny_finetune --pretrained runs/my_pretrain \\
      --data-dir data --dataset my_demos_masks --workdir runs/my_finetune \\
      --set task="put the cube in the bowl" object_names="['cube', 'bowl']"
"""

from controlvla_jax.commands import train
from controlvla_jax.errors import UserError


def add_arguments(parser):
  train.add_common(parser)
  parser.add_argument(
    "--pretrained",
    help="run directory of the pre-training (config.json, "
    "norm_stats.json, checkpoints/); omit with --set finetune.use_pretrained=False",
  )


def check_datasets(cfg) -> None:
  """Each fine-tune dataset's schema, masks and mask names, from its JSON files (no TensorFlow)."""
  from controlvla_jax.data import droid
  from controlvla_jax.objects import provenance
  from controlvla_jax.training import preflight

  n = cfg.model.num_objects  # 0 without the object branch
  for spec in cfg.data.datasets:
    version_dir = preflight.dataset_dir(spec.name, spec.data_dir)
    flat = droid.flat_shapes_json(version_dir)
    if flat is None:  # not written by TFDS here (no features.json): the pipeline checks it
      continue
    where = f"--dataset {spec.name} ({version_dir})"
    masks = flat.get("steps/observation/object_masks")
    if n and masks is None:
      raise UserError(
        f"{where} has no object masks (observation/object_masks); the object branch needs "
        f"{n} per frame",
        f"add them with `controlvla masks --data-dir {spec.data_dir} --dataset {spec.name} "
        f"--out {spec.name}_masks ...` and fine-tune on {spec.name}_masks",
      )
    record = provenance.read(version_dir) if masks is not None else None
    if n and masks[0] != n:
      made = f" ({record['objects']})" if record else ""
      raise UserError(
        f"{where} has masks of {masks[0]} objects{made}; model.objects.num_objects={n} "
        f"(object_names {list(cfg.object_names)})",
        "name the masks' objects in their order with object_names and set "
        f"model.objects.num_objects={masks[0]}, or make the masks again for these objects",
      )
    problems = droid.schema_problems(flat, cfg.data.image_key, n)
    if problems:
      raise UserError(
        f"{where} is not in DROID's schema as this config needs it: " + "; ".join(problems),
        "write your demos with `controlvla convert`, then add masks with `controlvla masks`",
      )
    if n:
      provenance.check_names(record, cfg.object_names, where)


def check_data_config(cfg, pretrained: str | None) -> None:
  """The fine-tune's data keys give the pre-trained model's inputs (its proprio representation
  and action space), with the keys to set when the pre-training ran with others."""
  from controlvla_jax.data import pipeline
  from controlvla_jax.training import rundir

  try:
    pipeline.check_config(cfg)
  except ValueError as e:
    pre = rundir.read_config(pretrained, "--pretrained")[0] if pretrained else None
    keys = ("proprio", "action_space")
    differ = [f"data.{k}={getattr(pre.data, k)}" for k in keys if pre and _differs(pre, cfg, k)]
    raise UserError(
      str(e),
      f"the pre-training ran with {' '.join(differ)}: add --set {' '.join(differ)}"
      if differ
      else "fine-tuning takes the model from --pretrained: give data keys that fit it",
    ) from None


def _differs(pre, cfg, key: str) -> bool:
  return getattr(pre.data, key) != getattr(cfg.data, key)


def run(args):
  checks = [lambda cfg: check_data_config(cfg, args.pretrained), check_datasets]
  return train.run_phase(args, "finetune", pretrained=args.pretrained, checks=checks)
