"""Visual diversity pools: tablecloths, lighting and camera-pose jitter, train vs held-out.

Task-agnostic data (random play, task-irrelevant demos) is rendered under visuals drawn from
the TRAIN pool; the evaluation's background and viewpoint scenarios use visuals of the
HELD-OUT pool, so a policy is tested on tablecloths and camera poses it never saw.

- Tablecloths: MuJoCo builtin cloths (`TABLECLOTHS`, the background scenario's) and packaged
  PNG textures under assets/textures/ (made by scripts/make_textures.py with a recorded
  seed). Train textures are muted table materials (wood, linen, speckle); held-out ones are
  saturated geometric patterns or the builtin cloths. `texture_stats` measures the split: every
  train texture has mean saturation <= TRAIN_MAX_SATURATION and mean value inside
  TRAIN_VALUE_RANGE, every held-out one is outside that box. A user's own PNG / JPG photo of a
  table is accepted wherever a tablecloth name is (`load_texture`).
- Lighting: intensity, tilt of the key light from vertical and colour; train and held-out
  ranges are disjoint (held-out intensities lie outside the train interval).
- Camera: small jitter of the Perturbation camera offsets about the standard camera (a few
  degrees, about 2 cm); every pose outside that box belongs to the held-out pool, which holds
  the viewpoint scenario's shifts and the `camera.azimuth` sweeps beyond the jitter.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from tap_core.errors import SimError

POOLS = ("standard", "train", "held_out")
TEXTURE_ROOT = Path(str(resources.files("tap_core.sim") / "assets" / "textures"))
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MAX_IMAGE_SIDE = 1024  # larger photos are shrunk to this many pixels on their longer side
PACKAGED_REPEAT = 3  # tiles of a packaged texture across the table; a user's photo: 1

# name -> (builtin, rgb1, rgb2, mark, markrgb, random, texrepeat, floor rgb): MuJoCo builtins
TABLECLOTHS: dict[str, tuple] = {
    "red_checker": ("checker", (0.8, 0.1, 0.1), (0.95, 0.95, 0.95), "none", (0, 0, 0), 0.0,
                    6, (0.55, 0.55, 0.6)),
    "blue_gingham": ("checker", (0.25, 0.35, 0.85), (0.85, 0.9, 1.0), "none", (0, 0, 0), 0.0,
                     14, (0.2, 0.2, 0.25)),
    "green_felt": ("flat", (0.1, 0.45, 0.2), (0.1, 0.45, 0.2), "random", (0.05, 0.3, 0.1), 0.2,
                   4, (0.7, 0.65, 0.55)),
    "black_marble": ("flat", (0.1, 0.1, 0.12), (0.1, 0.1, 0.12), "random", (0.7, 0.7, 0.7),
                     0.06, 3, (0.8, 0.8, 0.8)),
    "white_grid": ("flat", (0.95, 0.95, 0.95), (0.95, 0.95, 0.95), "edge", (0.3, 0.3, 0.35), 0.0,
                   10, (0.35, 0.2, 0.15)),
}
TRAIN_MAX_SATURATION = 0.45  # mean HSV saturation of every train texture is at most this
TRAIN_VALUE_RANGE = (0.3, 0.85)  # and its mean HSV value lies inside this interval


def _packaged(pool: str) -> tuple[str, ...]:
    return tuple(sorted(f"{pool}/{p.stem}" for p in (TEXTURE_ROOT / pool).glob("*.png")))


TRAIN_TEXTURES = _packaged("train")
HELD_OUT_TEXTURES = (*_packaged("held_out"), *sorted(TABLECLOTHS))


def texture_manifest() -> dict:
    """textures.json: the generator's seed, size and each file's family and sha256."""
    return json.loads((TEXTURE_ROOT / "textures.json").read_text())


def is_image(tablecloth: str) -> bool:
    """Whether a tablecloth value names an image (packaged texture or a PNG / JPG path)
    rather than one of the builtin TABLECLOTHS."""
    return tablecloth not in TABLECLOTHS


def texture_file(tablecloth: str) -> Path:
    """The image file of a packaged texture name ("train/wood_00") or of a user's path."""
    if tablecloth.count("/") == 1 and not Path(tablecloth).suffix:
        return TEXTURE_ROOT / f"{tablecloth}.png"
    return Path(tablecloth).expanduser()


