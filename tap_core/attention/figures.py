"""Attention figures for papers and for looking: the frame | Stage 1 | Stage 2 (| BC) grid as
PNG (300 dpi), PDF or SVG, the region-mass chart, an attention-over-time MP4 (H.264) and a
Rerun recording (.rrd) with frames, maps, actions and the EE pose on one timeline."""

from __future__ import annotations

import re
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from tap_core.attention.gradcam import (
    AttentionConfig,
    attend,
    describe_attention,
    normalise_maps,
    percentile_scale,
)
from tap_core.attention.regions import region_masses
from tap_core.data.episode import Episode, list_episodes, read_episode
from tap_core.errors import AnalysisError, DataError
from tap_core.model import ACTION_NAMES, TapPolicy
from tap_core.plotting import CMAP, overlay
from tap_core.sim import CATEGORIES
from tap_core.video import mp4_bytes


@dataclass
class GridRow:
    """One row of the attention grid: a frame and one raw map per compared model."""

    label: str  # row title (episode and frame, or the domain)
    frame: np.ndarray  # (H, W, 3) uint8
    maps: list[np.ndarray]  # (H, W) raw maps, in the order of the grid's model columns


# ----------------------------------------------------------------------------- grid
def attention_grid(
    rows: Sequence[GridRow], models: Sequence[str], normalisation: str = "per_map",
    alpha: float = 0.6, cmap: str = CMAP, cell_inches: float = 1.6,
    config: AttentionConfig | None = None, instruction: str | None = None,
) -> Figure:
    """Rows of (frame | one overlay per model) with a colour bar per row, and a caption that
    records the method, layer, target and colour scale (`config`, default AttentionConfig())
    and the instruction the models were given, if any.

    'per_map' scales each map by its own maximum; 'shared' scales each model's column by that
    model's 99th percentile over the grid's frames (raw magnitudes of different models are
    not in comparable units)."""
    if not rows:
        raise AnalysisError("the attention grid needs at least one row")
    if any(len(r.maps) != len(models) for r in rows):
        raise AnalysisError(f"each row needs one map per model column ({len(models)})")
    scales = [percentile_scale([r.maps[j] for r in rows]) for j in range(len(models))]
    n_cols = len(models) + 1
    fig = Figure(figsize=(cell_inches * n_cols + 0.6, cell_inches * len(rows) + 0.7),
                 layout="constrained")
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for i, row in enumerate(rows):
        _grid_row(fig, axes[i], row, normalise_maps(row.maps, normalisation, scales), alpha,
                  cmap, normalisation)
    for j, title in enumerate(["frame", *models]):
        axes[0, j].set_title(title, fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    caption = describe_attention(config or AttentionConfig(), normalisation)
    if instruction:
        caption = f'Instruction: "{instruction}". {caption}'
    fig.supxlabel(textwrap.fill(caption, width=int(28 * cell_inches * n_cols)), fontsize=5)
    return fig


def _grid_row(fig: Figure, axes, row: GridRow, scaled: list[np.ndarray], alpha: float,
              cmap: str, normalisation: str) -> None:
    """One row: the frame, then each model's scaled map over it, and the row's colour bar."""
    axes[0].imshow(row.frame)
    axes[0].set_ylabel(row.label, fontsize=7)
    image = None
    for j, cam in enumerate(scaled, start=1):
        axes[j].imshow(row.frame)
        image = axes[j].imshow(cam, cmap=cmap, alpha=alpha * np.sqrt(cam), vmin=0.0, vmax=1.0)
    bar = fig.colorbar(image, ax=axes.tolist(), shrink=0.85, pad=0.01)
    bar.ax.tick_params(labelsize=6)
    bar.set_label(SCALE_LABELS[normalisation], fontsize=6)


SCALE_LABELS = {"per_map": "share of each map's max",
                "shared": "share of the model's p99 over the frames"}


CLAIM_REGIONS = ("gripper", "target")  # where the paper says Stage 1 and Stage 2 look


def region_mass_figure(summary: pd.DataFrame) -> Figure:
    """Left, the claim's regions as lift over chance (share / pixel share, log axis, 1 =
    chance), where a region of a few percent of the pixels is as legible as the table; right,
    the mean share of every category. Bootstrap 95% intervals; chance as black ticks."""
    if summary.empty:
        raise AnalysisError("no region masses to plot (no frame had a non-empty map)")
    fig = Figure(figsize=(10.0, 3.2), layout="constrained")
    lift_ax, share_ax = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2, 5]})
    models = list(dict.fromkeys(summary["model"]))
    _lift_panel(lift_ax, summary, models)
    _share_panel(share_ax, summary, models)
    return fig


