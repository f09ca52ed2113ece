"""Tasks in the dm_control style: layout sampling, partial / success rules, instructions.

Each task owns a seeded `np.random.Generator`; `initialize_episode` re-samples the layout
until no two objects overlap. The scene of every task holds its source object ("target"
role), its destination and one or two objects of other tasks ("other" role), so that an
instruction-conditioned policy can go for the wrong object.

Success rules (REFERENCE.md):
- pick-and-place tasks: partial = both fingers pressed on the source at some step (SIMPLER's
  grasp test); success ("entire") = source on the destination now, by one of two rules
  (`PickPlaceTask.success_rule`):
  "simpler" (the default of SIMPLER's four tasks), SIMPLER's own: the xy offset norm of the
  centres within the destination's half-diagonal (norm of its xy half-extents) + 3 mm; the
  source above it with vertical gap <= 2 cm (6 cm for the basket); for carrot and stack only,
  no contact with anything but the destination and the robot (spoon and eggplant skip it).
  "strict" (the rule before, and of the other pick-and-place tasks): the offset, in the
  destination's frame, within its half-extent + 3 mm on each axis, the same vertical gap, and
  the source touching the destination and nothing but it and the robot.
- push tasks follow the paper's real-world protocol: 30 x 30 cm arena, pumpkin at its centre
  +- 1 cm, success when more than 50% of the pumpkin's footprint has left the arena past the
  named edge ("left" = +y, the robot's and the camera's left); partial = the robot touched the
  pumpkin and it moved at least 3 cm.
- lift_block: success when the block is grasped and at least 5 cm above its resting height.

Max steps: SIMPLER's 60 / 60 / 60 / 120 for spoon, carrot, stack and eggplant; push 60
(real-world task, about twice the expert's length); lift 40; carrot-in-basket 80.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

import mujoco
import numpy as np

from tap_core.errors import SimError
from tap_core.sim.layout import TABLE_REGION, sample_layout
from tap_core.sim.objects import ALL_OBJECTS, TASK_OBJECTS
from tap_core.sim.robot import HOME_EE_POS


class Scene(Protocol):
    """What tasks and perturbations read of the environment (tap_core.sim.env.Env): the
    annotation they use, so that they need not import the env that imports them."""

    task: Task
    roles: dict[str, str]
    contacts: dict[str, set[str]]
    robot_touches: set[str]

    def object_pos(self, name: str) -> np.ndarray: ...

    def object_mat(self, name: str) -> np.ndarray: ...

    def set_object_pose(self, name: str, pos, yaw: float = 0.0, quat=None) -> None: ...

    def grasped(self, name: str) -> bool: ...


TASKS: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Class decorator: add a task to TASKS under its `name`."""
    TASKS[cls.name] = cls
    return cls


def other_instructions(instruction: str) -> list[str]:
    """Every registered task's paper phrasing but `instruction`: what an instruction swap
    offers in its place."""
    return [t for t in dict.fromkeys(c.instructions[0] for c in TASKS.values())
            if t != instruction]



