"""What a labeller can switch on over a replayed frame: the commanded translation as an arrow
from the gripper, the gripper command (open / close badge), the target's outline from the
segmentation, and the failure onset (a timeline tick, and a red border from the onset on).

Drawing is pure numpy + Pillow on a copy: with every overlay off a frame is returned unchanged,
so the overlays never alter what the plain replay shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from tap_core.errors import ConfigError
from tap_core.sim.env import CAT
from tap_core.sim.views import View

ARROW = (255, 220, 0)
OPEN, CLOSED = (40, 170, 80), (210, 50, 50)
OUTLINE = (0, 230, 255)
ONSET = (230, 30, 30)
GRIPPER_OPEN_AT = 0.5  # gripper command >= this is "open" (1 = open, 0 = closed)


@dataclass(frozen=True)
class Overlays:
    """Which overlays to draw (all off: the plain render)."""

    arrow: bool = False  # commanded translation, from the gripper
    gripper: bool = False  # open / close badge of the gripper command
    outline: bool = False  # the target object's outline (needs a segmentation)
    onset: bool = False  # the labelled failure onset (needs an onset frame)
    arrow_gain: float = 4.0  # arrow length in metres per metre of commanded translation

    def __post_init__(self) -> None:
        if not 0 < self.arrow_gain <= 50:
            raise ConfigError(f"arrow_gain={self.arrow_gain} must be in (0, 50]")

    @property
    def any(self) -> bool:
        """Whether anything is drawn."""
        return self.arrow or self.gripper or self.outline or self.onset

    def tag(self, onset_frame: int | None = None) -> str:
        """A file-name-safe name of this choice ("plain" when nothing is drawn)."""
        parts = [name for name in ("arrow", "gripper", "outline") if getattr(self, name)]
        if self.onset and onset_frame is not None:
            parts.append(f"onset{int(onset_frame)}")
        if self.arrow and self.arrow_gain != 4.0:
            parts.append(f"gain{self.arrow_gain:g}")
        return "-".join(parts) or "plain"


@dataclass
class FrameFacts:
    """What the overlays of one frame need to know."""

    t: int  # frame index
    n_frames: int  # frames in the episode
    view: View  # the camera of this frame
    ee_pos: np.ndarray  # (3,) end effector, world m
    action: np.ndarray | None  # (7,) the action taken from this frame (None: last frame)
    seg: np.ndarray | None  # (H, W) category ids, or None
    onset_frame: int | None  # labelled onset, or None


def draw(rgb: np.ndarray, facts: FrameFacts, overlays: Overlays) -> np.ndarray:
    """`rgb` with the chosen overlays drawn on a copy (the same array when none is on)."""
    if not overlays.any:
        return rgb
    out = rgb.copy()
    if overlays.outline and facts.seg is not None:
        out[outline_mask(facts.seg == CAT["target"], _px(out))] = OUTLINE
    img = Image.fromarray(out)
    pen = ImageDraw.Draw(img)
    if overlays.arrow and facts.action is not None:
        _arrow(pen, facts, overlays.arrow_gain, _px(out))
    if overlays.gripper and facts.action is not None:
        _gripper_badge(pen, float(facts.action[6]), _px(out))
    if overlays.onset and facts.onset_frame is not None:
        _onset(pen, facts, _px(out))
    return np.asarray(img)


def _px(img: np.ndarray) -> int:
    """Line width that reads the same at 128 and at 768 pixels."""
    return max(1, round(img.shape[0] / 160))


def outline_mask(mask: np.ndarray, width: int = 1) -> np.ndarray:
    """Boundary pixels of a boolean mask, `width` pixels thick (inside the mask)."""
    inner = mask.copy()
    for _ in range(width):
        shrunk = inner.copy()
        shrunk[1:] &= inner[:-1]
        shrunk[:-1] &= inner[1:]
        shrunk[:, 1:] &= inner[:, :-1]
        shrunk[:, :-1] &= inner[:, 1:]
        inner = shrunk
    return mask & ~inner


def arrow_pixels(facts: FrameFacts, gain: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Start (the gripper) and tip pixels of the commanded-translation arrow, or None when
    either end is behind the camera."""
    start = np.asarray(facts.ee_pos, dtype=np.float64)
    tip = start + gain * np.asarray(facts.action[:3], dtype=np.float64)
    uv, depth = facts.view.project(np.stack([start, tip]))
    return None if (depth <= 0).any() else (uv[0], uv[1])


def _arrow(pen: ImageDraw.ImageDraw, facts: FrameFacts, gain: float, w: int) -> None:
    ends = arrow_pixels(facts, gain)
    if ends is None:
        return
    start, tip = ends
    pen.ellipse([*(start - 1.5 * w), *(start + 1.5 * w)], fill=ARROW)
    length = float(np.linalg.norm(tip - start))
    if length < 2 * w:
        return
    pen.line([tuple(start), tuple(tip)], fill=ARROW, width=w)
    along = (tip - start) / length
    side = np.array([-along[1], along[0]])
    head = min(5.0 * w, 0.5 * length)
    base = tip - head * along
    pen.polygon([tuple(tip), tuple(base + 0.6 * head * side), tuple(base - 0.6 * head * side)],
                fill=ARROW)


def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _gripper_badge(pen: ImageDraw.ImageDraw, command: float, w: int) -> None:
    is_open = command >= GRIPPER_OPEN_AT
    text = f"{'OPEN' if is_open else 'CLOSE'} {command:.2f}"
    font = _font(6 * w + 4)
    box = pen.textbbox((3 * w, 3 * w), text, font=font)
    pen.rectangle([box[0] - w, box[1] - w, box[2] + w, box[3] + w],
                  fill=OPEN if is_open else CLOSED)
    pen.text((3 * w, 3 * w), text, fill=(255, 255, 255), font=font)


def _onset(pen: ImageDraw.ImageDraw, facts: FrameFacts, w: int) -> None:
    size = facts.view.size
    n = max(1, facts.n_frames - 1)
    y0, y1 = size - 3 * w, size - 1
    pen.rectangle([0, y0, size - 1, y1], fill=(60, 60, 60))
    x_now = round(facts.t / n * (size - 1))
    x_onset = round(min(facts.onset_frame, n) / n * (size - 1))
    pen.rectangle([0, y0, x_now, y1], fill=(200, 200, 200))
    pen.rectangle([x_onset - w, y0 - 2 * w, x_onset + w, y1], fill=ONSET)
    if facts.t >= facts.onset_frame:
        pen.rectangle([0, 0, size - 1, y0 - 1], outline=ONSET, width=w)
        font = _font(6 * w + 4)
        text = f"onset {facts.onset_frame}"
        right = pen.textbbox((0, 0), text, font=font)[2]
        pen.text((size - right - 3 * w, 3 * w), text, fill=ONSET, font=font)