def _bars_with_intervals(ax, table: pd.DataFrame, order: Sequence[str], models: list[str],
                         y: str, lo: str, hi: str) -> None:
    sns.barplot(table, x="category", y=y, hue="model", order=order, hue_order=models, ax=ax,
                errorbar=None)
    width = 0.8 / len(models)
    for k, model in enumerate(models):
        part = table[table["model"] == model].set_index("category").reindex(order)
        xs = np.arange(len(order)) - 0.4 + width * (k + 0.5)
        ax.errorbar(xs, part[y], yerr=[part[y] - part[lo], part[hi] - part[y]], fmt="none",
                    ecolor="0.2", capsize=2, lw=0.8)
    ax.set_xlabel("")


def _lift_panel(ax, summary: pd.DataFrame, models: list[str]) -> None:
    """Dots and intervals of share / chance per model over CLAIM_REGIONS, on a log axis."""
    part = summary[summary["category"].isin(CLAIM_REGIONS) & (summary["chance"] > 0)]
    colours = sns.color_palette(n_colors=len(models))
    width = 0.8 / len(models)
    for k, model in enumerate(models):
        rows = part[part["model"] == model].set_index("category").reindex(CLAIM_REGIONS)
        lift, lo, hi = (rows[c] / rows["chance"] for c in ("share", "lo", "hi"))
        xs = np.arange(len(CLAIM_REGIONS)) - 0.4 + width * (k + 0.5)
        ax.errorbar(xs, lift, yerr=[lift - lo, hi - lift], fmt="o", color=colours[k],
                    capsize=3, label=model)
        for x, v in zip(xs, lift, strict=True):
            if np.isfinite(v):
                ax.annotate(f"×{v:.1f}", (x, v), xytext=(4, 0), textcoords="offset points",
                            va="center", fontsize=8)
    ax.set_yscale("log", base=2)
    ax.yaxis.set_major_formatter(lambda v, _: f"×{v:g}")
    ax.axhline(1.0, color="black", lw=1.0, ls="--")
    ax.set_xticks(range(len(CLAIM_REGIONS)), CLAIM_REGIONS)
    ax.set_xlim(-0.6, len(CLAIM_REGIONS) - 0.4)
    ax.set_ylabel("share ÷ chance (1 = chance)")
    ax.set_title("the claim's regions", fontsize=10)  # the colours: the right panel's legend


def _share_panel(ax, summary: pd.DataFrame, models: list[str]) -> None:
    order = list(CATEGORIES)
    _bars_with_intervals(ax, summary, order, models, "share", "lo", "hi")
    chance = summary.drop_duplicates("category").set_index("category").reindex(order)["chance"]
    ax.scatter(np.arange(len(order)), chance, marker="_", s=300, color="black", zorder=3,
               label="chance (pixel share)")
    ax.set_ylabel("share of attention")
    ax.set_title("every region", fontsize=10)
    ax.legend(fontsize=8)