class Task:
    """Base task: roles, layout, progress tracking; subclasses set the class variables."""

    name: ClassVar[str]
    instructions: ClassVar[tuple[str, ...]]  # paper phrasing first, then paraphrases
    max_steps: ClassVar[int]
    source: ClassVar[str]  # the object the instruction says to manipulate
    destination: ClassVar[str | None] = None
    others: ClassVar[tuple[str, ...]] = ()  # objects of other tasks in the scene

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.partial = False
        self.start_pos: dict[str, np.ndarray] = {}

    def roles(self) -> dict[str, str]:
        """Object name -> segmentation role ("target" for the source, "other" otherwise)."""
        names = [self.source] + ([self.destination] if self.destination else []) + list(self.others)
        return {n: ("target" if n == self.source else "other") for n in names}

    def decorate(self, spec: mujoco.MjSpec) -> None:
        """Add task-specific static scenery (e.g. arena tape) to the model spec."""

    def regions(self) -> dict[str, tuple[float, float, float, float]]:
        """Placement region per object."""
        return dict.fromkeys(self.roles(), TABLE_REGION)

    def valid_position(self, name: str, x: float, y: float) -> bool:
        """Extra layout constraint of the task on one object's position."""
        return True

    def initialize_episode(self, env: Scene) -> None:
        """Place the task's objects at a fresh collision-free layout."""
        layout = sample_layout(self.rng, self.regions(), valid=self.valid_position)
        for name, (x, y, yaw) in layout.items():
            env.set_object_pose(name, (x, y, ALL_OBJECTS[name].rest_z + 0.001), yaw)

    def reset_progress(self, env: Scene) -> None:
        """Forget the previous episode's progress (called after the layout settles)."""
        self.partial = False
        self.start_pos = {n: env.object_pos(n) for n in self.roles()}

    def update_progress(self, env: Scene) -> None:
        """Accumulate per-step progress (partial success)."""
        self.partial = self.partial or env.grasped(self.source)

    def path_segments(self, env: Scene) -> list[tuple[np.ndarray, np.ndarray]]:
        """Table-plane segments the expert sweeps (distractors are kept clear of them)."""
        src = env.object_pos(self.source)[:2]
        segs = [(np.array(HOME_EE_POS[:2]), src)]
        if self.destination:
            segs.append((src, env.object_pos(self.destination)[:2]))
        return segs

    def success(self, env: Scene) -> bool:
        """Whether the task is accomplished in the current state."""
        raise NotImplementedError

    def diagnostics(self, env: Scene) -> dict[str, Any]:
        """Task-specific diagnostic values."""
        moved = {n: float(np.linalg.norm(env.object_pos(n)[:2] - p[:2]))
                 for n, p in self.start_pos.items()}
        return {"grasped": env.grasped(self.source), "moved": moved}


SUCCESS_RULES = ("simpler", "strict")


def _vertical_ok(offset_z: float, hs_z: float, ht_z: float, z_gap: float) -> bool:
    """Source centre above the destination's, bottom-to-top gap at most `z_gap` (both rules)."""
    return offset_z > 0 and offset_z - ht_z - hs_z <= z_gap


def on_target(env: Scene, source: str, destination: str, z_gap: float) -> bool:
    """The strict on-target rule (module docstring): per-axis box in the destination's frame,
    touching the destination and nothing but it and the robot."""
    hs, ht = TASK_OBJECTS[source].half_extents, TASK_OBJECTS[destination].half_extents
    rot = env.object_mat(destination)
    offset = rot.T @ (env.object_pos(source) - env.object_pos(destination))
    if abs(offset[0]) > ht[0] + 0.003 or abs(offset[1]) > ht[1] + 0.003:
        return False
    if not _vertical_ok(offset[2], hs[2], ht[2], z_gap):
        return False
    touching = env.contacts[source]
    return destination in touching and touching <= {destination, "robot"}


def simpler_on_target(env: Scene, source: str, destination: str, z_gap: float,
                      other_contacts_fail: bool) -> bool:
    """SIMPLER's own on-target rule, as its WidowX bridge tasks evaluate it.

    REFERENCE: simpler-env/ManiSkill2_real2sim, commit ef7a4d4fdf4b69f2c2154db5b15b9ac8dfe10682,
    mani_skill2_real2sim/envs/custom_scenes/put_on_in_scene.py, PutOnInSceneEnv.evaluate():
    xy_flag = norm(offset[:2]) <= norm(tgt_half_bbox[:2]) + 0.003 (world-frame offset of the
    centres; the bbox is the target's extents rotated by its pose at timestep 0, whose xy norm
    a yaw leaves unchanged); z_flag = offset[2] > 0 and offset[2] - tgt_half[2] - src_half[2]
    <= z_flag_required_offset (0.02; PutEggplantInBasketScene passes 0.06); with
    success_require_src_completely_on_target (True by default; False in
    PutSpoonOnTableClothInScene and PutEggplantInBasketScene) any contact of the source with an
    actor other than the target and the robot's links fails it. Touching the target is not
    required. (SIMPLER also ignores contacts of impulse <= 1e-6; ours are geometric contacts.)
    """
    hs, ht = TASK_OBJECTS[source].half_extents, TASK_OBJECTS[destination].half_extents
    offset = env.object_pos(source) - env.object_pos(destination)
    if np.linalg.norm(offset[:2]) > np.linalg.norm(ht[:2]) + 0.003:
        return False
    if not _vertical_ok(offset[2], hs[2], ht[2], z_gap):
        return False
    return not other_contacts_fail or env.contacts[source] <= {destination, "robot"}


