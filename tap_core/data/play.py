"""Random play (the paper's Algorithm 1), step by step.

Task-agnostic play data for Stage 1 (inverse dynamics) is generated without any
task in mind, the way the paper's robot played on its own for 30 hours:

1. `simulate_teleop_coverage`: raw poses P_raw from simulated teleoperation
   sweeps over the workspace (stand-in for the authors' logged teleop poses).
2. `filter_to_bounds`: keep the poses inside the safety bounds B.
3. `voxel_downsample`: at most one pose per voxel of size v_size: the safe-pose
   library (`build_pose_library` does 1-3); `filter_reachable` then drops the
   poses the arm cannot take (a logged teleop pose is always one the arm reached).
4. `sample_waypoints` (SampleWaypoints): consecutive waypoints at least d_min apart.
5. `contact_heuristic` (ContactHeuristic): a run of more than c_max waypoints
   above z_thresh is broken by pushing the next one down to the table, so play
   touches objects instead of waving in the air.
   Our additions, not in the paper (docs/results.md says what they change in contact):
   `aim_at_objects` sends a share p_object of the low waypoints onto a
   graspable object (`table_objects`), `insert_approach` comes down on it from
   z_hover, and `assign_gripper` closes the gripper at low waypoints (p_close).
6. `cosine_interpolate`: smooth paths between waypoints at 25 Hz.
7. `add_boundary_aware_noise`: Gaussian noise of scale sigma, shrunk near the
   walls of B and clipped to B, so a noisy target never leaves B.
8. `play_episode`: execute and record at 25 Hz (`commanded_action`: each delta is
   taken from the controller's commanded pose), downsample to 5 Hz.
9. `plan_object_resets`: every N episodes (a human reset; the paper's came every 30
   minutes, ours every 5 robot-minutes so that short runs spread over scenes and workers)
   the objects are shuffled, one distractor is added, or one is removed. Each session is
   rendered under visuals drawn from the TRAIN pool (tablecloth, light, camera jitter:
   `tap_core.sim.visuals`), recorded in every episode's meta.

A pose here is (x, y, z, yaw) of the end effector in the robot base frame (m, rad):
the gripper points down, as in the authors' WidowX teleoperation. A waypoint adds
a gripper command: (x, y, z, yaw, g).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from tap_core.data.episode import Episode, episode_exists, write_episode
from tap_core.data.record import record_episode
from tap_core.data.resample import downsample
from tap_core.errors import ConfigError
from tap_core.seeding import derive_seed
from tap_core.sim import TASKS, Perturbation, make_env
from tap_core.sim.controller import mat_to_rotvec
from tap_core.sim.objects import ALL_OBJECTS
from tap_core.sim.robot import TOP_DOWN
from tap_core.sim.visuals import POOLS as VISUAL_POOLS
from tap_core.sim.visuals import Visuals, sample_visuals

# The authors' real-robot workspace bounds B (m, robot base frame): xyz [0.10, -0.20, -0.01]
# to [0.45, 0.25, 0.30]. The floor is raised to the sim controller's 0.008 m (finger pads
# clear the table), so the controller never clips a play target.
B_LOW = (0.10, -0.20, 0.008)


B_HIGH = (0.45, 0.25, 0.30)


WAYPOINT_BATCH = 8  # waypoints sampled at a time while planning an episode


@dataclass
class PlayConfig:
    """Parameters of Algorithm 1 (paper names) and of the play executor."""

    # --- Algorithm 1 ---
    bounds_low: tuple[float, float, float] = B_LOW  # B, lower corner (m)
    bounds_high: tuple[float, float, float] = B_HIGH  # B, upper corner (m)
    v_size: float = 0.05  # voxel size of the safe-pose library (m; paper: 5 cm)
    d_min: float = 0.08  # minimum distance between consecutive waypoints (m)
    z_thresh: float = 0.08  # waypoints above this height count as "high" (m)
    c_max: int = 1  # most consecutive high waypoints before one is pushed down
    z_contact: float = 0.010  # height a pushed-down waypoint goes to (m, object level)
    sigma: float = 0.002  # std of the Gaussian noise on each 25 Hz target (m)
    reset_every: int = 25  # N: episodes between object resets (25 x 12 s = 5 robot-minutes)
    visuals: str = "train"  # visual pool each session draws from (train | standard | held_out)
    # --- simulated teleoperation coverage (P_raw) ---
    teleop_poses: int = 20000  # number of raw poses in P_raw
    teleop_margin: float = 0.05  # how far sweeps overshoot B (m); filtered out in step 2
    teleop_speed: float = 0.15  # mean operator speed during sweeps (m/s)
    yaw_range: float = 1.2  # |yaw| of library poses at most this (rad)
    # --- execution ---
    control_hz: float = 25.0  # rate at which play is executed and recorded
    downsample_factor: int = 5  # 25 Hz -> 5 Hz for the stored episode
    episode_seconds: float = 12.0  # robot time per stored episode (s)
    max_speed: float = 0.12  # peak EE speed along an interpolated segment (m/s)
    max_yaw_speed: float = 1.0  # peak yaw speed (rad/s)
    dwell_steps: int = 20  # 25 Hz steps the pose is held while the gripper switches
    p_close: float = 0.8  # chance the gripper closes on arriving at a low waypoint
    p_object: float = 0.8  # share of low waypoints aimed at an object (0 = the paper's rule)
    object_jitter: float = 0.006  # std of the xy offset of an object-aimed waypoint (m)
    z_hover: float = 0.07  # aimed waypoints are approached from this height, straight down (m)
    gripper_open: float = 1.0  # gripper command that opens (env units)
    gripper_closed: float = 0.0  # gripper command that closes (env units: 1 open, 0 closed)
    moved_thresh: float = 0.02  # an object counts as moved past this displacement (m)
    tasks: tuple[str, ...] = field(default_factory=tuple)  # scenes to play in (empty: all tasks)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.bounds_low, float), np.asarray(self.bounds_high, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ConfigError(
                f"bounds B must be two 3-vectors with high > low, got {self.bounds_low} "
                f"and {self.bounds_high}"
            )
        positive = ("v_size", "d_min", "sigma", "teleop_speed", "control_hz", "episode_seconds",
                    "max_speed", "max_yaw_speed", "moved_thresh")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"PlayConfig.{name} must be a positive number, got {value}")
        for name in ("c_max", "reset_every", "teleop_poses", "downsample_factor"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"PlayConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.visuals not in VISUAL_POOLS:
            raise ConfigError(f"PlayConfig.visuals={self.visuals!r} must be one of {VISUAL_POOLS}")
        for name in ("p_close", "p_object"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"PlayConfig.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not lo[2] <= self.z_contact < self.z_thresh <= hi[2]:
            raise ConfigError(
                f"need B_low_z <= z_contact < z_thresh <= B_high_z, got z_contact="
                f"{self.z_contact}, z_thresh={self.z_thresh}, B z=[{lo[2]}, {hi[2]}]"
            )
        if self.d_min >= float(np.linalg.norm(hi - lo)):
            raise ConfigError(f"d_min={self.d_min} m is larger than the diagonal of B")
        steps = self.episode_seconds * self.control_hz
        if steps < self.downsample_factor:
            raise ConfigError(
                f"episode_seconds={self.episode_seconds} gives {steps:.1f} steps at "
                f"{self.control_hz} Hz: fewer than one {self.downsample_factor}-step group"
            )

    @property
    def low(self) -> np.ndarray:
        return np.asarray(self.bounds_low, dtype=np.float64)

    @property
    def high(self) -> np.ndarray:
        return np.asarray(self.bounds_high, dtype=np.float64)

    @property
    def steps_per_episode(self) -> int:
        """25 Hz steps per stored episode (a whole number of 5 Hz groups)."""
        raw = int(round(self.episode_seconds * self.control_hz))
        return raw - raw % self.downsample_factor


# ---------------------------------------------------------------- 1-3: pose library
def simulate_teleop_coverage(cfg: PlayConfig, rng: np.random.Generator) -> np.ndarray:
    """P_raw: poses (n, 4) logged along simulated teleoperation sweeps of the workspace.

    An operator steers a smooth random walk (velocity with momentum) that covers
    the table and the air above it and sometimes overshoots B by teleop_margin;
    yaw drifts slowly within yaw_range. Poses are logged at control_hz."""
    lo, hi = cfg.low - cfg.teleop_margin, cfg.high + cfg.teleop_margin
    dt = 1.0 / cfg.control_hz
    pos = rng.uniform(lo, hi)
    vel = rng.normal(0.0, cfg.teleop_speed / math.sqrt(3), 3)
    yaw = 0.0
    out = np.empty((cfg.teleop_poses, 4))
    for i in range(cfg.teleop_poses):
        # momentum 0.97 per step: direction changes over about a second
        vel = 0.97 * vel + rng.normal(0.0, 0.25 * cfg.teleop_speed / math.sqrt(3), 3)
        pos = pos + vel * dt
        for k in range(3):  # reflect at the operator's reach
            if pos[k] < lo[k] or pos[k] > hi[k]:
                vel[k] = -vel[k]
                pos[k] = np.clip(pos[k], lo[k], hi[k])
        yaw = float(np.clip(yaw + rng.normal(0.0, 0.02), -cfg.yaw_range, cfg.yaw_range))
        out[i, :3], out[i, 3] = pos, yaw
    return out


def filter_to_bounds(poses: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Step 1: the poses whose position lies inside B = [low, high] (bounds included)."""
    poses = np.asarray(poses, dtype=np.float64)
    inside = np.all((poses[:, :3] >= low) & (poses[:, :3] <= high), axis=1)
    return poses[inside]


