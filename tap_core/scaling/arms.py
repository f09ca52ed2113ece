"""The arms of the training-seed comparison: their names on the page, an arm's across-seed
mean drawn as a bar beside its seeds, and which of two arms is ahead (`seeds`, `demo_curve`
and `grounding` all tell arms apart this one way)."""

from __future__ import annotations

from tap_core.evaluation.tables import BC, PHI_ONLY, TAP

ARMS = {TAP: "TAP (Stage 2)", BC: "Standard BC", PHI_ONLY: "TAP, Stage 1's φ only"}


def bar_with_seeds(ax, x: float, mean: float, low: float, high: float, seeds: list[float],
                   colour: str) -> None:
    """An arm's across-seed mean as a bar with its interval, and its seeds as dots beside."""
    ax.bar(x, mean, width=0.55, alpha=0.35, color=colour)
    ax.errorbar(x, mean, yerr=[[mean - low], [high - mean]], color="black", capsize=4, lw=1)
    offsets = [0.12 * (i - (len(seeds) - 1) / 2) for i in range(len(seeds))]
    ax.scatter([x + o for o in offsets], seeds, color=colour, zorder=3, s=18)


def leader(rows: dict, a: str, b: str) -> str | None:
    """The label of whichever of arms `a` and `b` is ahead where their intervals (rows by
    arm) do not overlap; None where they do (bounds that touch overlap)."""
    ra, rb = rows[a], rows[b]
    if ra["ci_low"] <= rb["ci_high"] and rb["ci_low"] <= ra["ci_high"]:
        return None
    return ARMS[a if ra["mean"] > rb["mean"] else b]