class PickPlaceTask(Task):
    """Pick the source up and put it on / in the destination.

    `success_rule` picks the on-target rule ("simpler" or "strict", module docstring): a class
    default per task, overridable per instance (`PutCarrotOnPlate(rng, success_rule="strict")`,
    or `env.task.success_rule = "strict"` on a built env)."""

    z_gap: ClassVar[float] = 0.02
    success_rule: ClassVar[str] = "strict"
    other_contacts_fail: ClassVar[bool] = True  # SIMPLER: success_require_src_completely_on_target

    def __init__(self, rng: np.random.Generator, success_rule: str | None = None) -> None:
        super().__init__(rng)
        if success_rule is not None:
            self.success_rule = success_rule
        self._check_rule()

    def _check_rule(self) -> None:
        if self.success_rule not in SUCCESS_RULES:
            raise SimError(f"task {self.name!r}: success_rule {self.success_rule!r} is not one "
                           f"of {', '.join(SUCCESS_RULES)}")

    def success(self, env: Scene) -> bool:
        self._check_rule()  # an instance attribute may have been set after construction
        if self.success_rule == "simpler":
            return simpler_on_target(env, self.source, self.destination, self.z_gap,
                                     self.other_contacts_fail)
        return on_target(env, self.source, self.destination, self.z_gap)

    def diagnostics(self, env: Scene) -> dict[str, Any]:
        out = super().diagnostics(env)
        gap = env.object_pos(self.source)[:2] - env.object_pos(self.destination)[:2]
        out["source_to_destination"] = float(np.linalg.norm(gap))  # m, in the table plane
        return out


@register
class PutCarrotOnPlate(PickPlaceTask):
    """SIMPLER and real-world task: the carrot onto the plate."""

    name = "put_carrot_on_plate"
    instructions = ("put the carrot on the plate", "place the carrot onto the plate",
                    "move the carrot to the plate", "pick up the carrot and set it on the plate")
    max_steps = 60
    success_rule = "simpler"
    source, destination, others = "carrot", "plate", ("pumpkin", "spoon")


@register
class PutSpoonOnTowel(PickPlaceTask):
    """SIMPLER task: the spoon onto the towel."""

    name = "put_spoon_on_towel"
    instructions = ("put the spoon on the towel", "place the spoon onto the towel",
                    "move the spoon to the towel", "set the spoon down on the blue towel")
    max_steps = 60
    success_rule, other_contacts_fail = "simpler", False  # SIMPLER: the spoon may touch the table
    source, destination, others = "spoon", "towel", ("carrot", "green_block")


@register
class StackGreenOnYellow(PickPlaceTask):
    """SIMPLER task: the green block onto the yellow block."""

    name = "stack_green_on_yellow"
    instructions = ("stack the green block on the yellow block",
                    "put the green block on top of the yellow block",
                    "place the green cube onto the yellow cube",
                    "stack the green cube on the yellow one")
    max_steps = 60
    success_rule = "simpler"
    source, destination, others = "green_block", "yellow_block", ("spoon", "eggplant")