def texture_repeat(tablecloth: str) -> int:
    """Tiles across the table: packaged textures repeat, a user's photo covers it once."""
    return PACKAGED_REPEAT if not Path(tablecloth).suffix else 1


def load_texture(tablecloth: str) -> np.ndarray:
    """The (H, W, 3) uint8 RGB image of an image tablecloth; SimError naming the file when it
    is missing, unreadable or not a PNG / JPG."""
    path = texture_file(tablecloth)
    if not Path(tablecloth).suffix and tablecloth not in (*TRAIN_TEXTURES, *HELD_OUT_TEXTURES):
        raise SimError(f"unknown tablecloth {tablecloth!r}: give one of {sorted(TABLECLOTHS)}, "
                       f"a packaged texture ({', '.join(TRAIN_TEXTURES[:2])}, ...) or the path "
                       "of a PNG / JPG image")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise SimError(f"tablecloth image {str(path)!r} must be a {'/'.join(IMAGE_SUFFIXES)} "
                       "file")
    if not path.is_file():
        raise SimError(f"tablecloth image {str(path)!r} does not exist (give a PNG / JPG file, "
                       f"a packaged texture {TRAIN_TEXTURES[:2]}... or one of {sorted(TABLECLOTHS)})")
    stat = path.stat()
    return _read_image(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=64)
def _read_image(path: str, _mtime: int, _size: int) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            im.thumbnail((MAX_IMAGE_SIDE, MAX_IMAGE_SIDE))
            rgb = np.asarray(im, dtype=np.uint8).copy()
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise SimError(f"tablecloth image {path!r} cannot be read as an image: {exc}") from exc
    rgb.setflags(write=False)
    return rgb


def texture_stats(rgb: np.ndarray) -> tuple[float, float]:
    """(mean HSV saturation, mean HSV value) of an RGB image: where a texture lies."""
    img = np.asarray(rgb, dtype=np.float64).reshape(-1, 3) / 255.0
    hi, lo = img.max(1), img.min(1)
    sat = np.where(hi > 0, (hi - lo) / np.maximum(hi, 1e-9), 0.0)
    return float(sat.mean()), float(hi.mean())


def in_train_texture_range(rgb: np.ndarray) -> bool:
    """Whether an image's statistics lie inside the train textures' box (see module doc)."""
    sat, val = texture_stats(rgb)
    return sat <= TRAIN_MAX_SATURATION and TRAIN_VALUE_RANGE[0] <= val <= TRAIN_VALUE_RANGE[1]


# ----------------------------------------------------------------------------- lighting
@dataclass(frozen=True)
class LightingPool:
    """Ranges of the key light: intensity scale, tilt from vertical (deg), colour channels."""

    intensity: tuple[tuple[float, float], ...]  # union of intervals
    tilt_deg: tuple[float, float]
    color_min: tuple[float, float]  # the dimmest channel of the rgb multiplier lies in here

    def sample(self, rng: np.random.Generator) -> dict:
        """Perturbation light_* fields drawn uniformly from the ranges."""
        lo, hi = self.intensity[rng.integers(len(self.intensity))]
        tilt, heading = np.radians(rng.uniform(*self.tilt_deg)), rng.uniform(-np.pi, np.pi)
        direction = (np.sin(tilt) * np.cos(heading), np.sin(tilt) * np.sin(heading),
                     -np.cos(tilt))
        color = rng.uniform(self.color_min[0], 1.0, 3)
        color[rng.integers(3)] = rng.uniform(*self.color_min)  # sets the dimmest channel's range
        return {"light_intensity": round(float(rng.uniform(lo, hi)), 4),
                "light_direction": tuple(round(float(v), 4) for v in direction),
                "light_color": tuple(round(float(v), 4) for v in color)}

    def contains(self, intensity: float, direction, color) -> bool:
        """Whether a light setting lies inside every range of the pool."""
        d = np.asarray(direction, dtype=np.float64)
        tilt = float(np.degrees(np.arccos(np.clip(-d[2] / np.linalg.norm(d), -1.0, 1.0))))
        lo_c = float(min(color))
        return (any(lo <= intensity <= hi for lo, hi in self.intensity)
                and self.tilt_deg[0] <= tilt <= self.tilt_deg[1] + 1e-9
                and self.color_min[0] <= lo_c <= self.color_min[1])


