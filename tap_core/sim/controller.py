"""Delta end-effector controller: damped-least-squares IK on the EE site Jacobian.

Action layout (7,): dx, dy, dz in metres (world frame); a 3-D axis-angle rotation delta in
radians (world frame, applied to the commanded EE orientation); gripper command in [0, 1]
(absolute, Bridge convention: 1 = fully open, 0 = closed; the finger servo target is
linear in it, reaching the closed stop at about 0.25; lower commands squeeze harder). Translations are clipped per axis
to `max_translation`, rotations to `max_rotation` (norm), the commanded position to the
workspace bounds B, and IK solutions to the joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tap_core.constants import CONTROL_HZ
from tap_core.errors import ConfigError

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
FINGER_JOINTS = ("left_finger", "right_finger")
FINGER_RANGE = (0.015, 0.037)  # m, per finger joint (closed stop, open)
# Servo target for command 0: 7 mm past the closed stop, so the fingers squeeze even thin
# objects (about 2-6 N per finger at kp 300) instead of resting at a zero-force set point.
FINGER_SQUEEZE = 0.008
PAD_INSET = 0.013  # m from a finger joint's position to its pad's inner face
REANCHOR_POS = 0.01  # m of IK position error beyond which the command re-anchors
REANCHOR_ROT = 0.15  # rad, the same for orientation
# TAP's real-robot workspace bounds (REFERENCE.md), with the floor raised so pads clear the table.
WORKSPACE_LOW = (0.10, -0.22, 0.008)
WORKSPACE_HIGH = (0.45, 0.25, 0.30)


@dataclass
class ControllerConfig:
    """Settings of the delta-EE controller and its IK."""

    control_hz: float = CONTROL_HZ  # control rate; physics substeps = 1 / (control_hz * timestep)
    max_translation: float = 0.05  # m per step, per axis
    max_rotation: float = 0.35  # rad per step (axis-angle norm)
    ik_damping: float = 1e-3  # DLS damping lambda^2
    ik_rot_weight: float = 0.3  # weight of the orientation error against position (m ~ rad)
    ik_max_step: float = 0.2  # rad, cap on one IK iteration's joint update
    ik_iters: int = 25  # IK iterations per control step at most
    ik_tol: float = 2e-4  # stop when the weighted error norm is below this
    workspace_low: tuple[float, float, float] = WORKSPACE_LOW  # bounds B, metres
    workspace_high: tuple[float, float, float] = WORKSPACE_HIGH

    def __post_init__(self) -> None:
        if not (0.5 <= self.control_hz <= 100.0):
            raise ConfigError(f"control_hz={self.control_hz} must be in [0.5, 100]")
        for name in ("max_translation", "max_rotation", "ik_damping", "ik_max_step", "ik_tol"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"{name}={value} must be a positive finite number")
        if self.ik_iters < 1:
            raise ConfigError(f"ik_iters={self.ik_iters} must be >= 1")
        if np.any(np.asarray(self.workspace_low) >= np.asarray(self.workspace_high)):
            raise ConfigError(
                f"workspace_low {self.workspace_low} must be below workspace_high "
                f"{self.workspace_high} on every axis")


def rotvec_to_mat(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def mat_to_rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (robust near 0 and pi)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(r, dtype=np.float64).ravel())
    if quat[0] < 0:
        quat = -quat
    s = np.linalg.norm(quat[1:])
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, quat[0])
    return quat[1:] / s * angle


class DeltaEEController:
    """Turns 7-D delta-EE actions into joint-position targets for the arm's servos."""

    def __init__(self, model: mujoco.MjModel, cfg: ControllerConfig) -> None:
        self.model, self.cfg = model, cfg
        self._ik_data = mujoco.MjData(model)
        self.site = model.site("ee").id
        self.qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dadr = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.qlow = np.array([model.joint(j).range[0] for j in ARM_JOINTS])
        self.qhigh = np.array([model.joint(j).range[1] for j in ARM_JOINTS])
        self.low = np.asarray(cfg.workspace_low, dtype=np.float64)
        self.high = np.asarray(cfg.workspace_high, dtype=np.float64)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.target_pos = np.zeros(3)
        self.target_rot = np.eye(3)
        self.q_target = np.zeros(len(ARM_JOINTS))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EE site position and rotation matrix for arm joints `q`."""
        d = self._ik_data
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()

    def reset(self, q: np.ndarray) -> None:
        """Anchor the commanded pose at the pose of joints `q`."""
        self.q_target = np.asarray(q, dtype=np.float64).copy()
        self.target_pos, self.target_rot = self.fk(self.q_target)

    def solve_ik(self, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint angles (within limits) whose EE pose is closest to (pos, rot), from q0."""
        m, d, cfg = self.model, self._ik_data, self.cfg
        q = q0.copy()
        w = cfg.ik_rot_weight
        for _ in range(cfg.ik_iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            err_p = pos - d.site_xpos[self.site]
            err_r = mat_to_rotvec(rot @ d.site_xmat[self.site].reshape(3, 3).T)
            err = np.concatenate([err_p, w * err_r])
            if np.linalg.norm(err) < cfg.ik_tol:
                break
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, self.dadr], w * self._jacr[:, self.dadr]])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + cfg.ik_damping * np.eye(6), err)
            peak = np.abs(dq).max()
            if peak > cfg.ik_max_step:
                dq *= cfg.ik_max_step / peak
            q = np.clip(q + dq, self.qlow, self.qhigh)
        return q

    def command(self, action: np.ndarray) -> tuple[np.ndarray, float]:
        """Apply one action to the commanded pose; return (arm joint targets, finger target)."""
        cfg = self.cfg
        dpos = np.clip(action[:3], -cfg.max_translation, cfg.max_translation)
        drot = action[3:6]
        norm = np.linalg.norm(drot)
        if norm > cfg.max_rotation:
            drot = drot * (cfg.max_rotation / norm)
        self.target_pos = np.clip(self.target_pos + dpos, self.low, self.high)
        self.target_rot = rotvec_to_mat(drot) @ self.target_rot
        self.q_target = self.solve_ik(self.q_target, self.target_pos, self.target_rot)
        # An unreachable command (joint limits) must not wind up: re-anchor at what IK reached.
        pos, rot = self.fk(self.q_target)
        if np.linalg.norm(pos - self.target_pos) > REANCHOR_POS:
            self.target_pos = pos
        if np.linalg.norm(mat_to_rotvec(rot @ self.target_rot.T)) > REANCHOR_ROT:
            self.target_rot = rot
        grip = float(np.clip(action[6], 0.0, 1.0))
        finger = FINGER_SQUEEZE + grip * (FINGER_RANGE[1] - FINGER_SQUEEZE)
        return self.q_target, finger
