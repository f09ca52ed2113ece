"""How a replay is rendered and why one is refused: its size, its cameras, the errors."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tap_core.errors import AnalysisError
from tap_core.sim.views import CAMERAS

DEFAULT_SIZE = 384
MIN_SIZE, MAX_SIZE = 128, 768
Progress = Callable[[int, int], None]


class ReplayError(AnalysisError):
    """A stored episode cannot be shown as a replay (the stored video is the fallback)."""


class NotReplayable(ReplayError):
    """The episode has no simulator behind it (imported video) or lacks what a replay needs
    (trace, checkpoint, perturbation)."""


class ReplayMismatch(ReplayError):
    """The replay departed from the stored trace: the checkpoint or the physics changed."""


def check_size(size: int) -> int:
    """The replay size, validated: an even number of pixels in [128, 768]."""
    try:
        value = int(size)
    except (TypeError, ValueError) as err:
        raise ReplayError(f"replay size {size!r} is not a number of pixels: give an even number in "
                          f"[{MIN_SIZE}, {MAX_SIZE}]") from err
    if value != size or not MIN_SIZE <= value <= MAX_SIZE or value % 2:
        raise ReplayError(f"replay size {size!r} must be an even number of pixels in "
                          f"[{MIN_SIZE}, {MAX_SIZE}] (default {DEFAULT_SIZE})")
    return value


@dataclass
class ReplayConfig:
    """How one replay is rendered and checked."""

    size: int = DEFAULT_SIZE  # square frames, pixels (even, 128-768)
    cameras: tuple[str, ...] = CAMERAS  # the policy camera and/or the close-up
    segmentation: bool = True  # also render segmentation (the target-outline overlay)
    agreement: bool = True  # also run the policy on the restored frames against the stored actions

    def __post_init__(self) -> None:
        self.size = check_size(self.size)
        self.cameras = tuple(self.cameras)
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad or not self.cameras:
            raise ReplayError(f"unknown cameras {bad}; choose from {', '.join(CAMERAS)}")

