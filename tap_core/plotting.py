"""Plotting helpers shared by every figure: colour maps, overlays, and figure bytes for export."""

from __future__ import annotations

import io

import matplotlib
import numpy as np
from matplotlib.colorbar import ColorbarBase
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from tap_core.errors import AnalysisError

FORMATS = {"png": "image/png", "pdf": "application/pdf", "svg": "image/svg+xml"}


DPI = 300


CMAP = "jet"


# ----------------------------------------------------------------------------- images
def colorize(cam: np.ndarray, cmap: str = CMAP) -> np.ndarray:
    """A map already scaled to [0, 1] as an (H, W, 3) uint8 colour image."""
    rgb = matplotlib.colormaps[cmap](np.clip(cam, 0.0, 1.0))[..., :3]
    return (rgb * 255).astype(np.uint8)


def overlay(frame: np.ndarray, cam: np.ndarray, alpha: float = 0.6, cmap: str = CMAP) -> np.ndarray:
    """The frame blended with a [0, 1]-scaled map (uint8, frame-shaped); the blend weight grows
    with the map, so unattended pixels keep the frame's own colours."""
    if frame.shape[:2] != cam.shape:
        raise AnalysisError(f"map {cam.shape} does not match frame {frame.shape[:2]}")
    weight = alpha * np.sqrt(np.clip(cam, 0.0, 1.0))[..., None]
    mixed = (1.0 - weight) * frame.astype(np.float32) + weight * colorize(cam, cmap)
    return mixed.clip(0, 255).astype(np.uint8)


def percent_axes(ax, xlabel: str, ylabel: str, title: str, top: float = 102.0) -> None:
    """Label a success-% axes the way the comparison figures do: y from -2 to `top`, a grid."""
    ax.set_ylim(-2, top)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)


def figure_bytes(fig: Figure, fmt: str, dpi: int = DPI, description: str | None = None) -> bytes:
    """The figure encoded as PNG (at `dpi`), PDF or SVG; `description` (what it shows) goes
    into the file's own metadata (PNG and SVG Description, PDF Subject)."""
    if fmt not in FORMATS:
        raise AnalysisError(f"unknown figure format {fmt!r}; allowed: {', '.join(FORMATS)}")
    buf = io.BytesIO()
    metadata = None if description is None else {"pdf": {"Subject": description}}.get(
        fmt, {"Description": description})
    fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight", metadata=metadata)
    return buf.getvalue()


def colour_bar(vmax: float, label: str) -> bytes:
    """A small horizontal colour bar PNG for attention overlays (0 to vmax, labelled)."""
    fig = Figure(figsize=(4.0, 0.45), layout="constrained")
    ax = fig.subplots()
    ColorbarBase(ax, cmap=CMAP, norm=Normalize(0.0, vmax or 1.0), orientation="horizontal")
    ax.set_xlabel(label, fontsize=7)
    ax.tick_params(labelsize=6)
    return figure_bytes(fig, "png", dpi=110)
