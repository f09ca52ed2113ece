"""The WidowX 250 tabletop environment: model building, reset, step, rendering.

`make_env(task, perturbation, seed)` compiles one MuJoCo model holding the robot, the table,
the task's objects and any distractors, then `reset()` samples a layout from the task's own
seeded generator and `step(action)` runs the delta-EE controller for one control period.

Observation.state layout (13 float32): ee_pos (3, m, world) | ee axis-angle (3, rad, world)
| gripper opening (1, m, between the pad faces) | arm joints (6, rad: waist, shoulder, elbow,
forearm_roll, wrist_angle, wrist_rotate).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from typing import Any, NamedTuple

import mujoco
import numpy as np

from tap_core.constants import CONTROL_HZ, IMAGE_SIZE
from tap_core.errors import ConfigError, SimError
from tap_core.sim import objects as objs
from tap_core.sim.controller import (
    FINGER_JOINTS,
    FINGER_RANGE,
    PAD_INSET,
    ControllerConfig,
    DeltaEEController,
    mat_to_rotvec,
)
from tap_core.sim.jitter import PhysicsStepper, jitter_scale
from tap_core.sim.perturb import Perturbation, Scenario, resolve_perturbation
from tap_core.sim.render import FrameRenderer
from tap_core.sim.robot import HOME_EE_POS, MENAGERIE_HOME, STATE_DIM, TOP_DOWN
from tap_core.sim.tasks import Task, task_class

# Segmentation category ids (DESIGN.md): index = id.
CATEGORIES = ("background", "table", "arm", "gripper", "target", "other", "distractor")
CAT = {name: i for i, name in enumerate(CATEGORIES)}
SETTLE_STEPS = 30
CHUNKS = 5  # servo-target updates per control period (targets ramp over all but the last)
_GRIPPER_BODIES = ("gripper_link", "left_finger_link", "right_finger_link")
# What a trace stores each step: time, qpos, qvel, act, mocap, equality and user data.
PHYSICS_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


@dataclass
class EnvConfig:
    """Settings of one environment instance."""

    image_size: int = IMAGE_SIZE  # square observation images, pixels
    control_hz: float = CONTROL_HZ  # 5 Hz for policies and experts, 25 Hz for random play
    render_seg: bool = True  # also render per-pixel category ids
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        if not (16 <= int(self.image_size) <= 1024):
            raise ConfigError(f"image_size={self.image_size} must be in [16, 1024]")
        self.controller = ControllerConfig(**{**self.controller.__dict__,
                                              "control_hz": self.control_hz})


@dataclass
class Observation:
    """What the policy sees: rgb (H, W, 3) uint8, seg (H, W) uint8 category ids, state (13,)."""

    rgb: np.ndarray | None  # None only after step(..., render=False)
    seg: np.ndarray | None
    state: np.ndarray


@dataclass
class StepInfo:
    """Outcome of one step: partial / success so far, done, and diagnostic values."""

    partial: bool
    success: bool
    done: bool
    diagnostics: dict[str, Any]


def _load_spec() -> mujoco.MjSpec:
    path = resources.files("tap_core.sim") / "assets" / "scene.xml"
    return mujoco.MjSpec.from_file(str(path))


class OwnerCodes(NamedTuple):
    """Integer owner codes of a scene's geoms for vectorised contact scans: objects take
    0..k-1 in `Env.obj_names` order, these follow them."""

    robot: int
    left_pad: int
    right_pad: int
    table: int
    nothing: int


class Env:
    """One task's scene with a delta-EE controlled WidowX 250 (see module docstring)."""

    def __init__(self, task: Task, perturbation: Perturbation, seed: int, cfg: EnvConfig):
        self.task, self.perturbation, self.seed, self.cfg = task, perturbation, seed, cfg
        self.rng = np.random.default_rng([seed, 1])  # perturbation draws (noise, distractors)
        spec = _load_spec()
        self.roles: dict[str, str] = dict(task.roles())
        for name in perturbation.distractor_names(seed):
            self.roles[name] = "distractor"
        for name in self.roles:
            objs.add_object(spec, objs.ALL_OBJECTS[name])
        task.decorate(spec)
        perturbation.edit_spec(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.physics = PhysicsStepper(self.model, jitter_scale(), seed)
        self.n_substeps = max(1, round(1.0 / (cfg.control_hz * self.model.opt.timestep)))
        n_chunks = min(CHUNKS, self.n_substeps)
        self._chunks = [len(c) for c in np.array_split(np.arange(self.n_substeps), n_chunks)]
        self.robot_touches: set[str] = set()
        self.controller = DeltaEEController(self.model, cfg.controller)
        self._index_model()
        self.home_q = self._solve_home()
        m = self.model  # the unperturbed camera and lights, for set_perturbation
        self._base_view = {"cam_pos": m.cam_pos.copy(), "cam_quat": m.cam_quat.copy(),
                           "light_diffuse": m.light_diffuse.copy(),
                           "light_dir": m.light_dir.copy()}
        self._base_headlight = (np.array(m.vis.headlight.diffuse),
                                np.array(m.vis.headlight.ambient))
        self.set_perturbation(perturbation)  # camera, lights and instruction
        self._renderer: FrameRenderer | None = None
        self._previews: dict[tuple[int, int], mujoco.Renderer] = {}
        self.t = 0
        self.max_steps = task.max_steps
        self.contacts: dict[str, set[str]] = {}
        self.finger_contacts: dict[str, tuple[bool, bool]] = {}

    def set_perturbation(self, perturbation: Perturbation, seed: int | None = None) -> None:
        """Switch to another perturbation of the same compiled scene (camera, lighting,
        initial state, image corruption, instruction): `reset(seed)` then gives what
        `make_env(task, perturbation, seed).reset()` would. The tablecloth and the distractor
        set (drawn with `seed`, default the env's) are compiled into the model, so a
        perturbation that changes them is refused."""
        distractors = tuple(n for n, r in self.roles.items() if r == "distractor")
        seed = self.seed if seed is None else int(seed)
        if (perturbation.tablecloth != self.perturbation.tablecloth
                or tuple(perturbation.distractor_names(seed)) != distractors):
            raise SimError("this perturbation changes the tablecloth or distractors, which are "
                           "compiled into the model: build a new env with make_env")
        m = self.model
        for name, value in self._base_view.items():
            getattr(m, name)[:] = value
        m.vis.headlight.diffuse[:], m.vis.headlight.ambient[:] = self._base_headlight
        perturbation.apply_model(m)
        self.perturbation = perturbation
        self.instruction = perturbation.instruction_for(self.task)

    # ----- model bookkeeping -------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.model
        self.arm_qadr = self.controller.qadr
        self.finger_qadr = np.array([m.joint(j).qposadr[0] for j in FINGER_JOINTS])
        self.obj_body = {n: m.body(n).id for n in self.roles}
        self.obj_qadr = {n: m.joint(f"{n}/free").qposadr[0] for n in self.roles}
        self.obj_vadr = {n: m.joint(f"{n}/free").dofadr[0] for n in self.roles}
        # Owner of each geom: object name, "robot", "left_pad", "right_pad", "table" or "".
        robot_bodies = set()
        root = m.body("base_link").id
        for b in range(m.nbody):
            if m.body_rootid[b] == root:
                robot_bodies.add(b)
        body_obj = {bid: n for n, bid in self.obj_body.items()}
        self.geom_owner: list[str] = []
        lut = np.zeros(m.ngeom + 1, dtype=np.uint8)
        gripper = {m.body(b).id for b in _GRIPPER_BODIES}
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            name = m.geom(g).name
            if name in ("left_pad", "right_pad"):
                owner = name
            elif b in robot_bodies:
                owner = "robot"
            elif b in body_obj:
                owner = body_obj[b]
            elif name == "table" or name.startswith("tape"):
                owner = "table"
            else:
                owner = ""
            self.geom_owner.append(owner)
            if b in gripper:
                lut[g + 1] = CAT["gripper"]
            elif b in robot_bodies:
                lut[g + 1] = CAT["arm"]
            elif b in body_obj:
                lut[g + 1] = CAT[self.roles[body_obj[b]]]
            elif owner == "table":
                lut[g + 1] = CAT["table"]
        self.seg_lut = lut
        # Integer owner codes for vectorised contact scans: objects 0..k-1, then robot,
        # left pad, right pad, table, nothing.
        self.obj_names = list(self.roles)
        k = len(self.obj_names)
        self.codes = c = OwnerCodes(*range(k, k + len(OwnerCodes._fields)))
        special = {"robot": c.robot, "left_pad": c.left_pad, "right_pad": c.right_pad,
                   "table": c.table, "": c.nothing}
        index = {n: i for i, n in enumerate(self.obj_names)}
        self.geom_code = np.array([index.get(o, special.get(o, c.nothing))
                                   for o in self.geom_owner], dtype=np.int64)
        self.code_labels = [*self.obj_names, "robot", "robot", "robot", "table", ""]
        self.ee_site = m.site("ee").id
        self.left_body = m.body("left_finger_link").id
        self.right_body = m.body("right_finger_link").id

    def _solve_home(self) -> np.ndarray:
        q = self.controller.solve_ik(np.array(MENAGERIE_HOME), np.array(HOME_EE_POS), TOP_DOWN)
        for _ in range(3):
            q = self.controller.solve_ik(q, np.array(HOME_EE_POS), TOP_DOWN)
        return q

    # ----- named queries ------------------------------------------------------------------
    def object_pos(self, name: str) -> np.ndarray:
        """World position of an object's body origin."""
        return self.data.xpos[self.obj_body[name]].copy()

    def object_mat(self, name: str) -> np.ndarray:
        """World rotation matrix of an object."""
        return self.data.xmat[self.obj_body[name]].reshape(3, 3).copy()

    def object_yaw(self, name: str) -> float:
        """Heading (rad) of an object's body x axis in the table plane."""
        r = self.object_mat(name)
        return float(np.arctan2(r[1, 0], r[0, 0]))

    def ee_pos(self) -> np.ndarray:
        """World position of the EE site (between the finger pads, 1 cm above their tips)."""
        return self.data.site_xpos[self.ee_site].copy()

    def ee_mat(self) -> np.ndarray:
        """World rotation matrix of the EE site (x along the fingers, y the closing axis)."""
        return self.data.site_xmat[self.ee_site].reshape(3, 3).copy()

    def ee_yaw(self) -> float:
        """Heading (rad) of the gripper's closing axis minus 90 deg (0 = fingers close along y)."""
        r = self.ee_mat()
        return float(np.arctan2(-r[0, 1], r[1, 1]))

    def gripper_opening(self) -> float:
        """Distance between the finger pads' inner faces, metres."""
        q = self.data.qpos[self.finger_qadr]
        return float(q.sum() - 2 * PAD_INSET)

    def joints(self) -> np.ndarray:
        """The six arm joint angles."""
        return self.data.qpos[self.arm_qadr].copy()

    def set_object_pose(self, name: str, pos, yaw: float = 0.0, quat=None) -> None:
        """Place an object (zero velocity); call `forward()` after a batch of edits."""
        a, v = self.obj_qadr[name], self.obj_vadr[name]
        self.data.qpos[a:a + 3] = pos
        self.data.qpos[a + 3:a + 7] = objs.yaw_quat(yaw) if quat is None else quat
        self.data.qvel[v:v + 6] = 0.0

    def forward(self) -> None:
        """Recompute derived quantities (positions, contacts) after state edits."""
        mujoco.mj_forward(self.model, self.data)
        self._update_contacts()

    # ----- contacts -------------------------------------------------------------------------
    def _contact_codes(self) -> np.ndarray:
        """(ncon, 2) owner codes of the current contacts' geoms (see _index_model)."""
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=np.int64)
        return self.geom_code[self.data.contact.geom[:n]]

    def _robot_touches(self) -> set[str]:
        """Objects the robot touches now (cheap: used between substep chunks)."""
        codes = self._contact_codes()
        k, c = len(self.obj_names), self.codes
        robot = (codes >= c.robot) & (codes <= c.right_pad)
        hit = codes[robot[:, ::-1] & (codes < k)]
        return {self.obj_names[i] for i in hit.tolist()}

    def _update_contacts(self) -> None:
        """Refresh `contacts` (what touches each object) and `finger_contacts` (SIMPLER's
        grasp test: a pad touches the object with the normal within 60 deg of its closing
        direction)."""
        names, labels, k, c = self.obj_names, self.code_labels, len(self.obj_names), self.codes
        contacts: dict[str, set[str]] = {n: set() for n in names}
        left = dict.fromkeys(names, False)
        right = dict.fromkeys(names, False)
        codes = self._contact_codes()
        for a, b in set(map(tuple, codes.tolist())):
            if a < k and labels[b]:
                contacts[names[a]].add(labels[b])
            if b < k and labels[a]:
                contacts[names[b]].add(labels[a])
        pad_rows = np.nonzero(((codes == c.left_pad) | (codes == c.right_pad)).any(1)
                              & (codes < k).any(1))[0]
        if len(pad_rows):
            ee_y = self.data.site_xmat[self.ee_site].reshape(3, 3)[:, 1]
            frames = self.data.contact.frame
            for i in pad_rows:
                a, b = codes[i]
                # the normal points from geom1 to geom2; make it point from the pad to the object
                normal = frames[i, :3] * (1.0 if a >= k else -1.0)
                obj, pad = (names[b], a) if a >= k else (names[a], b)
                closing = -ee_y if pad == c.left_pad else ee_y
                if float(normal @ closing) >= 0.5:
                    (left if pad == c.left_pad else right)[obj] = True
        self.contacts = contacts
        self.finger_contacts = {n: (left[n], right[n]) for n in names}

    def grasped(self, name: str) -> bool:
        """Both finger pads press on `name` (SIMPLER's grasp rule)."""
        left, right = self.finger_contacts[name]
        return left and right

    # ----- episode --------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        """Start a new episode: home pose (+ perturbation offset), a fresh object layout.

        Successive resets draw new layouts from the task's generator. `reset(seed=s)` first
        re-seeds both generators, so it reproduces `make_env(task, perturbation, s).reset()`
        (the distractor set and scenario variant stay those chosen at make_env)."""
        if seed is not None:
            self.seed = int(seed)
            self.task.rng = np.random.default_rng([self.seed, 0])
            self.rng = np.random.default_rng([self.seed, 1])
            self.physics.reseed(self.seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = self.home_q + self.perturbation.home_offset_sample(self.rng)
        q = np.clip(q, self.controller.qlow, self.controller.qhigh)
        d.qpos[self.arm_qadr] = q
        d.qpos[self.finger_qadr] = FINGER_RANGE[1]
        d.ctrl[:6] = q
        d.ctrl[6:8] = FINGER_RANGE[1]
        mujoco.mj_forward(m, d)
        self.task.initialize_episode(self)
        mujoco.mj_kinematics(m, d)  # distractor placement reads the new object poses
        self.perturbation.place_distractors(self, self.rng)
        mujoco.mj_forward(m, d)
        self.physics.step(d, SETTLE_STEPS)
        self.controller.reset(self.joints())
        self.t = 0
        self._update_contacts()
        self.task.reset_progress(self)
        return self._observe()

    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation, StepInfo]:
        """Apply one 7-D delta-EE action for one control period.

        With render=False the observation carries no rgb / seg (None): random play at
        25 Hz keeps only every 5th frame, so the others need not be drawn."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise SimError(f"action must be 7 finite numbers, got {np.asarray(action)!r}")
        q_prev = self.controller.q_target.copy()
        q_arm, finger = self.controller.command(a)
        d = self.data
        d.ctrl[6:8] = finger
        # Ramp the servo targets over the first chunks (smooth, teleop-like motion) and note
        # every object the robot touches on the way (pushes can be brief).
        self.robot_touches = set()
        for k, n in enumerate(self._chunks, start=1):
            d.ctrl[:6] = q_prev + (q_arm - q_prev) * min(1.0, k / max(1, len(self._chunks) - 1))
            self.physics.step(d, n)
            if k < len(self._chunks):
                self.robot_touches |= self._robot_touches()
        self.t += 1
        self._update_contacts()
        self.robot_touches |= {o for o, c in self.contacts.items() if "robot" in c}
        self.task.update_progress(self)
        obs = self._observe() if render else Observation(rgb=None, seg=None, state=self.state())
        info = StepInfo(partial=self.task.partial, success=self.task.success(self),
                        done=self.t >= self.max_steps, diagnostics=self.diagnostics())
        return obs, info

    def diagnostics(self) -> dict[str, Any]:
        """Named values for traces and failure analysis (DESIGN.md StepInfo contract)."""
        return {
            "ee_pos": self.ee_pos(),
            "gripper_opening": self.gripper_opening(),
            "object_pos": {n: self.object_pos(n) for n in self.roles},
            "finger_contacts": dict(self.finger_contacts),
            "roles": dict(self.roles),
            "step": self.t,
            **self.task.diagnostics(self),
        }

    def state(self) -> np.ndarray:
        """Proprioceptive state vector (layout in the module docstring)."""
        out = np.empty(STATE_DIM, dtype=np.float32)
        out[0:3] = self.ee_pos()
        out[3:6] = mat_to_rotvec(self.ee_mat())
        out[6] = self.gripper_opening()
        out[7:13] = self.joints()
        return out

    # ----- physics state (traces and replays) ------------------------------------------------
    def physics_state(self) -> np.ndarray:
        """The full physics state now (`mj_getState` with mjSTATE_FULLPHYSICS), float64."""
        out = np.empty(mujoco.mj_stateSize(self.model, PHYSICS_STATE))
        mujoco.mj_getState(self.model, self.data, out, PHYSICS_STATE)
        return out

    def scene_signature(self) -> dict[str, Any]:
        """What a stored physics state must fit: the model's sizes and its bodies' names."""
        m = self.model
        return {"nq": int(m.nq), "nv": int(m.nv), "na": int(m.na), "nbody": int(m.nbody),
                "state_size": int(mujoco.mj_stateSize(m, PHYSICS_STATE)),
                "bodies": [m.body(i).name for i in range(m.nbody)]}

    def restore(self, state: np.ndarray, render: bool = True) -> Observation:
        """Set a stored physics state (no physics step) and observe it as `step` would: the
        sensor-noise draws continue the env's generator, so restoring states 1..T in order
        after `reset(seed)` gives the observations of the recorded episode."""
        state = np.asarray(state, dtype=np.float64)
        size = mujoco.mj_stateSize(self.model, PHYSICS_STATE)
        if state.shape != (size,):
            raise SimError(f"a physics state of this scene has {size} numbers, got shape "
                           f"{state.shape}")
        mujoco.mj_setState(self.model, self.data, state, PHYSICS_STATE)
        self.forward()
        return self._observe() if render else Observation(rgb=None, seg=None, state=self.state())

    # ----- rendering ------------------------------------------------------------------------
    def _make_renderer(self, h: int, w: int) -> mujoco.Renderer:
        # The GL context's offscreen buffer is sized from the model when it is created.
        self.model.vis.global_.offwidth, self.model.vis.global_.offheight = w, h
        r = mujoco.Renderer(self.model, height=h, width=w)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.scene.flags[flag] = False
        return r

    def _observe(self) -> Observation:
        if self._renderer is None:
            self._renderer = FrameRenderer(self.model, self.cfg.image_size, "third_person",
                                           self.cfg.render_seg)
        rgb, seg = self._renderer.render(self.data, self.seg_lut)
        rgb = self.perturbation.corrupt_image(rgb, self.rng)
        return Observation(rgb=rgb, seg=seg, state=self.state())

    def render(self, width: int = 512, height: int = 512) -> np.ndarray:
        """A larger RGB preview from the current camera (no sensor noise)."""
        key = (int(height), int(width))
        if key not in self._previews:
            self._previews[key] = self._make_renderer(*key)
        r = self._previews[key]
        r.update_scene(self.data, camera="third_person")
        return r.render().copy()

    def close(self) -> None:
        """Free the renderers' GL contexts."""
        for r in [self._renderer, *self._previews.values()]:
            if r is not None:
                r.close()
        self._renderer, self._previews = None, {}


def make_env(task: str, perturbation: Perturbation | Scenario | str | None = None, seed: int = 0,
             *, image_size: int = IMAGE_SIZE, control_hz: float = CONTROL_HZ, render_seg: bool = True) -> Env:
    """Build the environment of a registered task (TASKS, or SHARED_SCENE's shared-table
    tasks) under a perturbation.

    `perturbation` may be a Perturbation, a Scenario / scenario name (its variant is picked
    from `seed`: variant(seed)), or None for the standard scenario."""
    cls = task_class(task)
    pert = resolve_perturbation(perturbation, seed)
    cfg = EnvConfig(image_size=image_size, control_hz=control_hz, render_seg=render_seg)
    return Env(cls(np.random.default_rng([seed, 0])), pert, seed, cfg)