@register
class PutEggplantInBasket(PickPlaceTask):
    """SIMPLER task: the eggplant into the yellow basket."""

    name = "put_eggplant_in_basket"
    instructions = ("put eggplant into yellow basket", "place the eggplant in the yellow basket",
                    "drop the eggplant into the basket", "move the eggplant into the yellow bin")
    max_steps = 120
    z_gap = 0.06
    success_rule, other_contacts_fail = "simpler", False  # as SIMPLER's eggplant-in-basket
    source, destination, others = "eggplant", "basket", ("carrot", "pumpkin")


@register
class PutCarrotInBasket(PickPlaceTask):
    """Task-irrelevant data: the carrot into the basket."""

    name = "put_carrot_in_basket"
    instructions = ("put the carrot in the basket", "place the carrot into the yellow basket",
                    "drop the carrot into the basket")
    max_steps = 80
    z_gap = 0.06
    source, destination, others = "carrot", "basket", ("eggplant", "green_block")


@register
class LiftBlock(Task):
    """Task-irrelevant data: grasp the green block and lift it."""

    name = "lift_block"
    instructions = ("lift the green block", "pick up the green block",
                    "raise the green cube off the table")
    max_steps = 40
    source, others = "green_block", ("yellow_block", "carrot")
    lift_height = 0.05  # m above the resting height

    def success(self, env: Scene) -> bool:
        z = env.object_pos(self.source)[2] - TASK_OBJECTS[self.source].rest_z
        return env.grasped(self.source) and z >= self.lift_height


def out_fraction(centre: float, radius: float, edge: float, direction: float) -> float:
    """Share of a disc's area beyond a line: `direction` +1 means beyond = coordinate > edge."""
    depth = np.clip(radius + direction * (centre - edge), 0.0, 2 * radius)  # height out
    h = float(depth)
    seg = radius**2 * np.arccos((radius - h) / radius) - (radius - h) * np.sqrt(2 * radius * h - h**2)
    return float(seg / (np.pi * radius**2))


class PushPumpkin(Task):
    """Real-world task: push the pumpkin out of the 30 x 30 cm arena past one edge."""

    direction: ClassVar[float] = 1.0  # +1 pushes towards +y (left), -1 towards -y (right)
    max_steps = 60
    source, others = "pumpkin", ("carrot", "green_block")
    arena_centre = (0.30, 0.0)  # m
    arena_half = 0.15  # m
    band = 0.07  # m: other objects keep this far (in x, plus half a footprint) from the push line

    def decorate(self, spec: mujoco.MjSpec) -> None:
        cx, cy = self.arena_centre
        h, w = self.arena_half, 0.004
        strips = [((cx, cy + h), (h + w, w)), ((cx, cy - h), (h + w, w)),
                  ((cx + h, cy), (w, h + w)), ((cx - h, cy), (w, h + w))]
        for i, ((x, y), (sx, sy)) in enumerate(strips):
            spec.worldbody.add_geom(name=f"tape/{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                                    size=[sx, sy, 0.0005], pos=[x, y, 0.0006],
                                    rgba=[0.1, 0.1, 0.1, 1], contype=0, conaffinity=0)

    def regions(self) -> dict[str, tuple[float, float, float, float]]:
        cx, cy = self.arena_centre
        h = self.arena_half - 0.01
        out = {"pumpkin": (cx - 0.01, cx + 0.01, cy - 0.01, cy + 0.01)}
        for name in self.others:
            out[name] = (cx - h, cx + h, cy - h, cy + h)
        return out

    def valid_position(self, name: str, x: float, y: float) -> bool:
        # the pumpkin is placed first, at the centre +- 1 cm: keep the others off its path
        px = self.arena_centre[0]
        return name == "pumpkin" or abs(x - px) > self.band + 0.01 + ALL_OBJECTS[name].footprint / 2

    def path_segments(self, env: Scene) -> list[tuple[np.ndarray, np.ndarray]]:
        p = env.object_pos("pumpkin")[:2]
        goal = p + np.array([0.0, self.direction * (self.arena_half + 0.06)])
        start = p - np.array([0.0, self.direction * 0.08])
        return [(start, goal), (np.array(HOME_EE_POS[:2]), start)]

    @property
    def edge(self) -> float:
        """y of the arena edge the pumpkin must cross."""
        return self.arena_centre[1] + self.direction * self.arena_half

    def pumpkin_out_fraction(self, env: Scene) -> float:
        """Share of the pumpkin's footprint beyond the goal edge."""
        y = env.object_pos("pumpkin")[1]
        return out_fraction(y, TASK_OBJECTS["pumpkin"].half_extents[0], self.edge, self.direction)

    def reset_progress(self, env: Scene) -> None:
        super().reset_progress(env)
        self.touched = False

    def update_progress(self, env: Scene) -> None:
        self.touched = self.touched or "pumpkin" in env.robot_touches
        moved = np.linalg.norm(env.object_pos("pumpkin")[:2] - self.start_pos["pumpkin"][:2])
        self.partial = self.partial or (self.touched and moved >= 0.03)

    def success(self, env: Scene) -> bool:
        return self.pumpkin_out_fraction(env) > 0.5

    def diagnostics(self, env: Scene) -> dict[str, Any]:
        out = super().diagnostics(env)
        out["pumpkin_out_fraction"] = self.pumpkin_out_fraction(env)
        out["pumpkin_touched"] = self.touched
        return out


