"""The per-step rollout trace saved beside each evaluation video: what the simulator knew
(end-effector, gripper, object positions, finger contacts) so that failure suggestions and the
labelling page's plots need no re-simulation, and the physics state of every step
(`Env.physics_state`), so that a replay restores and renders them instead of simulating again.
Stored as `<name>.npz` (arrays, loaded with allow_pickle=False) plus `<name>.json` (names,
roles, task, instruction, the scene the states fit)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tap_core.errors import DataError

ROLES = ("target", "other", "distractor")
TRACE_VERSION = 3  # 2: the actions themselves; 3: the physics state of every step
STATE_DTYPE = np.float32  # physics states on disk: sub-micrometre, half the bytes of float64


@dataclass
class Trace:
    """One rollout: T actions, T+1 observations (index 0 is the state after reset)."""

    t: np.ndarray  # (T+1,) seconds since reset
    ee_pos: np.ndarray  # (T+1, 3) end-effector position, m
    gripper_opening: np.ndarray  # (T+1,) finger gap, m
    gripper_cmd: np.ndarray  # (T,) commanded gripper action (7th action component)
    object_pos: dict[str, np.ndarray]  # name -> (T+1, 3) m
    finger_contacts: dict[str, np.ndarray]  # name -> (T+1, 2) bool (left, right finger)
    roles: dict[str, str]  # name -> target | other | distractor
    task: str = ""
    instruction: str = ""
    meta: dict[str, Any] = field(default_factory=dict)  # free JSON-able extras
    actions: np.ndarray | None = None  # (T, 7) the actions the env got (None in version-1 traces)
    states: np.ndarray | None = None  # (T+1, S) physics states (None before version 3)
    scene: dict[str, Any] | None = None  # Env.scene_signature() the states fit

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64)
        n = self.t.shape[0] if self.t.ndim == 1 else -1
        if n < 1:
            raise DataError(f"trace t must be a non-empty 1-D array, got shape {self.t.shape}")
        self.ee_pos = _check(self.ee_pos, (n, 3), "ee_pos", np.float64)
        self.gripper_opening = _check(self.gripper_opening, (n,), "gripper_opening", np.float64)
        self.gripper_cmd = _check(self.gripper_cmd, (n - 1,), "gripper_cmd", np.float64)
        if self.actions is not None:
            self.actions = _check(self.actions, (n - 1, 7), "actions", np.float64)
        if self.states is not None:
            self.states = np.asarray(self.states, dtype=STATE_DTYPE)
            if self.states.ndim != 2 or self.states.shape[0] != n:
                raise DataError(f"trace states have shape {self.states.shape}, expected "
                                f"({n}, state size)")
            if not isinstance(self.scene, dict) or self.scene.get("state_size") != \
                    self.states.shape[1]:
                raise DataError("trace states come without the scene signature they fit "
                                "(scene.state_size must equal their width)")
        self.object_pos = {
            k: _check(v, (n, 3), f"object_pos[{k!r}]", np.float64)
            for k, v in self.object_pos.items()
        }
        self.finger_contacts = {
            k: _check(v, (n, 2), f"finger_contacts[{k!r}]", np.bool_)
            for k, v in self.finger_contacts.items()
        }
        for name, role in self.roles.items():
            if role not in ROLES:
                raise DataError(f"role {role!r} of {name!r} is not one of {', '.join(ROLES)}")
        missing = set(self.object_pos) - set(self.roles)
        if missing:
            raise DataError(f"objects without a role: {sorted(missing)}; give each a role")

    @property
    def num_steps(self) -> int:
        """T, the number of actions."""
        return int(self.t.shape[0] - 1)

    def objects(self, role: str) -> list[str]:
        """Names of the objects with the given role, in insertion order."""
        return [name for name, r in self.roles.items() if r == role and name in self.object_pos]


def _check(value: Any, shape: tuple[int, ...], name: str, dtype: type) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.shape != shape:
        raise DataError(f"trace {name} has shape {arr.shape}, expected {shape}")
    return arr


def save_trace(trace: Trace, path: str | os.PathLike) -> Path:
    """Write `path` (.npz) and its .json sidecar; returns the .npz path."""
    path = Path(path).with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(trace.object_pos)
    arrays = {
        "t": trace.t,
        "ee_pos": trace.ee_pos,
        "gripper_opening": trace.gripper_opening,
        "gripper_cmd": trace.gripper_cmd,
    }
    if trace.actions is not None:
        arrays["actions"] = trace.actions
    if trace.states is not None:
        arrays["states"] = trace.states
    for i, name in enumerate(names):
        arrays[f"object_pos_{i}"] = trace.object_pos[name]
    contact_names = list(trace.finger_contacts)
    for i, name in enumerate(contact_names):
        arrays[f"finger_contacts_{i}"] = trace.finger_contacts[name]
    side = {
        "version": TRACE_VERSION,
        "objects": names,
        "contact_objects": contact_names,
        "roles": trace.roles,
        "task": trace.task,
        "instruction": trace.instruction,
        "meta": trace.meta,
        "scene": trace.scene,
    }
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
    path.with_suffix(".json").write_text(json.dumps(side, indent=1))
    return path


def load_trace(path: str | os.PathLike) -> Trace:
    """Read a trace written by `save_trace` (never unpickles). Its .npz and .json lie in the
    folder of the path named: a neighbour that is a link elsewhere is refused, so a path that
    was confined to a workspace reads only from it."""
    folder = Path(path).resolve().parent
    path = Path(path).with_suffix(".npz")
    side_path = path.with_suffix(".json")
    if not path.is_file() or not side_path.is_file():
        raise DataError(f"trace {path} or its sidecar {side_path.name} is missing")
    if any(p.resolve().parent != folder for p in (path, side_path)):
        raise DataError(f"trace {path.name}: its .npz or .json links outside its folder")
    try:
        side = json.loads(side_path.read_text())
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError, RecursionError) as err:
        raise DataError(f"trace {path} is unreadable: {err}") from err
    if not isinstance(side, dict) or not isinstance(side.get("version", 0), int):
        raise DataError(f"trace sidecar {side_path} is not a trace's JSON object")
    if side.get("version", 0) > TRACE_VERSION:
        raise DataError(
            f"trace {path} has version {side['version']}; this workbench reads up to "
            f"{TRACE_VERSION}"
        )
    try:
        return _trace(side, arrays)
    except (KeyError, TypeError, AttributeError) as err:
        raise DataError(f"trace {path} lacks or mistypes a field: {err!r}") from err


def _trace(side: dict[str, Any], arrays: dict[str, np.ndarray]) -> Trace:
    return Trace(
        t=arrays["t"],
        ee_pos=arrays["ee_pos"],
        gripper_opening=arrays["gripper_opening"],
        gripper_cmd=arrays["gripper_cmd"],
        object_pos={n: arrays[f"object_pos_{i}"] for i, n in enumerate(side["objects"])},
        finger_contacts={
            n: arrays[f"finger_contacts_{i}"] for i, n in enumerate(side["contact_objects"])
        },
        roles=side["roles"],
        task=side.get("task", ""),
        instruction=side.get("instruction", ""),
        meta=side.get("meta", {}),
        actions=arrays.get("actions"),
        states=arrays.get("states"),
        scene=side.get("scene"),
    )


class TraceRecorder:
    """Builds a Trace from the simulator's `StepInfo.diagnostics` along a rollout.

    Call `start(diagnostics)` with the state after reset, then `step(action, diagnostics)` after
    each `Env.step`, and `finish()` for the Trace."""

    def __init__(self, task: str, instruction: str, control_hz: float) -> None:
        self.task, self.instruction, self.dt = task, instruction, 1.0 / float(control_hz)
        self._diags: list[dict[str, Any]] = []
        self._actions: list[np.ndarray] = []
        self._states: list[np.ndarray] = []
        self._scene: dict[str, Any] | None = None

    def start(self, diagnostics: dict[str, Any], state: np.ndarray | None = None,
              scene: dict[str, Any] | None = None) -> None:
        """Record the state after reset (observation 0), with its physics state and the
        scene signature it fits (`Env.physics_state()`, `Env.scene_signature()`) if given."""
        if self._diags:
            raise DataError("TraceRecorder.start called twice; use a new recorder per episode")
        self._diags.append(diagnostics)
        if state is not None:
            self._states.append(np.asarray(state))
            self._scene = scene

    def step(self, action: Any, diagnostics: dict[str, Any],
             state: np.ndarray | None = None) -> None:
        """Record one action and the state it led to."""
        if not self._diags:
            raise DataError("TraceRecorder.step before start(); pass the state after reset first")
        if (state is None) != (not self._states):
            raise DataError("give the physics state at every step or at none")
        self._actions.append(np.asarray(action, dtype=np.float64).reshape(7))
        self._diags.append(diagnostics)
        if state is not None:
            self._states.append(np.asarray(state))

    def finish(self, **meta: Any) -> Trace:
        """The Trace of everything recorded so far."""
        d = self._diags
        if not d:
            raise DataError("TraceRecorder.finish with nothing recorded")
        names = list(d[0]["object_pos"])
        contacts = list(d[0].get("finger_contacts", {}))
        return Trace(
            t=np.arange(len(d)) * self.dt,
            ee_pos=[x["ee_pos"] for x in d],
            gripper_opening=[x["gripper_opening"] for x in d],
            gripper_cmd=[a[6] for a in self._actions],
            object_pos={n: [x["object_pos"][n] for x in d] for n in names},
            finger_contacts={n: [list(x["finger_contacts"][n]) for x in d] for n in contacts},
            roles=dict(d[0]["roles"]),
            task=self.task,
            instruction=self.instruction,
            meta=meta,
            actions=np.array(self._actions).reshape(-1, 7),
            states=np.stack(self._states) if self._states else None,
            scene=self._scene,
        )
