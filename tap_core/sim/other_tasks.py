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

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from tap_core.sim.objects import ALL_OBJECTS, TASK_OBJECTS
from tap_core.sim.robot import HOME_EE_POS
from tap_core.sim.tasks import (
    LiftBlock,
    PickPlaceTask,
    PushPumpkin,
    Scene,
    Task,
    out_fraction,
    register,
)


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


@dataclass(frozen=True)
class OtherTask:
    """One task-irrelevant task: the skill it reuses (`kind`) and what it sets of that skill's
    class variables; None leaves the kind's own value."""

    kind: type[Task]  # PickPlaceTask, LiftBlock or PushPumpkinAlongX
    name: str  # the registered name (TASKS)
    doc: str  # the task class's docstring
    instructions: tuple[str, ...]  # paper phrasing first, then paraphrases
    source: str  # the object to manipulate
    others: tuple[str, ...]  # objects of other tasks in the scene
    destination: str | None = None  # pick-and-place: where the source goes
    max_steps: int | None = None
    z_gap: float | None = None  # m: the on-target rule's vertical gap (the basket's 6 cm)
    direction: float | None = None  # pushes along x: +1 forward (away from the robot), -1 back
    arena_centre: tuple[float, float] | None = None  # m: pushes along x

    def task_class(self) -> type[Task]:
        """This row as a Task class of its kind (named after the task, e.g. PutSpoonOnPlate)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("kind", "doc") and getattr(self, f.name) is not None}
        name = "".join(word.capitalize() for word in self.name.split("_"))
        return type(name, (self.kind,), {**values, "__doc__": self.doc, "__module__": __name__,
                                         "__qualname__": name})


ROWS = (
    OtherTask(PickPlaceTask, "put_spoon_on_plate",
              "Task-irrelevant data: the spoon onto the plate.",
              ("put the spoon on the plate", "place the spoon onto the plate",
               "move the spoon to the plate"),
              "spoon", ("yellow_block", "eggplant"), destination="plate", max_steps=60),
    OtherTask(PickPlaceTask, "put_carrot_on_towel",
              "Task-irrelevant data: the carrot onto the towel.",
              ("put the carrot on the towel", "place the carrot onto the blue towel",
               "move the carrot to the towel"),
              "carrot", ("pumpkin", "yellow_block"), destination="towel", max_steps=60),
    OtherTask(PickPlaceTask, "stack_yellow_on_green",
              "Task-irrelevant data: the yellow block onto the green block (the reverse stack).",
              ("stack the yellow block on the green block",
               "put the yellow block on top of the green block",
               "place the yellow cube onto the green cube"),
              "yellow_block", ("carrot", "spoon"), destination="green_block", max_steps=60),
    OtherTask(PickPlaceTask, "put_eggplant_on_towel",
              "Task-irrelevant data: the eggplant onto the towel.",
              ("put the eggplant on the towel", "place the eggplant onto the towel",
               "move the eggplant to the blue towel"),
              "eggplant", ("spoon", "green_block"), destination="towel", max_steps=80),
    OtherTask(PickPlaceTask, "put_spoon_in_basket",
              "Task-irrelevant data: the spoon into the basket.",
              ("put the spoon in the basket", "drop the spoon into the yellow basket",
               "place the spoon in the basket"),
              "spoon", ("pumpkin", "yellow_block"), destination="basket", max_steps=80,
              z_gap=0.06),
    OtherTask(PickPlaceTask, "put_green_block_on_plate",
              "Task-irrelevant data: the green block onto the plate.",
              ("put the green block on the plate", "place the green cube onto the plate",
               "move the green block to the plate"),
              "green_block", ("carrot", "towel"), destination="plate", max_steps=60),
    OtherTask(LiftBlock, "lift_carrot", "Task-irrelevant data: grasp the carrot and lift it.",
              ("lift the carrot", "pick up the carrot", "raise the carrot off the table"),
              "carrot", ("plate", "green_block")),
    OtherTask(LiftBlock, "lift_yellow_block",
              "Task-irrelevant data: grasp the yellow block and lift it.",
              ("lift the yellow block", "pick up the yellow cube",
               "raise the yellow block off the table"),
              "yellow_block", ("spoon", "eggplant")),
    OtherTask(PushPumpkinAlongX, "push_pumpkin_forward",
              "Task-irrelevant data: push the pumpkin away from the robot, out of the arena.",
              ("push the pumpkin forward", "slide the pumpkin away from the robot",
               "push the pumpkin out of the square at the far side"),
              "pumpkin", ("carrot", "green_block"), direction=1.0,
              arena_centre=(0.28, 0.0)),  # the far edge (0.43 m) stays inside the workspace
    OtherTask(PushPumpkinAlongX, "push_pumpkin_back",
              "Task-irrelevant data: pull the pumpkin towards the robot, out of the arena.",
              ("push the pumpkin back", "pull the pumpkin towards the robot",
               "push the pumpkin out of the square at the near side"),
              "pumpkin", ("carrot", "green_block"), direction=-1.0,
              arena_centre=(0.32, 0.0)),  # the near edge (0.17 m) stays clear of the base
)
"""Every task-irrelevant task added here, in the order they are registered."""

TASK_CLASSES = {row.name: register(row.task_class()) for row in ROWS}
NEW_OTHER_TASKS = tuple(TASK_CLASSES)
OTHER_TASKS = ("push_pumpkin_right", "lift_block", "put_carrot_in_basket", *NEW_OTHER_TASKS)