@register
class PushPumpkinLeft(PushPumpkin):
    """Real-world task: push the pumpkin out of the arena to the left."""

    name = "push_pumpkin_left"
    instructions = ("push the pumpkin to the left", "slide the pumpkin to the left",
                    "move the pumpkin leftwards out of the square",
                    "nudge the pumpkin over to the left side")
    direction = 1.0


@register
class PushPumpkinRight(PushPumpkin):
    """Task-irrelevant data: push the pumpkin out of the arena to the right."""

    name = "push_pumpkin_right"
    instructions = ("push the pumpkin to the right", "slide the pumpkin to the right",
                    "move the pumpkin rightwards out of the square")
    direction = -1.0


# ----------------------------------------------------------------------------- shared scene
SHARED_SCENE_TASKS = ("put_carrot_on_plate", "put_spoon_on_towel")
"""Tasks that share one table in the grounding scenario: every object of each is on it, so the
scene no longer tells which task is asked and only the instruction names the target. (A third
pick-and-place pair makes six objects, which the table's free region fits for 3 layouts in 50.)"""

SHARED_SCENE: dict[str, type[Task]] = {}
"""shared_<task> -> the task on the shared table. Kept out of TASKS: play, the other-task data
and the per-task checks draw from TASKS, and these tasks add no new skill."""


def _on_shared_table(cls: type[Task]) -> type[Task]:
    objects = dict.fromkeys(o for t in SHARED_SCENE_TASKS
                            for o in (TASKS[t].source, TASKS[t].destination))
    others = tuple(o for o in objects if o not in (cls.source, cls.destination))
    return type(f"{cls.__name__}OnSharedTable", (cls,), {
        "name": f"shared_{cls.name}", "others": others, "__module__": __name__,
        "__doc__": f"{cls.name} on the shared table ({', '.join(objects)}): the grounding "
                   "scenario."})


SHARED_SCENE.update({c.name: c for c in map(_on_shared_table,
                                            (TASKS[t] for t in SHARED_SCENE_TASKS))})


def task_class(name: str) -> type[Task]:
    """The Task class of a registered name (TASKS) or a shared-table one (SHARED_SCENE)."""
    cls = TASKS.get(name) or SHARED_SCENE.get(name)
    if cls is None:
        raise SimError(f"unknown task {name!r}; registered tasks: {sorted(TASKS)}, and on "
                       f"the shared table {sorted(SHARED_SCENE)}")
    return cls
