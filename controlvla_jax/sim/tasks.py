"""Meta-World v3 tasks: language instruction and task objects (for masks) of each.

Objects are MuJoCo body names (a body with its child bodies, see `sim/masks.py`) or, where the
target is only a marker, site names such as "goal". They were read off each model's body and site
lists and checked on rendered masks; `tests/sim/test_tasks.py` resolves every one in its model.
Mask channel i of a task is objects[i].

This module imports neither Meta-World nor MuJoCo, so the CLI and configs can use it cheaply; the
ML45 split below is tested to equal `metaworld.env_dict.ML45_V3`.
"""

from __future__ import annotations

import dataclasses
import difflib


@dataclasses.dataclass(frozen=True)
class TaskSpec:
  name: str  # Meta-World environment name, e.g. "pick-place-v3"
  instruction: str  # the language instruction recorded with every demo
  objects: tuple[str, ...]  # task objects in mask order: body or site names


def _spec(name: str, instruction: str, *objects: str) -> TaskSpec:
  return TaskSpec(name, instruction, objects)


_SPECS = (
  _spec("assembly-v3", "pick up the nut and place it onto the peg", "RoundNut", "peg"),
  _spec("basketball-v3", "dunk the basketball into the basket", "bsktball", "basket_goal"),
  _spec(
    "bin-picking-v3",
    "pick up the block in the red bin and place it in the blue bin",
    "obj",
    "binA",
    "binB",
  ),
  _spec("box-close-v3", "pick up the lid and close the box with it", "top_link", "box"),
  _spec("button-press-topdown-v3", "press the button from the top", "button", "buttonbox"),
  _spec(
    "button-press-topdown-wall-v3",
    "reach over the wall and press the button from the top",
    "button",
    "buttonbox",
    "wall",
  ),
  _spec("button-press-v3", "press the button", "button", "buttonbox"),
  _spec(
    "button-press-wall-v3",
    "reach past the wall and press the button",
    "button",
    "buttonbox",
    "wall",
  ),
  _spec("coffee-button-v3", "push the button on the coffee machine", "cmbutton", "coffee_machine"),
  _spec(
    "coffee-pull-v3", "pull the mug out from under the coffee machine", "obj", "coffee_machine"
  ),
  _spec("coffee-push-v3", "push the mug under the coffee machine", "obj", "coffee_machine"),
  _spec("dial-turn-v3", "turn the dial", "dial"),
  _spec("disassemble-v3", "pull the nut off the peg", "RoundNut", "peg"),
  _spec("door-close-v3", "close the door", "door_link", "doorlockB"),
  _spec("door-lock-v3", "lock the door by turning the lock down", "lock_link", "door_link"),
  _spec("door-open-v3", "open the door", "door_link", "doorlockB"),
  _spec("door-unlock-v3", "unlock the door by turning the lock up", "lock_link", "door_link"),
  _spec("drawer-close-v3", "push the drawer closed", "drawer_link", "drawercase_link"),
  _spec("drawer-open-v3", "pull the drawer open", "drawer_link", "drawercase_link"),
  _spec("faucet-close-v3", "turn the faucet handle to close it", "faucet_link2", "faucetBase"),
  _spec("faucet-open-v3", "turn the faucet handle to open it", "faucet_link2", "faucetBase"),
  _spec("hammer-v3", "pick up the hammer and hammer the nail into the wall", "hammer", "nail_link"),
  _spec("hand-insert-v3", "pick up the block and put it into the hole", "obj", "goal"),
  _spec("handle-press-side-v3", "press the handle down from the side", "handle_link", "hdlprs"),
  _spec("handle-press-v3", "press the handle down", "handle_link", "hdlprs"),
  _spec("handle-pull-side-v3", "pull the handle up from the side", "handle_link", "hdlprs"),
  _spec("handle-pull-v3", "pull the handle up", "handle_link", "hdlprs"),
  _spec("lever-pull-v3", "pull the lever up", "lever"),
  _spec("peg-insert-side-v3", "pick up the peg and insert it sideways into the hole", "peg", "box"),
  _spec("peg-unplug-side-v3", "pull the peg out of the socket sideways", "plug1", "box"),
  _spec(
    "pick-out-of-hole-v3", "pick the puck out of the hole and lift it to the goal", "obj", "goal"
  ),
  _spec("pick-place-v3", "pick up the puck and place it at the goal", "obj", "goal"),
  _spec(
    "pick-place-wall-v3",
    "pick up the puck, lift it over the wall and place it at the goal",
    "obj",
    "goal",
    "wall",
  ),
  _spec(
    "plate-slide-back-side-v3",
    "slide the plate sideways out of the cabinet",
    "puck_channel",
    "puck_goal",
  ),
  _spec(
    "plate-slide-back-v3", "slide the plate back out of the cabinet", "puck_channel", "puck_goal"
  ),
  _spec(
    "plate-slide-side-v3", "slide the plate sideways into the cabinet", "puck_channel", "puck_goal"
  ),
  _spec("plate-slide-v3", "slide the plate into the cabinet", "puck_channel", "puck_goal"),
  _spec("push-back-v3", "push the puck back to the goal", "obj", "goal"),
  _spec("push-v3", "push the puck to the goal", "obj", "goal"),
  _spec("push-wall-v3", "push the puck around the wall to the goal", "obj", "goal", "wall"),
  _spec("reach-v3", "reach the goal", "goal"),
  _spec("reach-wall-v3", "reach over the wall to the goal", "goal", "wall"),
  _spec("shelf-place-v3", "pick up the block and place it on the shelf", "obj", "shelf"),
  _spec("soccer-v3", "push the ball into the goal", "soccer_ball", "goal_whole"),
  _spec("stick-pull-v3", "grasp the stick and pull the thermos with it", "stick", "object"),
  _spec("stick-push-v3", "grasp the stick and push the thermos with it", "stick", "object"),
  _spec("sweep-into-v3", "sweep the puck into the hole", "obj", "goal"),
  _spec("sweep-v3", "sweep the puck off the table", "obj"),
  _spec("window-close-v3", "slide the window closed", "windowb_a", "window"),
  _spec("window-open-v3", "slide the window open", "windowb_a", "window"),
)
TASKS: dict[str, TaskSpec] = {spec.name: spec for spec in _SPECS}

ML45_TEST = ("bin-picking-v3", "box-close-v3", "hand-insert-v3", "door-lock-v3", "door-unlock-v3")
ML45_TRAIN = tuple(name for name in TASKS if name not in ML45_TEST)
# Names accepted by `parse` for a whole split.
GROUPS = {"ml45-train": ML45_TRAIN, "ml45-test": ML45_TEST, "all": tuple(TASKS)}


def get(name: str) -> TaskSpec:
  """The spec of a task, with a "did you mean" on typos."""
  if name in TASKS:
    return TASKS[name]
  close = difflib.get_close_matches(name, TASKS, n=3)
  hint = f" Did you mean {', '.join(close)}?" if close else ""
  raise ValueError(f"Unknown Meta-World task {name!r}.{hint}")


def parse(names: str) -> tuple[str, ...]:
  """Comma-separated task names or group names ("ml45-train", "ml45-test", "all"), in order."""
  out: list[str] = []
  for item in (s.strip() for s in names.split(",")):
    if item:
      for name in GROUPS.get(item.lower(), (item,)):
        get(name)
        if name not in out:
          out.append(name)
  return tuple(out)