TRAIN_LIGHTING = LightingPool(intensity=((0.9, 1.1),), tilt_deg=(0.0, 8.0), color_min=(0.95, 1.0))
HELD_OUT_LIGHTING = LightingPool(intensity=((0.5, 0.8), (1.2, 1.5)), tilt_deg=(12.0, 30.0),
                                 color_min=(0.65, 0.9))


# ----------------------------------------------------------------------------- camera
CAMERA_FIELDS = ("camera_azimuth", "camera_elevation", "camera_distance", "camera_roll")
STANDARD_CAMERA = (0.0, 0.0, 1.0, 0.0)
# Half-widths of the train jitter: 2.5 deg azimuth (~2 cm at the look-at radius), 1.5 deg
# elevation, 3% distance (~1.9 cm along the view axis), 1 deg roll.
TRAIN_CAMERA_JITTER = (2.5, 1.5, 0.03, 1.0)


def in_train_camera(azimuth: float, elevation: float, distance: float, roll: float) -> bool:
    """Whether camera offsets lie inside the train jitter box about the standard camera."""
    pose = (azimuth, elevation, distance, roll)
    return all(abs(v - c) <= h + 1e-9 for v, c, h in
               zip(pose, STANDARD_CAMERA, TRAIN_CAMERA_JITTER, strict=True))


def sample_train_camera(rng: np.random.Generator) -> dict:
    """Camera offsets drawn uniformly from the train jitter box."""
    return {f: round(float(c + rng.uniform(-h, h)), 4) for f, c, h in
            zip(CAMERA_FIELDS, STANDARD_CAMERA, TRAIN_CAMERA_JITTER, strict=True)}


def sample_held_out_camera(rng: np.random.Generator) -> dict:
    """Camera offsets of the held-out pool: azimuth 6-20 deg to either side (outside the
    jitter box) with elevation, distance and roll varied about the standard camera."""
    az = rng.choice([-1.0, 1.0]) * rng.uniform(6.0, 20.0)
    return {"camera_azimuth": round(float(az), 4),
            "camera_elevation": round(float(rng.uniform(-6.0, 8.0)), 4),
            "camera_distance": round(float(rng.uniform(0.9, 1.1)), 4),
            "camera_roll": round(float(rng.uniform(-3.0, 3.0)), 4)}


# ----------------------------------------------------------------------------- draws
@dataclass(frozen=True)
class Visuals:
    """One draw of a pool: the Perturbation fields it sets (defaults = the standard scene)."""

    pool: str = "standard"
    tablecloth: str | None = None
    camera_azimuth: float = 0.0
    camera_elevation: float = 0.0
    camera_distance: float = 1.0
    camera_roll: float = 0.0
    light_intensity: float = 1.0
    light_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def perturbation_kwargs(self) -> dict:
        """Keyword arguments of `Perturbation` (everything but the pool name)."""
        out = asdict(self)
        del out["pool"]
        return out

    def meta(self) -> dict:
        """JSON-ready record for an episode's meta."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def sample_visuals(pool: str, rng: np.random.Generator) -> Visuals:
    """A tablecloth, a light and a camera pose drawn from `pool` (standard: no change)."""
    if pool not in POOLS:
        raise SimError(f"unknown visual pool {pool!r}; known: {POOLS}")
    if pool == "standard":
        return Visuals()
    textures = TRAIN_TEXTURES if pool == "train" else HELD_OUT_TEXTURES
    cloth = textures[int(rng.integers(len(textures)))]
    lighting = TRAIN_LIGHTING if pool == "train" else HELD_OUT_LIGHTING
    camera = sample_train_camera(rng) if pool == "train" else sample_held_out_camera(rng)
    return Visuals(pool=pool, tablecloth=cloth, **lighting.sample(rng), **camera)
