"""Task-irrelevant tasks: new object / destination / push-direction combinations.

The paper's Stage 1 also learns from trajectories of tasks other than the evaluated ones
(its off-task Bridge episodes). These tasks reuse the scene's objects in combinations no
evaluated task uses; their demonstrations are stored without instruction and with failed
attempts kept. `OTHER_TASKS` lists every task-irrelevant task (the three of tasks.py and the
ones registered here); importing tap_core.sim registers them.

Push forward / back move the pumpkin along x (forward = +x, away from the robot) out of a
30 x 30 cm arena like push left / right's (shifted 2 cm so the edge stays reachable), with the
same > 50% footprint rule.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from tap_core.sim.objects import ALL_OBJECTS, TASK_OBJECTS
from tap_core.sim.robot import HOME_EE_POS
from tap_core.sim.tasks import (
    LiftBlock,
    PickPlaceTask,
    PushPumpkin,
    Scene,
    out_fraction,
    register,
)


@register
class PutSpoonOnPlate(PickPlaceTask):
    """Task-irrelevant data: the spoon onto the plate."""

    name = "put_spoon_on_plate"
    instructions = ("put the spoon on the plate", "place the spoon onto the plate",
                    "move the spoon to the plate")
    max_steps = 60
    source, destination, others = "spoon", "plate", ("yellow_block", "eggplant")


@register
class PutCarrotOnTowel(PickPlaceTask):
    """Task-irrelevant data: the carrot onto the towel."""

    name = "put_carrot_on_towel"
    instructions = ("put the carrot on the towel", "place the carrot onto the blue towel",
                    "move the carrot to the towel")
    max_steps = 60
    source, destination, others = "carrot", "towel", ("pumpkin", "yellow_block")


@register
class StackYellowOnGreen(PickPlaceTask):
    """Task-irrelevant data: the yellow block onto the green block (the reverse stack)."""

    name = "stack_yellow_on_green"
    instructions = ("stack the yellow block on the green block",
                    "put the yellow block on top of the green block",
                    "place the yellow cube onto the green cube")
    max_steps = 60
    source, destination, others = "yellow_block", "green_block", ("carrot", "spoon")


@register
class PutEggplantOnTowel(PickPlaceTask):
    """Task-irrelevant data: the eggplant onto the towel."""

    name = "put_eggplant_on_towel"
    instructions = ("put the eggplant on the towel", "place the eggplant onto the towel",
                    "move the eggplant to the blue towel")
    max_steps = 80
    source, destination, others = "eggplant", "towel", ("spoon", "green_block")


@register
class PutSpoonInBasket(PickPlaceTask):
    """Task-irrelevant data: the spoon into the basket."""

    name = "put_spoon_in_basket"
    instructions = ("put the spoon in the basket", "drop the spoon into the yellow basket",
                    "place the spoon in the basket")
    max_steps = 80
    z_gap = 0.06
    source, destination, others = "spoon", "basket", ("pumpkin", "yellow_block")


@register
class PutGreenBlockOnPlate(PickPlaceTask):
    """Task-irrelevant data: the green block onto the plate."""

    name = "put_green_block_on_plate"
    instructions = ("put the green block on the plate", "place the green cube onto the plate",
                    "move the green block to the plate")
    max_steps = 60
    source, destination, others = "green_block", "plate", ("carrot", "towel")


@register
class LiftCarrot(LiftBlock):
    """Task-irrelevant data: grasp the carrot and lift it."""

    name = "lift_carrot"
    instructions = ("lift the carrot", "pick up the carrot", "raise the carrot off the table")
    source, others = "carrot", ("plate", "green_block")


@register
class LiftYellowBlock(LiftBlock):
    """Task-irrelevant data: grasp the yellow block and lift it."""

    name = "lift_yellow_block"
    instructions = ("lift the yellow block", "pick up the yellow cube",
                    "raise the yellow block off the table")
    source, others = "yellow_block", ("spoon", "eggplant")


class PushPumpkinAlongX(PushPumpkin):
    """Push the pumpkin out of the arena past its far (+x) or near (-x) edge."""

    axis: ClassVar[int] = 0  # table axis of the push (PushPumpkin pushes along y: 1)

    def valid_position(self, name: str, x: float, y: float) -> bool:
        # keep the other objects off the push line (y = the arena's centre line)
        py = self.arena_centre[1]
        return name == "pumpkin" or abs(y - py) > self.band + 0.01 + ALL_OBJECTS[name].footprint / 2

    def path_segments(self, env: Scene) -> list[tuple[np.ndarray, np.ndarray]]:
        p = env.object_pos("pumpkin")[:2]
        goal = p + np.array([self.direction * (self.arena_half + 0.06), 0.0])
        start = p - np.array([self.direction * 0.08, 0.0])
        return [(start, goal), (np.array(HOME_EE_POS[:2]), start)]

    @property
    def edge(self) -> float:
        """x of the arena edge the pumpkin must cross."""
        return self.arena_centre[0] + self.direction * self.arena_half

    def pumpkin_out_fraction(self, env: Scene) -> float:
        """Share of the pumpkin's footprint beyond the goal edge."""
        x = env.object_pos("pumpkin")[0]
        return out_fraction(x, TASK_OBJECTS["pumpkin"].half_extents[0], self.edge, self.direction)


@register
class PushPumpkinForward(PushPumpkinAlongX):
    """Task-irrelevant data: push the pumpkin away from the robot, out of the arena."""

    name = "push_pumpkin_forward"
    instructions = ("push the pumpkin forward", "slide the pumpkin away from the robot",
                    "push the pumpkin out of the square at the far side")
    direction = 1.0
    arena_centre = (0.28, 0.0)  # m: the far edge (0.43 m) stays inside the arm's workspace


@register
class PushPumpkinBack(PushPumpkinAlongX):
    """Task-irrelevant data: pull the pumpkin towards the robot, out of the arena."""

    name = "push_pumpkin_back"
    instructions = ("push the pumpkin back", "pull the pumpkin towards the robot",
                    "push the pumpkin out of the square at the near side")
    direction = -1.0
    arena_centre = (0.32, 0.0)  # m: the near edge (0.17 m) stays clear of the robot's base


NEW_OTHER_TASKS = ("put_spoon_on_plate", "put_carrot_on_towel", "stack_yellow_on_green",
                   "put_eggplant_on_towel", "put_spoon_in_basket", "put_green_block_on_plate",
                   "lift_carrot", "lift_yellow_block", "push_pumpkin_forward",
                   "push_pumpkin_back")
OTHER_TASKS = ("push_pumpkin_right", "lift_block", "put_carrot_in_basket", *NEW_OTHER_TASKS)
