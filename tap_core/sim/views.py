"""Cameras for replays: the pinhole view of a rendered frame and a close-up camera that follows
the gripper and the target.

A `View` is what the renderer's OpenGL camera was for one frame (centre, axes, vertical field
of view, image size), so overlays can project world points (the end effector, a commanded
translation) into that frame. The close-up is a MuJoCo *free* camera aimed per frame between
the end effector and the target: it is not part of the compiled model, so adding it changes
neither the physics nor the policy camera's 128 px observation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tap_core.errors import ConfigError

POLICY_CAMERA = "third_person"  # the camera the policy sees through
CLOSEUP = "closeup"  # the free camera aimed between the gripper and the target
CAMERAS = (POLICY_CAMERA, CLOSEUP)


@dataclass(frozen=True)
class View:
    """A pinhole camera of one rendered square frame (world frame, metres)."""

    pos: np.ndarray  # (3,) camera centre
    right: np.ndarray  # (3,) unit image-x axis
    up: np.ndarray  # (3,) unit image-up axis
    forward: np.ndarray  # (3,) unit viewing direction
    fovy: float  # vertical field of view, degrees
    size: int  # image side, pixels

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.size / np.tan(np.radians(self.fovy) / 2)

    def intrinsics(self) -> np.ndarray:
        """3x3 camera matrix (pixel x right, y down)."""
        f, c = self.focal, self.size / 2
        return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """World-from-camera rotation with columns right, down, forward (x-right, y-down,
        z-forward: OpenCV's and Rerun's RDF convention)."""
        return np.stack([self.right, -self.up, self.forward], axis=1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (x right, y down, pixel centres at +0.5) and depth (N,)
        of world points (N, 3); points behind the camera get depth <= 0."""
        d = np.atleast_2d(np.asarray(points, dtype=np.float64)) - self.pos
        cam = d @ self.rotation()  # (N, 3): right, down, forward
        depth = cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
        uv = self.focal * cam[:, :2] / safe[:, None] + self.size / 2
        return uv, depth


def view_of(scene: mujoco.MjvScene, size: int) -> View:
    """The View of the camera `mjv_updateScene` put into `scene` (square viewport). The scene
    holds a left and a right eye (apart by the model's ipd); a mono render uses their mean."""
    cam = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
    forward = np.array(cam.forward, dtype=np.float64)
    up = np.array(cam.up, dtype=np.float64)
    right = np.cross(forward, up)
    fovy = 2 * np.degrees(np.arctan((cam.frustum_top - cam.frustum_bottom) / 2 / cam.frustum_near))
    return View(np.array(cam.pos, dtype=np.float64), right / np.linalg.norm(right),
                up / np.linalg.norm(up), forward / np.linalg.norm(forward), float(fovy),
                int(size))


@dataclass
class CloseupConfig:
    """Where the close-up camera looks from and how tightly it frames gripper and target."""

    azimuth: float = 135.0  # degrees about world z (180 looks back at the robot's base)
    elevation: float = -35.0  # degrees, negative looks down
    margin: float = 1.8  # distance per metre of gripper-to-target separation
    min_distance: float = 0.22  # metres: never closer than this
    max_distance: float = 0.6  # metres: never further than this
    smoothing: float = 0.6  # share of the previous aim kept per frame (0 = no smoothing)

    def __post_init__(self) -> None:
        if not 0 < self.min_distance <= self.max_distance:
            raise ConfigError(f"close-up distances must satisfy 0 < min_distance <= "
                              f"max_distance, got {self.min_distance}, {self.max_distance}")
        if not 0 <= self.smoothing < 1:
            raise ConfigError(f"close-up smoothing={self.smoothing} must be in [0, 1)")


class CloseupCamera:
    """A free camera re-aimed each frame at the midpoint of the end effector and the target,
    far enough to keep both in view; the aim is smoothed so the view does not jitter."""

    def __init__(self, cfg: CloseupConfig | None = None) -> None:
        self.cfg = cfg or CloseupConfig()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.azimuth, self.camera.elevation = self.cfg.azimuth, self.cfg.elevation
        self._aim: np.ndarray | None = None  # (lookat x, y, z, distance)

    def reset(self) -> None:
        """Forget the smoothed aim (call at the start of each episode)."""
        self._aim = None

    def aim(self, ee_pos: np.ndarray, target_pos: np.ndarray) -> mujoco.MjvCamera:
        """The camera for this frame, aimed between `ee_pos` and `target_pos`."""
        c = self.cfg
        ee, target = np.asarray(ee_pos, float), np.asarray(target_pos, float)
        dist = np.clip(c.margin * np.linalg.norm(ee - target) + c.min_distance,
                       c.min_distance, c.max_distance)
        new = np.r_[(ee + target) / 2, dist]
        self._aim = new if self._aim is None else c.smoothing * self._aim + (1 - c.smoothing) * new
        self.camera.lookat[:] = self._aim[:3]
        self.camera.distance = float(self._aim[3])
        return self.camera