def voxel_downsample(poses: np.ndarray, v_size: float, origin: np.ndarray) -> np.ndarray:
    """Step 2: keep at most one pose per voxel of edge v_size (the one nearest its centre).

    The result is sorted by voxel index, so it does not depend on the order of P_raw."""
    if v_size <= 0:
        raise ConfigError(f"v_size must be > 0, got {v_size}")
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) == 0:
        return poses.reshape(0, poses.shape[1] if poses.ndim == 2 else 4)
    rel = (poses[:, :3] - origin) / v_size
    idx = np.floor(rel).astype(np.int64)
    dist = np.linalg.norm(rel - (idx + 0.5), axis=1)
    order = np.lexsort((dist, idx[:, 2], idx[:, 1], idx[:, 0]))  # by voxel, nearest first
    idx_sorted = idx[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(idx_sorted[1:] != idx_sorted[:-1], axis=1)
    return poses[order[first]]


def build_pose_library(cfg: PlayConfig, rng: np.random.Generator) -> np.ndarray:
    """Steps 1-3 of Algorithm 1: P_raw -> inside B -> voxel grid: the safe-pose library."""
    raw = simulate_teleop_coverage(cfg, rng)
    library = voxel_downsample(filter_to_bounds(raw, cfg.low, cfg.high), cfg.v_size, cfg.low)
    if len(library) < 2:
        raise ConfigError(
            f"safe-pose library has {len(library)} poses; increase teleop_poses or lower v_size"
        )
    return library


def filter_reachable(
    library: np.ndarray, reachable: Callable[[np.ndarray], bool]
) -> np.ndarray:
    """Keep the library poses the arm can actually take (`reachable(pose)` is True).

    A logged teleoperation pose is one the robot reached; our simulated sweeps
    are not bound by the arm's kinematics, so this filter stands in for that."""
    keep = np.array([bool(reachable(p)) for p in library], dtype=bool)
    if keep.sum() < 2:
        raise ConfigError(f"only {int(keep.sum())} of {len(library)} library poses are reachable")
    return library[keep]


def yaw_rotation(yaw: float, top_down: np.ndarray) -> np.ndarray:
    """Rotation matrix of the top-down gripper turned by `yaw` about the world z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ top_down


def ik_reachable(env, tol: float = 0.005) -> Callable[[np.ndarray], bool]:
    """`reachable(pose)` for the env's arm: IK from the home pose lands within tol (m)."""
    ctrl = env.controller

    def reachable(pose: np.ndarray) -> bool:
        rot = yaw_rotation(float(pose[3]), TOP_DOWN)
        q = ctrl.solve_ik(env.home_q, np.asarray(pose[:3], dtype=np.float64), rot)
        q = ctrl.solve_ik(q, np.asarray(pose[:3], dtype=np.float64), rot)
        pos, r = ctrl.fk(q)
        turn = np.clip((np.trace(r @ rot.T) - 1.0) / 2.0, -1.0, 1.0)
        return float(np.linalg.norm(pos - pose[:3])) < tol and math.acos(turn) < 0.1

    return reachable


# ---------------------------------------------------------------- 4-5: waypoints
def sample_waypoints(
    library: np.ndarray,
    n: int,
    d_min: float,
    rng: np.random.Generator,
    start: np.ndarray | None = None,
) -> np.ndarray:
    """SampleWaypoints: n poses from the library, each at least d_min from the previous one.

    `start` (a pose) is the current end-effector pose: the first waypoint keeps
    d_min from it as well. Raises ConfigError when no library pose is far enough."""
    library = np.asarray(library, dtype=np.float64)
    out = np.empty((n, library.shape[1]))
    prev = None if start is None else np.asarray(start, dtype=np.float64)[:3]
    for i in range(n):
        if prev is None:
            choice = rng.integers(len(library))
        else:
            far = np.flatnonzero(np.linalg.norm(library[:, :3] - prev, axis=1) >= d_min)
            if len(far) == 0:
                raise ConfigError(
                    f"no pose of the {len(library)}-pose library is d_min={d_min} m from {prev}"
                )
            choice = far[rng.integers(len(far))]
        out[i] = library[choice]
        prev = out[i, :3]
    return out


def contact_heuristic(
    waypoints: np.ndarray, z_thresh: float, c_max: int, z_contact: float
) -> tuple[np.ndarray, np.ndarray]:
    """ContactHeuristic: after c_max consecutive waypoints above z_thresh, push the next down.

    Returns the new waypoints and a boolean mask of the ones pushed to z_contact
    (table / object height). Afterwards no run above z_thresh is longer than c_max."""
    out = np.array(waypoints, dtype=np.float64, copy=True)
    pushed = np.zeros(len(out), dtype=bool)
    run = 0
    for i in range(len(out)):
        if out[i, 2] > z_thresh:
            if run >= c_max:
                out[i, 2] = z_contact
                pushed[i] = True
                run = 0
            else:
                run += 1
        else:
            run = 0
    return out, pushed


def aim_at_objects(
    waypoints: np.ndarray,
    low_mask: np.ndarray,
    objects: np.ndarray,
    p_object: float,
    jitter: float,
    z_contact: float,
    low: np.ndarray,
    high: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Move a share p_object of the low waypoints (`low_mask`) onto a random object.

    `objects` holds (x, y, yaw) per object on the table. An aimed waypoint goes to
    the object's xy plus Gaussian jitter at height z_contact, with the gripper
    turned so its fingers close across the object's long axis (yaw modulo pi).
    Not in the paper (p_object=0 gives its rule): our sim has few, small objects,
    and going down at random spots rarely touches them. xy stays inside B.
    Returns the waypoints and the mask of the aimed ones."""
    out = np.array(waypoints, dtype=np.float64, copy=True)
    aimed = np.zeros(len(out), dtype=bool)
    objects = np.asarray(objects, dtype=np.float64).reshape(-1, 3)
    if len(objects) == 0 or p_object <= 0:
        return out, aimed
    for i in np.flatnonzero(low_mask):
        if rng.random() < p_object:
            aimed[i] = True
            x, y, yaw = objects[rng.integers(len(objects))]
            out[i, :2] = np.clip([x, y] + rng.normal(0.0, jitter, 2), low[:2], high[:2])
            out[i, 2] = z_contact
            out[i, 3] = (yaw + rng.normal(0.0, 0.15) + math.pi / 2) % math.pi - math.pi / 2
    return out, aimed


def insert_approach(
    waypoints: np.ndarray, mask: np.ndarray, z_hover: float, g_open: float
) -> np.ndarray:
    """Put a hover waypoint (same xy and yaw, height z_hover, gripper open) before each
    masked waypoint, so the fingers come down on an aimed object from above instead
    of sweeping into it sideways. `waypoints` is (K, 5) (gripper assigned)."""
    rows = []
    for wp, aimed in zip(waypoints, mask, strict=True):
        if aimed:
            hover = wp.copy()
            hover[2], hover[4] = max(z_hover, wp[2]), g_open
            rows.append(hover)
        rows.append(wp)
    return np.array(rows).reshape(-1, waypoints.shape[1])


def assign_gripper(
    waypoints: np.ndarray, z_thresh: float, p_close: float, g_open: float, g_closed: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Append a gripper command per waypoint: low waypoints close with chance p_close.

    High waypoints keep the previous command half of the time, so objects that
    were grasped get carried, and open otherwise (drops)."""
    g = np.empty(len(waypoints))
    current = g_open
    for i, wp in enumerate(waypoints):
        if wp[2] <= z_thresh:
            current = g_closed if rng.random() < p_close else g_open
        elif rng.random() < 0.5:
            current = g_open
        g[i] = current
    return np.column_stack([waypoints, g])


# ---------------------------------------------------------------- 6-7: trajectory
def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)


def segment_steps(p0: np.ndarray, p1: np.ndarray, cfg: PlayConfig) -> int:
    """25 Hz steps for one cosine segment so that its peak speed stays under the limits.

    A cosine profile peaks at pi/2 times its mean speed."""
    dt = 1.0 / cfg.control_hz
    dist = float(np.linalg.norm(p1[:3] - p0[:3]))
    dyaw = abs(float(wrap_angle(p1[3] - p0[3])))
    n = max(dist / (cfg.max_speed * dt), dyaw / (cfg.max_yaw_speed * dt)) * math.pi / 2
    return max(2, math.ceil(n))


def cosine_interpolate(
    waypoints: np.ndarray, steps: list[int] | np.ndarray, dwell: int = 0
) -> np.ndarray:
    """Targets between consecutive waypoints along s(u) = (1 - cos(pi u)) / 2.

    `waypoints` is (K, 5) with the start pose first; segment k has steps[k] targets,
    the last of which is waypoint k+1. Yaw takes the short way round. The gripper
    keeps its previous command on the way and switches on arrival; where it
    switches, the pose is held for `dwell` more steps so the fingers can close or
    open before moving on. Returns (sum(steps) + dwells, 5)."""
    waypoints = np.asarray(waypoints, dtype=np.float64)
    if len(steps) != len(waypoints) - 1:
        raise ConfigError(f"{len(steps)} segment lengths for {len(waypoints)} waypoints")
    parts = []
    for k, n in enumerate(steps):
        p0, p1 = waypoints[k], waypoints[k + 1]
        u = np.arange(1, n + 1) / n
        s = (1.0 - np.cos(np.pi * u)) / 2.0
        seg = np.empty((n, 5))
        seg[:, :3] = p0[:3] + s[:, None] * (p1[:3] - p0[:3])
        seg[:, 3] = wrap_angle(p0[3] + s * wrap_angle(p1[3] - p0[3]))
        seg[:, 4] = p0[4]
        seg[-1, 4] = p1[4]
        parts.append(seg)
        if dwell > 0 and p1[4] != p0[4]:
            parts.append(np.repeat(seg[-1:], dwell, axis=0))
    return np.concatenate(parts) if parts else np.empty((0, 5))


def add_boundary_aware_noise(
    positions: np.ndarray, sigma: float, low: np.ndarray, high: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Gaussian noise of std sigma on each target position, never leaving B.

    Boundary-aware: along each axis the std shrinks to a third of the distance to
    the nearer wall, so targets next to a wall are not piled up on it by the
    clipping that follows (which guarantees the result lies in B)."""
    positions = np.clip(np.asarray(positions, dtype=np.float64), low, high)
    room = np.minimum(positions - low, high - positions)
    scale = np.minimum(sigma, room / 3.0)
    return np.clip(positions + rng.normal(0.0, 1.0, positions.shape) * scale, low, high)


def plan_targets(
    start: np.ndarray,
    n_steps: int,
    library: np.ndarray,
    cfg: PlayConfig,
    rng: np.random.Generator,
    objects: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Steps 4-7 for one episode: at least n_steps noisy 25 Hz targets (x, y, z, yaw, g).

    `start` is the current pose (x, y, z, yaw, g), `objects` the (x, y, yaw) of the
    objects on the table (for `aim_at_objects`). Returns the targets and counts
    of what the heuristic did (for the episode's meta)."""
    parts, stats = [], {"waypoints": 0, "pushed_down": 0, "aimed_at_object": 0}
    total, current = 0, np.asarray(start, dtype=np.float64)
    while total < n_steps:
        wps = sample_waypoints(library, WAYPOINT_BATCH, cfg.d_min, rng, start=current)
        wps, pushed = contact_heuristic(wps, cfg.z_thresh, cfg.c_max, cfg.z_contact)
        aimed = np.zeros(len(wps), dtype=bool)
        if objects is not None:
            low_mask = pushed | (wps[:, 2] <= cfg.z_thresh)
            wps, aimed = aim_at_objects(wps, low_mask, objects, cfg.p_object, cfg.object_jitter,
                                        cfg.z_contact, cfg.low, cfg.high, rng)
        wps = assign_gripper(wps, cfg.z_thresh, cfg.p_close, cfg.gripper_open,
                             cfg.gripper_closed, rng)
        wps = insert_approach(wps, aimed, cfg.z_hover, cfg.gripper_open)
        chain = np.vstack([current[None], wps])
        steps = [segment_steps(chain[k], chain[k + 1], cfg) for k in range(len(wps))]
        targets = cosine_interpolate(chain, steps, dwell=cfg.dwell_steps)
        targets[:, :3] = add_boundary_aware_noise(targets[:, :3], cfg.sigma, cfg.low, cfg.high,
                                                  rng)
        parts.append(targets)
        total += len(targets)
        current = wps[-1]
        stats["waypoints"] += len(wps)
        stats["pushed_down"] += int(pushed.sum())
        stats["aimed_at_object"] += int(aimed.sum())
    return np.concatenate(parts)[:n_steps], stats


# ---------------------------------------------------------------- 9: object resets
RESET_KINDS = ("shuffle", "add", "remove")


def plan_object_resets(
    num_sessions: int, rng: np.random.Generator, n_min: int = 0, n_max: int = 3
) -> list[tuple[str, int]]:
    """What the human reset does at the start of each session of N episodes.

    Returns (kind, extra_objects) per session: kind is shuffle, add or remove,
    extra_objects the number of extra (distractor) objects on the table after
    it, kept in [n_min, n_max]. Session 0 starts from a fresh shuffle."""
    plan, extra = [], n_min
    for s in range(num_sessions):
        kind = "shuffle" if s == 0 else RESET_KINDS[rng.integers(3)]
        if kind == "add" and extra >= n_max:
            kind = "shuffle"
        if kind == "remove" and extra <= n_min:
            kind = "shuffle"
        extra += {"shuffle": 0, "add": 1, "remove": -1}[kind]
        plan.append((kind, extra))
    return plan


# ---------------------------------------------------------------- 8: execution
def contact_flags(diagnostics: dict) -> bool:
    """True when either finger touches any object (StepInfo.diagnostics finger_contacts)."""
    return any(bool(left) or bool(right) for left, right in
               diagnostics.get("finger_contacts", {}).values())


def contact_share(flags_25hz: np.ndarray, factor: int) -> float:
    """Share of (factor-step) 5 Hz steps in which a finger touched an object at any substep."""
    flags = np.asarray(flags_25hz, dtype=bool)
    groups = len(flags) // factor
    if groups == 0:
        return 0.0
    return float(flags[: groups * factor].reshape(groups, factor).any(axis=1).mean())


def objects_moved(start: dict, end: dict, thresh: float) -> list[str]:
    """Names of the objects whose position changed by more than thresh (m)."""
    return sorted(
        name for name, p0 in start.items()
        if name in end and float(np.linalg.norm(np.asarray(end[name]) - np.asarray(p0))) > thresh
    )


def play_scenes(cfg: PlayConfig) -> list[str]:
    """Scenes play rotates over (one per session): cfg.tasks, or every registered task."""
    scenes = list(cfg.tasks) or sorted(TASKS)
    unknown = [s for s in scenes if s not in TASKS]
    if unknown:
        raise ConfigError(f"unknown play scenes {unknown}; registered tasks: {sorted(TASKS)}")
    return scenes


def _check_bounds_inside(cfg: PlayConfig, low: np.ndarray, high: np.ndarray) -> None:
    if np.any(cfg.low < low - 1e-9) or np.any(cfg.high > high + 1e-9):
        raise ConfigError(
            f"play bounds B {cfg.bounds_low}..{cfg.bounds_high} reach outside the controller's "
            f"workspace {tuple(low)}..{tuple(high)}: the controller would clip play's targets"
        )


def table_objects(env, max_width: float = 0.037) -> np.ndarray:
    """(x, y, yaw) of the objects a play operator would reach for, from the env's scene.

    Objects narrower than max_width (m) across fit between the open fingers; when
    none do, all objects count. Yaw is folded by each object's symmetry (pi for
    elongated objects, pi/2 for the others) so the nearer grasp direction is used."""
    rows, narrow = [], []
    for name in env.diagnostics()["object_pos"]:
        spec = ALL_OBJECTS.get(name)
        period = math.pi if spec is None or spec.elongated else math.pi / 2
        yaw = (env.object_yaw(name) + period / 2) % period - period / 2
        rows.append([*env.object_pos(name)[:2], yaw])
        narrow.append(spec is not None and 2 * min(spec.half_extents[:2]) <= max_width)
    rows_arr = np.array(rows, dtype=np.float64).reshape(-1, 3)
    return rows_arr[np.array(narrow)] if any(narrow) else rows_arr


def commanded_action(
    target: np.ndarray, cmd_pos: np.ndarray, cmd_rot: np.ndarray, top_down: np.ndarray
) -> np.ndarray:
    """The 7-D delta-EE action that moves the controller's commanded pose onto `target`.

    The controller adds each delta to its commanded pose (and re-anchors it when IK
    cannot follow), so the delta is taken from the commanded pose, not from the
    plan's previous target: play never drifts from its plan. Rotation: axis-angle
    (world frame) from the commanded orientation to the top-down gripper at the
    target yaw; gripper absolute."""
    action = np.empty(7, dtype=np.float32)
    action[:3] = np.asarray(target[:3]) - np.asarray(cmd_pos)
    want = yaw_rotation(float(target[3]), top_down)
    action[3:6] = mat_to_rotvec(want @ np.asarray(cmd_rot).T)
    action[6] = target[4]
    return action


class _TargetFollower:
    """Plays 25 Hz pose targets: each action is the delta the controller needs to reach the
    next target from the pose it commanded last."""

    def __init__(self, env, targets: np.ndarray) -> None:
        self.ctrl, self.targets, self.t = env.controller, targets, 0

    def act(self, _obs) -> np.ndarray:
        target, self.t = self.targets[self.t], self.t + 1
        return commanded_action(target, self.ctrl.target_pos, self.ctrl.target_rot,
                                TOP_DOWN).astype(np.float32)


def play_episode_name(seed: int, index: int) -> str:
    """Deterministic name of play episode `index` of a run seeded `seed`."""
    return f"play-s{seed}-{index:06d}"


def play_episode(env, obs, targets: np.ndarray, cfg: PlayConfig):
    """Execute one episode's 25 Hz targets in `env` from `obs`; record and downsample.

    Returns (Episode at 5 Hz, last observation, stats dict) where stats hold the
    contact share of 5 Hz steps, the grasp share and the objects moved."""
    k = cfg.downsample_factor
    touch, grasp = np.zeros(len(targets), bool), np.zeros(len(targets), bool)
    objects_start = {n: np.asarray(p).copy() for n, p in env.diagnostics()["object_pos"].items()}

    def step(t: int, _action: np.ndarray, info) -> None:
        touch[t - 1] = contact_flags(info.diagnostics)
        grasp[t - 1] = any(left and right for left, right in
                           info.diagnostics["finger_contacts"].values())

    # only every k-th 25 Hz step is kept after downsampling, so only those render
    rec = record_episode(env, _TargetFollower(env, targets), obs, steps=len(targets),
                         on_step=step, render=lambda t: t % k == 0)
    obs, info, actions = rec.obs, rec.info, rec.arrays()["actions"]
    moved = objects_moved(objects_start, info.diagnostics["object_pos"], cfg.moved_thresh)
    end = info.diagnostics["object_pos"]
    stats = {"contact_share": contact_share(touch, k), "grasp_share": contact_share(grasp, k),
             "objects_moved": len(moved), "moved_objects": moved,
             "object_pos_end": {n: np.round(np.asarray(p), 4).tolist() for n, p in end.items()},
             "robot_seconds": len(actions) / cfg.control_hz}
    episode = Episode(
        **rec.arrays(), instruction="", task="",
        source="play", control_hz=cfg.control_hz, meta=dict(stats),
    )
    return downsample(episode, factor=k), obs, stats


def session_visuals(cfg: PlayConfig, seed: int, session: int) -> Visuals:
    """The tablecloth, light and camera jitter of one session, drawn from cfg.visuals."""
    return sample_visuals(cfg.visuals, np.random.default_rng(derive_seed(seed, 3, session)))


def session_perturbation(job, visuals: Visuals) -> Perturbation:
    """The scene of a session: its reset's distractor count under its visuals."""
    return Perturbation(distractor_count=job.extra_objects, **visuals.perturbation_kwargs())


_LIBRARIES: dict[tuple, np.ndarray] = {}  # per process: safe-pose library per (seed, config)


def run_session(job, cfg: PlayConfig, seed: int, out: str, progress) -> list[dict]:
    """Play one session (N episodes after one object reset) and write its missing episodes.

    The session is replayed from its reset up to the last missing episode, so a
    resumed run writes exactly the episodes an uninterrupted one would have."""
    names = [play_episode_name(seed, job.first_episode + k) for k in range(job.num_episodes)]
    missing = [k for k, n in enumerate(names) if not episode_exists(out, n)]
    if not missing:
        return []
    rng = np.random.default_rng(derive_seed(seed, 1, job.session))
    visuals = session_visuals(cfg, seed, job.session)
    env = make_env(job.task, perturbation=session_perturbation(job, visuals),
                   seed=derive_seed(seed, 2, job.session), control_hz=cfg.control_hz)
    _check_bounds_inside(cfg, env.controller.low, env.controller.high)
    key = (seed, repr(cfg))  # the library depends on the config, seed and robot only
    if key not in _LIBRARIES:
        _LIBRARIES[key] = filter_reachable(
            build_pose_library(cfg, np.random.default_rng(derive_seed(seed, 0))),
            ik_reachable(env))
    library = _LIBRARIES[key]
    obs = env.reset()
    distractors = [n for n, r in env.roles.items() if r == "distractor"]
    pose = np.array([*env.controller.target_pos, env.ee_yaw(), cfg.gripper_open])
    params = {k: v for k, v in asdict(cfg).items() if k != "tasks"}
    results = []
    for k in range(missing[-1] + 1):
        targets, plan_stats = plan_targets(pose, cfg.steps_per_episode, library, cfg, rng,
                                           table_objects(env))
        episode, obs, stats = play_episode(env, obs, targets, cfg)
        pose = targets[-1].copy()
        episode.seed = seed
        episode.meta.update(plan_stats, scene=job.task, session=job.session, index=k,
                            reset_kind=job.reset_kind, extra_objects=job.extra_objects,
                            distractors=distractors, visuals=visuals.meta(), play_config=params)
        written = not episode_exists(out, names[k])
        if written:
            write_episode(out, episode, names[k])
            progress.put(1)
        results.append({**stats, "written": written, "name": names[k]})
    env.close()
    return results


# ---------------------------------------------------------------- benchmark
class NullProgress:
    """A progress sink that ignores updates (benchmarks, library use)."""

    def put(self, n: int) -> None:
        pass


def warm_worker(seconds: float) -> int:
    """Import the sim and build one env in a fresh worker, then hold it briefly so that
    each warm-up job lands on its own process."""
    make_env(sorted(play_scenes(PlayConfig()))[0], control_hz=25.0).close()
    time.sleep(seconds)
    return os.getpid()