# ----------------------------------------------------------------------------- over time
def episode_maps(
    models: dict[str, TapPolicy], episode: Episode, *, instruction: str | None = None,
    config: AttentionConfig | None = None, kinds: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Maps (T, H, W) of every model on every frame that has a next frame."""
    frames = range(episode.num_steps)
    return {name: attend(p, episode, frames, instruction=instruction,
                                   kind=(kinds or {}).get(name), config=config)
            for name, p in models.items()}


def attention_video(
    frames: np.ndarray, maps: dict[str, np.ndarray], fps: float = 5.0, scale: int = 2,
    normalisation: str = "per_map",
) -> bytes:
    """MP4 (H.264, yuv420p) of frame | overlay per model, side by side over time
    (NORMALISATION_DEFINITIONS says what each colour scale means)."""
    if not maps:
        raise AnalysisError("the video needs the maps of at least one model")
    n = min(len(m) for m in maps.values())
    if n == 0 or len(frames) < n:
        raise AnalysisError(f"{len(frames)} frames for {n} maps")
    names = list(maps)
    stacks = [np.asarray(maps[k][:n]) for k in names]
    if normalisation == "shared":  # each model by its own 99th percentile over the episode
        stacks = normalise_maps(stacks, "shared")
    strips = []
    for t in range(n):
        cams = [s[t] for s in stacks]
        if normalisation != "shared":
            cams = normalise_maps(cams, normalisation)
        tiles = [np.asarray(frames[t])] + [overlay(np.asarray(frames[t]), c) for c in cams]
        strip = np.concatenate(tiles, axis=1).repeat(scale, 0).repeat(scale, 1)
        strips.append(_pad16(strip))
    return mp4_bytes(np.stack(strips), fps=fps)


def _pad16(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return np.pad(img, ((0, -h % 16), (0, -w % 16), (0, 0)))


def rerun_recording(
    episode: Episode, maps: dict[str, np.ndarray], application_id: str = "tap_attention",
) -> bytes:
    """A Rerun .rrd: frames, colourised maps, region masses, actions and the EE pose per step
    on the `step` timeline (and `time` in seconds). Open with `rerun file.rrd`."""
    import rerun as rr  # heavy: rerun

    rec = rr.RecordingStream(application_id)
    stream = rec.memory_recording()
    frames = np.asarray(episode.frames)
    scaled = dict(zip(maps, normalise_maps(list(maps.values()), "shared"), strict=True))
    seg = None if episode.seg is None else np.asarray(episode.seg)
    for t in range(min(len(m) for m in maps.values())):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t / episode.control_hz)
        rec.log("camera/frame", rr.Image(frames[t]))
        for name, cam in scaled.items():
            key = slug(name)
            rec.log(f"attention/{key}", rr.Image(overlay(frames[t], cam[t])))
            if seg is not None:
                masses = region_masses(maps[name][t], seg[t])[0]
                for cat, share in zip(CATEGORIES, masses, strict=True):
                    rec.log(f"region_mass/{key}/{cat}", rr.Scalars([float(share)]))
        for k, label in enumerate(ACTION_NAMES):
            rec.log(f"action/{label}", rr.Scalars([float(episode.actions[t, k])]))
        _log_ee(rec, episode.states[t])
    rec.flush()
    return stream.drain_as_bytes()


def slug(name: str) -> str:
    """An entity-path part from a model name ('Stage 1' -> 'stage_1')."""
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "model"


def _log_ee(rec, state: np.ndarray) -> None:
    """EE pose from the state vector (ee_pos (3), ee axis-angle (3), ...)."""
    import rerun as rr  # heavy: rerun

    if len(state) < 6:
        return
    pos, rotvec = np.asarray(state[:3], float), np.asarray(state[3:6], float)
    angle = float(np.linalg.norm(rotvec))
    axis = rotvec / angle if angle > 1e-9 else np.array([0.0, 0.0, 1.0])
    rec.log("world/ee", rr.Transform3D(translation=pos,
                                       rotation=rr.RotationAxisAngle(axis=axis, radians=angle)))
    rec.log("world/ee_position", rr.Points3D([pos], radii=0.005))
    for k, label in enumerate("xyz"):
        rec.log(f"ee/{label}", rr.Scalars([float(pos[k])]))


# ----------------------------------------------------------------------------- rows / CLI
def grid_rows(
    models: dict[str, TapPolicy], episodes: Sequence[tuple[str, Episode]],
    frames: Sequence[int] | None = None, *, config: AttentionConfig | None = None,
    instruction: str | None = None, kinds: dict[str, str] | None = None,
) -> list[GridRow]:
    """One grid row per (episode, frame); frames default to each episode's middle step."""
    rows = []
    for name, ep in episodes:
        idx = list(frames) if frames else [ep.num_steps // 2]
        per_model = [attend(p, ep, idx, instruction=instruction,
                                      kind=(kinds or {}).get(m), config=config)
                     for m, p in models.items()]
        for i, f in enumerate(idx):
            rows.append(GridRow(f"{name} t={f}", np.asarray(ep.frames[f]),
                                [maps[i] for maps in per_model]))
    return rows


def collect_episodes(paths: Sequence[str | Path]) -> list[tuple[str, Episode]]:
    """Episodes from episode folders or dataset roots, named by their folder."""
    found: list[Path] = []
    for p in map(Path, paths):
        found += [p] if (p / "meta.json").is_file() else list_episodes(p)
    if not found:
        raise DataError(f"no episodes found under {', '.join(map(str, paths))}")
    return [(p.name, read_episode(p)) for p in found]


def deletion_figure(curves: dict[str, pd.DataFrame]) -> Figure:
    """Deletion curves (sanity.deletion_curve) of several models: the action change when the
    top-k% attended pixels are blanked (solid) against as many random pixels (dashed), one
    colour per model, the legend under the axes so that long titles are not cut."""
    if not curves:
        raise AnalysisError("no deletion curve to plot")
    fig = Figure(figsize=(6.4, 3.0 + 0.25 * len(curves)), layout="constrained")
    ax = fig.subplots()
    for k, (title, curve) in enumerate(curves.items()):
        x = 100 * curve["fraction"].to_numpy()
        ax.plot(x, curve["attended"], "-o", color=f"C{k}", ms=3, label=f"{title}: attended")
        ax.plot(x, curve["random"], "--", color=f"C{k}", label=f"{title}: random")
    ax.set_xlabel("pixels blanked (%)")
    ax.set_ylabel("action change (normalised)")
    ax.grid(alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=2,
               fontsize=8, frameon=False)
    return fig
