"""The Meta-World suites the embedded benchmark evaluates: their skills, each skill's instruction and
paraphrases, and each suite's step limit.

- `mt10`: the ten MT10 skills, the analogue of LIBERO-Goal (distinct skills in one scene family);
- `button`: four button-press variants that share one motor primitive, the analogue of the
  paper's entangled Object / Long suites;
- `pretrain`: every other MT50 task (never evaluated); theta_base's data by default is NAIVE_PRETRAIN, those
  of them that share no family with a suite skill (below).
"""

from __future__ import annotations

from tvaudit.envs.base import Skill, Suite

META_WORLD_STEP_CAP = 500  # Meta-World's max_path_length; step 501 raises inside Meta-World

# (name, instruction, paraphrases) for all 50 MT50 tasks.
_TEXT: dict[str, tuple[str, tuple[str, ...]]] = {
    "reach": ("reach the red goal position", (
        "move the gripper to the goal", "put the hand at the target point", "go to the marked target location")),
    "push": ("push the puck to the goal", (
        "slide the puck over to the target", "shove the disc to the marked spot",
        "move the puck along the table to the goal")),
    "pick-place": ("pick up the puck and place it at the goal", (
        "grasp the puck and put it on the target", "lift the disc and set it down at the goal",
        "pick the puck and move it to the marked spot")),
    "door-open": ("open the door", (
        "pull the door open", "swing the door open by its handle", "open up the door")),
    "drawer-open": ("open the drawer", (
        "pull the drawer out", "slide the drawer open", "pull out the drawer by its handle")),
    "drawer-close": ("close the drawer", (
        "push the drawer shut", "slide the drawer closed", "push the drawer back in")),
    "button-press-topdown": ("press the button from the top", (
        "push the button down from above", "press down on the button", "press the button top down")),
    "peg-insert-side": ("insert the peg into the hole from the side", (
        "push the peg sideways into the hole", "put the peg in the side hole",
        "grasp the peg and insert it into the hole")),
    "window-open": ("slide the window open", (
        "open the window", "push the window to the open position", "slide the window pane open")),
    "window-close": ("slide the window closed", (
        "close the window", "push the window shut", "slide the window pane closed")),
    "button-press": ("press the button from the front", (
        "push the button in from the front", "press the button horizontally", "push the front button")),
    "button-press-wall": ("press the button behind the wall from the front", (
        "reach past the wall and push the button in", "press the front button beside the wall",
        "push the button that is behind the wall")),
    "button-press-topdown-wall": ("press the button behind the wall from the top", (
        "push down the button that is behind the wall", "press the walled button from above",
        "press the button top down past the wall")),
    "assembly": ("put the ring onto the peg", (
        "assemble the ring on the peg", "place the nut over the peg", "slide the ring down onto the peg")),
    "basketball": ("dunk the ball into the basket", (
        "put the ball in the hoop", "pick up the ball and drop it through the basket", "score the ball in the basket")),
    "bin-picking": ("move the puck from one bin to the other", (
        "pick the puck out of the bin and put it in the other bin", "transfer the puck between the bins",
        "grasp the puck and place it in the second bin")),
    "box-close": ("put the lid on the box", (
        "close the box with its lid", "grasp the lid and cover the box", "place the lid onto the box")),
    "coffee-button": ("press the button on the coffee machine", (
        "push the coffee machine button", "start the coffee machine", "press the coffee button")),
    "coffee-pull": ("pull the mug away from the coffee machine", (
        "take the mug out from under the coffee machine", "pull the cup back from the machine",
        "move the mug away from the coffee maker")),
    "coffee-push": ("push the mug under the coffee machine", (
        "slide the cup beneath the coffee maker", "move the mug into the coffee machine",
        "push the cup under the spout")),
    "dial-turn": ("turn the dial", (
        "rotate the dial", "spin the knob around", "twist the dial")),
    "disassemble": ("take the ring off the peg", (
        "pull the nut off the peg", "lift the ring off the peg", "disassemble the ring from the peg")),
    "door-close": ("close the door", (
        "push the door shut", "swing the door closed", "shut the door")),
    "door-lock": ("lock the door by turning the lock", (
        "turn the door lock", "rotate the lock to lock the door", "lock the door")),
    "door-unlock": ("unlock the door by turning the lock", (
        "turn the door lock back", "rotate the lock to unlock the door", "unlock the door")),
    "faucet-close": ("turn the faucet off", (
        "close the faucet", "rotate the faucet handle to close it", "shut off the tap")),
    "faucet-open": ("turn the faucet on", (
        "open the faucet", "rotate the faucet handle to open it", "turn on the tap")),
    "hammer": ("hammer the nail into the wall", (
        "use the hammer to drive the nail in", "pick up the hammer and hit the nail",
        "knock the nail in with the hammer")),
    "hand-insert": ("put the hand into the hole", (
        "insert the gripper into the hole", "reach down into the hole", "move the hand into the opening")),
    "handle-press-side": ("press the handle down from the side", (
        "push the side handle down", "press down the handle sideways", "lower the handle from the side")),
    "handle-press": ("press the handle down", (
        "push the handle down", "press down on the handle", "lower the handle")),
    "handle-pull-side": ("pull the handle up from the side", (
        "lift the side handle", "pull up the handle sideways", "raise the handle from the side")),
    "handle-pull": ("pull the handle up", (
        "lift the handle", "pull up on the handle", "raise the handle")),
    "lever-pull": ("pull the lever up", (
        "lift the lever", "raise the lever", "pull up on the lever")),
    "peg-unplug-side": ("unplug the peg from the side", (
        "pull the peg out sideways", "remove the peg from the hole", "unplug the peg")),
    "pick-out-of-hole": ("pick the peg out of the hole", (
        "lift the peg out of the hole", "take the peg out of the hole", "pull the peg up out of the hole")),
    "pick-place-wall": ("pick up the puck and place it at the goal behind the wall", (
        "lift the puck over the wall and put it on the target", "carry the puck past the wall to the goal",
        "pick the puck and set it down beyond the wall")),
    "plate-slide-back-side": ("slide the plate back into the cabinet from the side", (
        "push the plate sideways back into the cabinet", "return the plate into the cabinet from the side",
        "slide the plate back in sideways")),
    "plate-slide-back": ("slide the plate back into the cabinet", (
        "push the plate back into the cabinet", "return the plate into the cabinet", "slide the plate back in")),
    "plate-slide-side": ("slide the plate into the cabinet from the side", (
        "push the plate sideways into the cabinet", "slide the plate in sideways",
        "move the plate into the cabinet from the side")),
    "plate-slide": ("slide the plate into the cabinet", (
        "push the plate into the cabinet", "slide the plate in", "move the plate into the cabinet")),
    "push-back": ("push the puck back to the goal", (
        "pull the puck backwards to the target", "move the puck back to the marked spot",
        "slide the puck back to the goal")),
    "push-wall": ("push the puck to the goal behind the wall", (
        "slide the puck around the wall to the target", "push the disc past the wall to the goal",
        "move the puck around the wall to the goal")),
    "reach-wall": ("reach the goal position behind the wall", (
        "move the gripper over the wall to the goal", "put the hand at the target beyond the wall",
        "reach past the wall to the target")),
    "shelf-place": ("put the puck on the shelf", (
        "place the puck onto the shelf", "pick up the puck and set it on the shelf", "move the puck up to the shelf")),
    "soccer": ("kick the ball into the goal", (
        "push the soccer ball into the net", "score the ball in the goal", "roll the ball into the goal")),
    "stick-pull": ("pull the container with the stick", (
        "grab the stick and use it to pull the container", "use the stick to drag the thermos",
        "pull the container towards you with the stick")),
    "stick-push": ("push the container with the stick", (
        "grab the stick and use it to push the container", "use the stick to push the thermos",
        "push the container away with the stick")),
    "sweep-into": ("sweep the puck into the hole", (
        "push the puck into the hole", "sweep the disc into the opening", "slide the puck into the hole")),
    "sweep": ("sweep the puck off the table", (
        "push the puck off the edge of the table", "sweep the disc off the table", "slide the puck off the table")),
}

