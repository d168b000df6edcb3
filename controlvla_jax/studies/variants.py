"""The study's arms: where each one's parameters start, whether it has the object branch, what
trains, and the label the report and the figures give it."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Variant:
  """One arm: where its parameters start, whether it has the object branch, what trains."""

  pretrained: bool  # start from the pre-training run (False: from scratch)
  branch: bool  # the object branch (object tokens + control attention)
  mode: str = "full"  # finetune.mode (training/trainable.py); "full" is the paper's recipe
  zero_init: bool = True  # the control K/V start at zero
  extra_steps: bool = False  # add the pre-training's steps to the budget (compute-matched)
  head: str = "diffusion"  # model.head; a pre-trained flow arm starts from a flow pre-training


VARIANTS: dict[str, Variant] = {
  "controlvla": Variant(pretrained=True, branch=True),
  "no_object_branch": Variant(pretrained=True, branch=False),  # "w/o object-centric"
  "no_zero_init": Variant(pretrained=True, branch=True, zero_init=False),
  "branch_no_pretrain": Variant(pretrained=False, branch=True),  # "w/o pre-training"
  "dp_scratch": Variant(pretrained=False, branch=False),  # Diffusion Policy from scratch
  "branch_only": Variant(pretrained=True, branch=True, mode="branch"),  # gradient-masked preset
  "dp_scratch_matched": Variant(pretrained=False, branch=False, extra_steps=True),
  # The paper's ControlVLA@pi0: the same branch on a flow-matching head, and that head alone.
  "controlvla_flow": Variant(pretrained=True, branch=True, head="flow"),
  "flow_no_object_branch": Variant(pretrained=True, branch=False, head="flow"),
}
# The arms a study runs unless it names its own: the flow arms need a second pre-training, so
# a study takes them by naming them (variants=(..., "controlvla_flow", "flow_no_object_branch")).
DEFAULT_VARIANTS = tuple(k for k, v in VARIANTS.items() if v.head == "diffusion")
BASELINE = "dp_scratch"  # the arm the pilot trains
MATCHED = "dp_scratch_matched"  # the compute-matched arm (pre-training's steps + B)
FLOW_PAIR = ("controlvla_flow", "flow_no_object_branch")  # the flow head's own comparison

LABELS = {
  "controlvla": "ControlVLA (`full` mode)",
  "no_object_branch": "w/o object-centric (`full`)",
  "no_zero_init": "w/o zero init (`full`)",
  "branch_no_pretrain": "w/o pre-training (`full`)",
  "dp_scratch": "Diffusion Policy, scratch",
  "branch_only": "ControlVLA, gradient-masked `branch` preset (branch only trains)",
  "dp_scratch_matched": "Diffusion Policy, scratch, pre-training's steps + B (compute-matched)",
  "controlvla_flow": "ControlVLA, flow-matching head (`full`; the paper's ControlVLA@pi0)",
  "flow_no_object_branch": "flow-matching head w/o object-centric (`full`)",
}
BASELINE_LABEL = LABELS[BASELINE]


def label(variant: str) -> str:
  return LABELS.get(variant, variant)
