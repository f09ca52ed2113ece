"""The paper's failure taxonomy: execution failures (right object and sub-task, failed contact)
versus semantic failures (smooth execution toward the wrong goal), with a subtype list whose
descriptions double as help text in the labelling page. The order of `CHOICES` is the fixed
button order (and number key) of the page."""

from __future__ import annotations

from dataclasses import dataclass

from tap_core.errors import LabelStoreError

CATEGORIES = ("execution", "semantic", "unclear")

# the paper's split of failures (Sec. failure analysis): about 25% execution, 75% semantic
PAPER_SHARES = {"execution": 0.25, "semantic": 0.75}


@dataclass(frozen=True)
class Choice:
    """One button of the labelling page: a category, an optional subtype and its help text."""

    category: str  # one of CATEGORIES
    subtype: str | None  # None only for "unclear"
    description: str  # shown as help text
    key: str  # keyboard shortcut shown as a hint

    @property
    def name(self) -> str:
        """Readable subtype, e.g. "pre-grasp misalignment" ("unclear" for unclear)."""
        if not self.subtype:
            return "unclear"
        return self.subtype.replace("pre_grasp", "pre-grasp").replace("_", " ")

    @property
    def title(self) -> str:
        """Key and label, e.g. "1 execution / slip"."""
        return (
            f"{self.key} {self.category} / {self.name}" if self.subtype else f"{self.key} unclear"
        )


CHOICES: tuple[Choice, ...] = (
    Choice(
        "execution", "slip", "Grasped the right object, then it slipped out of the fingers.", "1"
    ),
    Choice(
        "execution",
        "pre_grasp_misalignment",
        "Reached the right object but the gripper was offset or rotated so the fingers missed it.",
        "2",
    ),
    Choice(
        "execution",
        "depth_misjudgement",
        "Closed the gripper too high above or pressed too low onto the right object.",
        "3",
    ),
    Choice(
        "execution",
        "poor_contact",
        "Touched the right object with one finger or an unstable contact; no firm grasp/push.",
        "4",
    ),
    Choice(
        "execution",
        "dropped_in_transport",
        "Held the right object, then lost it on the way to the goal.",
        "5",
    ),
    Choice(
        "semantic",
        "wrong_object",
        "Smoothly grasped or moved another object (a distractor or the goal) instead.",
        "6",
    ),
    Choice(
        "semantic",
        "wrong_direction",
        "Moved the right object toward the wrong place or in the wrong direction.",
        "7",
    ),
    Choice("semantic", "freezing", "The arm stopped moving before the task was done.", "8"),
    Choice(
        "semantic",
        "repetitive_looping",
        "The arm revisited the same poses again and again without progress.",
        "9",
    ),
    Choice(
        "semantic",
        "instruction_ignored",
        "Moved purposefully but did not pursue the instructed task at all.",
        "0",
    ),
    Choice("unclear", None, "Cannot tell from the video and traces; needs a second look.", "U"),
)

SUBTYPES: dict[str, tuple[str, ...]] = {
    cat: tuple(c.subtype for c in CHOICES if c.category == cat and c.subtype) for cat in CATEGORIES
}


CATEGORY_DESCRIPTIONS = {
    "execution": "Right object, right sub-task, but the physical interaction failed.",
    "semantic": "Smooth execution toward the wrong goal.",
    "unclear": "Cannot tell from the video and traces.",
}


def describe(category: str, subtype: str | None = None) -> str:
    """Help text of a category, or of a (category, subtype) pair."""
    validate(category, subtype)
    if subtype is None:
        return CATEGORY_DESCRIPTIONS[category]
    return next(c.description for c in CHOICES if c.subtype == subtype)


def validate(category: str, subtype: str | None) -> None:
    """Refuse a category or subtype outside the taxonomy, naming what is allowed."""
    if category not in CATEGORIES:
        raise LabelStoreError(f"category {category!r} is not one of {', '.join(CATEGORIES)}")
    if subtype is not None and subtype not in SUBTYPES[category]:
        allowed = ", ".join(SUBTYPES[category]) or "none (leave it empty)"
        raise LabelStoreError(
            f"subtype {subtype!r} is not a {category} subtype; allowed: {allowed}"
        )
