"""Perturbations applied at reset, and the paper's five evaluation scenarios.

A `Perturbation` shifts the camera about its look-at point, swaps the tablecloth and floor,
adds distractors off the manipulation path, offsets the home pose, changes the lighting,
corrupts the image (Gaussian noise, blur) or paraphrases the instruction. Model-structure
edits (tablecloth textures, distractor bodies) go through MjSpec before compiling; the rest
are edits of the compiled model or of the reset state.

SCENARIOS maps the paper's preset names to a `Scenario`, a tuple of Perturbation variants:
standard (1), initial_state (1; the offset direction is drawn per episode), distractors (5 fixed
combinations of 3-5 unseen objects), background (4 tablecloths), viewpoint (4 camera shifts).
Trial i of a scenario uses `SCENARIOS[name].variant(i)` = variants[i % len(variants)], so 20
trials give each distractor set 4 trials and each tablecloth and camera 5 (the paper's split);
`scenario_perturbation(name, trial)` is the same lookup by name. `level_perturbation(dim, k)`
gives LIBERO-plus-style difficulty levels 1-5 per dimension.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tap_core.errors import SimError
from tap_core.sim.layout import sample_layout
from tap_core.sim.objects import ALL_OBJECTS, DISTRACTOR_OBJECTS
from tap_core.sim.tasks import Scene, Task
from tap_core.sim.visuals import TABLECLOTHS, is_image, load_texture, texture_repeat

CAMERA_LOOK_AT = np.array([0.29, 0.0, 0.03])  # m, table point the camera aims at
CAMERA_BASE = np.array([-0.12, -0.26, 0.44])  # m, Bridge-like: behind the base, over its right shoulder
_off = CAMERA_BASE - CAMERA_LOOK_AT
BASE_DISTANCE = float(np.linalg.norm(_off))
BASE_ELEVATION = float(np.degrees(np.arcsin(_off[2] / BASE_DISTANCE)))
BASE_AZIMUTH = float(np.degrees(np.arctan2(_off[1], _off[0])))
MIN_CAMERA_HEIGHT = 0.05  # m above the table top
DISTRACTOR_REGION = (0.14, 0.45, -0.21, 0.21)
PATH_CLEARANCE = 0.045  # m between a distractor's footprint and the manipulation path
MAX_DISTRACTORS = 5

@dataclass(frozen=True)
class Dimension:
    """One numeric perturbation dimension: what validates it, sweeps it and shows it."""

    field: str  # the Perturbation field
    dotted: str  # its name in sweep specs (`camera.azimuth=-30:30:10`)
    label: str  # the page's control label
    low: float
    high: float
    step: float  # the page's slider step
    unit: str
    kind: type = float  # int for counts


# The one table of numeric perturbation ranges: Perturbation's validation, the sweep grammar
# (tap_core.evaluation.grids) and the Perturbation page's sliders all read it.
DIMENSIONS: tuple[Dimension, ...] = (
    Dimension("camera_azimuth", "camera.azimuth", "Camera azimuth", -90, 90, 1, "deg"),
    Dimension("camera_elevation", "camera.elevation", "Camera elevation", -60, 45, 1, "deg"),
    Dimension("camera_distance", "camera.distance", "Camera distance", 0.5, 3.0, 0.05, "x"),
    Dimension("camera_roll", "camera.roll", "Camera roll", -45, 45, 1, "deg"),
    Dimension("home_offset", "initial_state.offset", "Initial-state offset", 0, 1, 0.05, "rad"),
    Dimension("distractor_count", "distractors.count", "Distractors, drawn per seed", 0, MAX_DISTRACTORS, 1,
              "objects", int),
    Dimension("light_intensity", "lighting.intensity", "Light intensity", 0, 3, 0.05, "x"),
    Dimension("noise_std", "sensor.noise", "Sensor noise std", 0, 128, 1, "0-255"),
    Dimension("blur_sigma", "sensor.blur", "Blur sigma", 0, 10, 0.1, "px"),
)
DIMENSION = {d.field: d for d in DIMENSIONS}


def _finite(name: str, value: float, low: float, high: float) -> None:
    if not np.isfinite(value) or not (low <= value <= high):
        raise SimError(f"{name}={value!r} must be a finite number in [{low}, {high}]")


def camera_pose(azimuth: float, elevation: float, distance: float, roll: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and quaternion for offsets (deg, deg, scale, deg) from the base camera."""
    az = np.radians(BASE_AZIMUTH + azimuth)
    el = np.radians(BASE_ELEVATION + elevation)
    dist = BASE_DISTANCE * distance
    pos = CAMERA_LOOK_AT + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                            np.sin(el)])
    fwd = (CAMERA_LOOK_AT - pos) / np.linalg.norm(CAMERA_LOOK_AT - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
    right, up = c * right + s * up, -s * right + c * up
    mat = np.column_stack([right, up, -fwd])
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    return pos, quat


@dataclass(frozen=True)
class Perturbation:
    """One evaluation condition; the default instance is the standard (training) scene."""

    camera_azimuth: float = 0.0  # deg about the look-at point's vertical axis
    camera_elevation: float = 0.0  # deg added to the base elevation (about 38 deg)
    camera_distance: float = 1.0  # scale of the camera-to-look-at distance
    camera_roll: float = 0.0  # deg about the viewing axis
    tablecloth: str | None = None  # TABLECLOTHS name, packaged texture or PNG/JPG path; None: wood
    distractors: tuple[str, ...] = ()  # DISTRACTOR_OBJECTS names placed off the path
    distractor_count: int = 0  # or: this many drawn from the catalogue (per env seed)
    home_offset: float = 0.0  # rad, norm of a random joint offset of the home pose
    light_intensity: float = 1.0  # scale of the lights' diffuse intensity
    light_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # key light direction
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)  # rgb multiplier
    noise_std: float = 0.0  # Gaussian pixel noise, in 0-255 units
    blur_sigma: float = 0.0  # Gaussian blur, pixels
    instruction: int | str | None = None  # paraphrase index into task.instructions, or text

    def __post_init__(self) -> None:
        for dim in DIMENSIONS:
            if dim.kind is float:
                _finite(dim.field, getattr(self, dim.field), dim.low, dim.high)
        pos, _ = camera_pose(self.camera_azimuth, self.camera_elevation, self.camera_distance,
                             self.camera_roll)
        if pos[2] < MIN_CAMERA_HEIGHT:
            raise SimError(f"camera at height {pos[2]:.3f} m is inside or below the table "
                           f"(needs >= {MIN_CAMERA_HEIGHT} m): raise camera_elevation")
        if self.tablecloth is not None:
            if not isinstance(self.tablecloth, str):
                raise SimError(f"tablecloth={self.tablecloth!r} must be a name or an image path")
            if is_image(self.tablecloth):
                load_texture(self.tablecloth)  # a missing or unreadable file fails here, by name
        object.__setattr__(self, "distractors", tuple(self.distractors))
        for name in self.distractors:
            if name not in DISTRACTOR_OBJECTS:
                raise SimError(f"unknown distractor {name!r}; known: {sorted(DISTRACTOR_OBJECTS)}")
        if len(set(self.distractors)) != len(self.distractors):
            raise SimError(f"distractors {self.distractors} repeat a name")
        count = DIMENSION["distractor_count"]
        if not isinstance(self.distractor_count, int | np.integer) or not (
                count.low <= self.distractor_count <= count.high):
            raise SimError(f"distractor_count={self.distractor_count!r} must be an integer in "
                           f"[{count.low}, {count.high}]")
        if len(self.distractors) > MAX_DISTRACTORS or (self.distractors and self.distractor_count):
            raise SimError("give at most 5 distractors, either by name or by distractor_count")
        for v in self.light_direction:
            _finite("light_direction entry", v, -1.0, 1.0)
        for v in self.light_color:
            _finite("light_color entry", v, 0.0, 1.0)
        if np.linalg.norm(self.light_direction) < 1e-6:
            raise SimError("light_direction must be a non-zero vector")
        if isinstance(self.instruction, int | np.integer) and self.instruction < 0:
            raise SimError(f"instruction index {self.instruction} must be >= 0")

    # ----- applied by Env ----------------------------------------------------------------
    def distractor_names(self, seed: int) -> tuple[str, ...]:
        """The distractor set: the named ones, or `distractor_count` drawn from the seed."""
        if self.distractors or not self.distractor_count:
            return self.distractors
        rng = np.random.default_rng([seed, 2])
        names = sorted(DISTRACTOR_OBJECTS)
        return tuple(names[i] for i in rng.choice(len(names), self.distractor_count, False))

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Structural edits before compiling: the tablecloth texture and floor colour."""
        if self.tablecloth is None:
            return
        if is_image(self.tablecloth):
            _image_cloth(spec, self.tablecloth)
            return
        builtin, rgb1, rgb2, mark, markrgb, rnd, rep, floor = TABLECLOTHS[self.tablecloth]
        tex = spec.add_texture(name="cloth", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               builtin=getattr(mujoco.mjtBuiltin, f"mjBUILTIN_{builtin.upper()}"),
                               rgb1=list(rgb1), rgb2=list(rgb2), width=256, height=256,
                               mark=getattr(mujoco.mjtMark, f"mjMARK_{mark.upper()}"),
                               markrgb=list(markrgb), random=rnd)
        mat = spec.add_material(name="cloth_mat", texrepeat=[rep, rep])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
        spec.geom("table").material = "cloth_mat"
        spec.material("floor_mat").rgba = [*floor, 1.0]

    def apply_model(self, model: mujoco.MjModel) -> None:
        """Edits of the compiled model: camera extrinsics and lights."""
        cam = model.camera("third_person").id
        pos, quat = camera_pose(self.camera_azimuth, self.camera_elevation,
                                self.camera_distance, self.camera_roll)
        model.cam_pos[cam], model.cam_quat[cam] = pos, quat
        colour = np.asarray(self.light_color) * self.light_intensity
        model.light_diffuse[:] = model.light_diffuse * colour
        d = np.asarray(self.light_direction, dtype=np.float64)
        model.light_dir[0] = d / np.linalg.norm(d)
        model.vis.headlight.diffuse[:] = np.asarray(model.vis.headlight.diffuse) * colour
        model.vis.headlight.ambient[:] = np.asarray(model.vis.headlight.ambient) * colour

    def home_offset_sample(self, rng: np.random.Generator) -> np.ndarray:
        """A joint offset of norm `home_offset` in a random direction (six arm joints)."""
        if self.home_offset == 0.0:
            return np.zeros(6)
        v = rng.normal(size=6)
        return v / np.linalg.norm(v) * self.home_offset

    def place_distractors(self, env: Scene, rng: np.random.Generator) -> None:
        """Place the env's distractors clear of task objects and the manipulation path."""
        names = [n for n, r in env.roles.items() if r == "distractor"]
        if not names:
            return
        fixed = {n: tuple(env.object_pos(n)[:2]) for n, r in env.roles.items() if r != "distractor"}
        segments = env.task.path_segments(env)

        def off_path(name: str, x: float, y: float) -> bool:
            clearance = ALL_OBJECTS[name].footprint + PATH_CLEARANCE
            return all(_segment_distance(np.array([x, y]), a, b) >= clearance
                       for a, b in segments)

        layout = sample_layout(rng, dict.fromkeys(names, DISTRACTOR_REGION), fixed, off_path)
        for name, (x, y, yaw) in layout.items():
            env.set_object_pose(name, (x, y, ALL_OBJECTS[name].rest_z + 0.001), yaw)

    def corrupt_image(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sensor noise: Gaussian blur then additive Gaussian noise (no-op by default)."""
        if self.blur_sigma == 0.0 and self.noise_std == 0.0:
            return rgb
        img = rgb.astype(np.float32)
        if self.blur_sigma > 0:
            from scipy.ndimage import gaussian_filter  # heavy: scipy

            img = gaussian_filter(img, sigma=(self.blur_sigma, self.blur_sigma, 0))
        if self.noise_std > 0:
            img = img + rng.normal(0.0, self.noise_std, size=img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def instruction_for(self, task: Task) -> str:
        """The episode's instruction: the paper phrasing, a paraphrase, or given text."""
        if self.instruction is None:
            return task.instructions[0]
        if isinstance(self.instruction, str):
            return self.instruction
        if self.instruction >= len(task.instructions):
            raise SimError(f"instruction index {self.instruction} out of range: task "
                           f"{task.name} has {len(task.instructions)} phrasings")
        return task.instructions[self.instruction]


def _image_cloth(spec: mujoco.MjSpec, tablecloth: str) -> None:
    """Cover the table with an image (packaged texture or a user's photo); floor unchanged."""
    rgb = load_texture(tablecloth)
    tex = spec.add_texture(name="cloth", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=rgb.shape[1], height=rgb.shape[0], nchannel=3)
    tex.data = np.ascontiguousarray(rgb).tobytes()  # row 0 on top, as MuJoCo reads a PNG
    rep = texture_repeat(tablecloth)
    mat = spec.add_material(name="cloth_mat", texrepeat=[rep, rep])
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    spec.geom("table").material = "cloth_mat"


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


@dataclass(frozen=True)
class Scenario:
    """A named evaluation preset: one or more Perturbation variants, picked by trial index."""

    name: str
    variants: tuple[Perturbation, ...]
    description: str = ""

    def variant(self, trial: int) -> Perturbation:
        """The perturbation of trial `trial` (variants cycle: trial % len(variants))."""
        if int(trial) < 0:
            raise SimError(f"trial index {trial} must be >= 0")
        return self.variants[int(trial) % len(self.variants)]

    def __len__(self) -> int:
        return len(self.variants)


DISTRACTOR_SETS = (
    ("red_cube", "blue_cylinder", "white_sphere"),
    ("teal_capsule", "pink_ellipsoid", "black_mug", "cyan_slab"),
    ("red_cube", "black_mug", "pink_ellipsoid", "white_sphere", "cyan_slab"),
    ("blue_cylinder", "teal_capsule", "cyan_slab"),
    ("white_sphere", "black_mug", "teal_capsule", "red_cube"),
)
VIEWPOINTS = (
    dict(camera_azimuth=12.0),
    dict(camera_azimuth=-12.0),
    dict(camera_elevation=8.0, camera_distance=1.1),
    dict(camera_azimuth=6.0, camera_elevation=-6.0, camera_distance=0.92, camera_roll=3.0),
)
SCENARIOS: dict[str, Scenario] = {
    "standard": Scenario("standard", (Perturbation(),), "the training scene"),
    "initial_state": Scenario("initial_state", (Perturbation(home_offset=0.3),),
                              "home pose offset by 0.3 rad in a random joint direction"),
    "distractors": Scenario("distractors",
                            tuple(Perturbation(distractors=s) for s in DISTRACTOR_SETS),
                            "5 fixed combinations of 3-5 unseen objects, off the path"),
    "background": Scenario("background",
                           tuple(Perturbation(tablecloth=c) for c in
                                 ("red_checker", "blue_gingham", "green_felt", "black_marble")),
                           "4 tablecloths unlike the wood table"),
    "viewpoint": Scenario("viewpoint", tuple(Perturbation(**v) for v in VIEWPOINTS),
                          "4 shifted camera extrinsics about the look-at point"),
}


def scenario_perturbation(name: str, trial: int) -> Perturbation:
    """The perturbation of trial `trial` of scenario `name` (see SCENARIOS)."""
    if name not in SCENARIOS:
        raise SimError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    return SCENARIOS[name].variant(trial)


# Dimensions with difficulty levels; language has only a few paraphrases per task, so it is
# chosen by index (Perturbation(instruction=i)) rather than by level.
LEVEL_DIMENSIONS = ("camera", "initial_state", "distractors", "background", "lighting",
                    "sensor_noise")


def level_perturbation(dimension: str, level: int, variant: int = 0) -> Perturbation:
    """LIBERO-plus-style difficulty level 1-5 of one perturbation dimension.

    `variant` picks the direction (camera side, tablecloth, light colour) deterministically.
    Background levels walk through the tablecloths (sorted by name)."""
    if dimension not in LEVEL_DIMENSIONS:
        raise SimError(f"unknown dimension {dimension!r}; known: {LEVEL_DIMENSIONS}")
    if not isinstance(level, int | np.integer) or not 1 <= level <= 5:
        raise SimError(f"level={level!r} must be an integer in 1..5")
    k, sign = int(level), (1.0 if variant % 2 == 0 else -1.0)
    if dimension == "camera":
        return Perturbation(camera_azimuth=sign * 3.0 * k, camera_elevation=2.0 * k,
                            camera_distance=1.0 + 0.05 * k, camera_roll=sign * 0.6 * k)
    if dimension == "initial_state":
        return Perturbation(home_offset=0.1 * k)
    if dimension == "distractors":
        return Perturbation(distractor_count=k)
    if dimension == "background":
        return Perturbation(tablecloth=sorted(TABLECLOTHS)[(k - 1 + variant) % len(TABLECLOTHS)])
    if dimension == "lighting":
        tints = ((1.0, 0.85, 0.7), (0.7, 0.8, 1.0))
        tint = np.array(tints[variant % 2])
        colour = tuple(1.0 - (1.0 - tint) * k / 5)
        return Perturbation(light_intensity=1.0 - 0.13 * k, light_color=colour,
                            light_direction=(sign * 0.15 * k, 0.1 * k, -1.0))
    return Perturbation(noise_std=4.0 * k, blur_sigma=0.4 * k)  # sensor_noise


def resolve_perturbation(p: Perturbation | Scenario | str | None, seed: int) -> Perturbation:
    """Turn make_env's `perturbation` argument into one Perturbation (variant by seed)."""
    if p is None:
        return Perturbation()
    if isinstance(p, Perturbation):
        return p
    if isinstance(p, Scenario):
        return p.variant(seed)
    if isinstance(p, str):
        return scenario_perturbation(p, seed)
    raise SimError(f"perturbation must be a Perturbation, Scenario, scenario name or None, "
                   f"got {type(p).__name__}")