MT10 = ("reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close")
BUTTON = ("button-press", "button-press-topdown", "button-press-wall", "button-press-topdown-wall")
PRETRAIN = tuple(sorted(set(_TEXT) - set(MT10) - set(BUTTON)))

# The task-naive rule: theta_base trains on the pretrain tasks that share no family (an object, or a motion) with
# any skill of mt10 or button, so that a suite skill is new to it; both suites at once, so their banks share one
# theta_base. Trained on every pretrain task, theta_base did half of mt10 (docs/bank.md has the measurements).
FAMILIES: dict[str, tuple[str, ...]] = {
    "reach the goal with the hand": ("reach", "reach-wall", "hand-insert"),
    "push an object over the table": ("push", "push-back", "push-wall", "sweep", "sweep-into", "coffee-push",
                                      "soccer", "stick-push"),
    "pick an object and place it": ("pick-place", "pick-place-wall", "bin-picking", "shelf-place", "basketball",
                                    "pick-out-of-hole", "box-close", "peg-insert-side"),
    "door": ("door-open", "door-close", "door-lock", "door-unlock"),
    "drawer": ("drawer-open", "drawer-close"),
    "peg": ("peg-insert-side", "peg-unplug-side"),
    "slide a part along its rail": ("drawer-open", "drawer-close", "window-open", "window-close", "plate-slide",
                                    "plate-slide-back", "plate-slide-side", "plate-slide-back-side", "faucet-open",
                                    "faucet-close"),
    "press a button or handle": (*BUTTON, "coffee-button", "handle-press", "handle-press-side"),
}


def naive_pretrain(suite_skills: tuple[str, ...] = MT10 + BUTTON) -> tuple[str, ...]:
    """The pretrain tasks that share no family with any of `suite_skills`."""
    shared = {f for f, tasks in FAMILIES.items() if set(tasks) & set(suite_skills)}
    return tuple(t for t in PRETRAIN if not any(t in FAMILIES[f] for f in shared))


NAIVE_PRETRAIN = naive_pretrain()

# Step limits, from the scripted experts' episode lengths (no action noise, stop at first success,
# init indices 0-39, measured once with a loop over scripted_expert):
# mt10 successful episodes took 29-118 steps except peg-insert-side (p95 204, max 284), so 300
# (above the longest seen, about 1.5x the slowest skill's p95); the button family took at most
# 70 steps, so 150 (about 2x). pretrain is never evaluated: Meta-World's own cap.
_SUITE_SKILLS = {"mt10": (MT10, 300), "button": (BUTTON, 150), "pretrain": (PRETRAIN, META_WORLD_STEP_CAP)}


def _skill(name: str) -> Skill:
    instruction, paraphrases = _TEXT[name]
    return Skill(name, instruction, paraphrases)


def meta_world_suites() -> dict[str, Suite]:
    """Every suite by name, built afresh."""
    return {name: Suite(name, tuple(_skill(s) for s in skills), max_steps)
            for name, (skills, max_steps) in _SUITE_SKILLS.items()}
