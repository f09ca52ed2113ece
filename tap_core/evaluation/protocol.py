"""The evaluation protocol: which (model, task, scenario, seed) trials an evaluation runs.

Every model meets identical initial states: trial i of a (task, scenario) uses the same seed
for every model, so rows of different models are paired.

Seeds come from named, disjoint splits (SPLITS): every choice (steps, checkpoint, augmentation)
is made on `val`, reported numbers come from `test`. An evaluation without a split keeps the
old seeds (1000 + i, which earlier choices were tuned on) and its rows are stored "unsplit".
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from tap_core.errors import ConfigError
from tap_core.policies import spec as _spec
from tap_core.policies.spec import PolicyRef

EXPERT = _spec.EXPERT  # the scripted expert, evaluated like a model (the ceiling)


KEEP_VIDEOS = ("failures", "all", "none")


def _models_from_cli(specs: list[str]) -> dict[str, str]:
    return parse_models(specs)


# `--checkpoint tap=PATH bc=PATH expert`: EvalConfig.models from the command line
_CHECKPOINTS = tyro.constructors.PrimitiveConstructorSpec(
    nargs="*", metavar="NAME=PATH|PATH|expert", instance_from_str=_models_from_cli,
    is_instance=lambda value: isinstance(value, dict),
    str_from_instance=lambda models: [f"{k}={v}" for k, v in models.items()],
)


SIMPLER_TASKS = ("put_spoon_on_towel", "put_carrot_on_plate", "stack_green_on_yellow",
                 "put_eggplant_in_basket")


REAL_WORLD_TASKS = ("put_carrot_on_plate", "push_pumpkin_left")


PAPER_SCENARIOS = ("standard", "initial_state", "distractors", "background", "viewpoint")


# Seed ranges of the splits, [start, stop): disjoint, and clear of 1000-1999 (the unsplit
# default, on which the fixed choices of docs/results.md were made).
SPLITS: dict[str, range] = {"val": range(20000, 30000), "test": range(30000, 40000)}
UNSPLIT_SEED = 1000  # first seed of an evaluation without a split


@dataclass
class EvalConfig:
    """One evaluation run."""

    models: Annotated[dict[str, str], _CHECKPOINTS, tyro.conf.arg(name="checkpoint")]
    """model name -> checkpoint path, or "expert"; on the command line NAME=PATH, PATH (named
    after the checkpoint) or expert"""
    tasks: Annotated[Sequence[str], tyro.conf.arg(default=REAL_WORLD_TASKS)]
    """registered task names (command line default: the real-world tasks)"""
    scenarios: list[str] = field(default_factory=lambda: ["standard"])
    """SCENARIOS names, e.g. standard initial_state distractors background viewpoint"""
    trials: int = 20  # episodes per (model, task, scenario)
    workers: int = 2  # worker processes
    split: Literal["val", "test"] | None = None
    """seed split: val (20000-29999) for every choice, test (30000-39999) for reported numbers;
    unset: seeds 1000 + i, stored as unsplit"""
    seed: int | None = None
    """first seed: with --split an offset inside the split's range (default 0, so trial i
    uses split start + seed + i); without it the first seed itself (default 1000), which
    may not fall in a split's range"""
    store_url: Annotated[str | None, tyro.conf.arg(name="store")] = None
    """results store, an SQLAlchemy URL (default: the workspace's SQLite file)"""
    video_dir: str | None = None  # where videos and traces go (default: beside the store)
    keep_videos: Literal[KEEP_VIDEOS] = "failures"  # failures | all | none
    overrides: tyro.conf.Suppress[dict[str, dict]] = field(default_factory=dict)
    """scenario -> Perturbation edits (`tap evaluate --sweep` fills it)"""

    @property
    def n_trials(self) -> int:
        """Episodes the config asks for: models x tasks x scenarios x trials."""
        return len(self.models) * len(self.tasks) * len(self.scenarios) * self.trials

    def __post_init__(self) -> None:
        from tap_core.sim import SCENARIOS, SHARED_SCENE, TASKS  # heavy: mujoco

        if not self.models:
            raise ConfigError("give at least one checkpoint (or 'expert') to evaluate")
        unknown = [t for t in self.tasks if t not in TASKS and t not in SHARED_SCENE]
        if unknown or not self.tasks:
            raise ConfigError(f"unknown tasks {unknown}; registered: {sorted(TASKS)}, on the "
                              f"shared table (grounding): {sorted(SHARED_SCENE)}")
        bad = [s for s in self.scenarios if s not in SCENARIOS and s not in self.overrides]
        if bad or not self.scenarios:
            raise ConfigError(f"unknown scenarios {bad}; known: {sorted(SCENARIOS)}")
        if self.trials < 1 or self.workers < 1:
            raise ConfigError(f"trials and workers must be >= 1, got {self.trials}, "
                              f"{self.workers}")
        if self.keep_videos not in KEEP_VIDEOS:
            raise ConfigError(f"keep_videos must be one of {KEEP_VIDEOS}")
        self.seeds()  # the trials must fit inside the split's range
        for name, path in self.models.items():
            _check_model(name, PolicyRef.parse(path))

    def seeds(self) -> range:
        """The seeds of trials 0..trials-1 (the same for every model, task and scenario)."""
        if self.split is None:
            first = UNSPLIT_SEED if self.seed is None else self.seed
            seeds = range(first, first + self.trials)
            for name, r in SPLITS.items():
                if seeds.start < r.stop and r.start < seeds.stop:
                    raise ConfigError(f"seeds {seeds.start}-{seeds.stop - 1} overlap the "
                                      f"{name!r} split ({_span(r)}): evaluate them with "
                                      f"--split {name} (and --seed as an offset in it)")
            return seeds
        if self.split not in SPLITS:
            raise ConfigError(f"split {self.split!r} is not one of {', '.join(SPLITS)}")
        r, offset = SPLITS[self.split], 0 if self.seed is None else self.seed
        if offset < 0 or offset + self.trials > len(r):
            raise ConfigError(f"split {self.split!r} holds seeds {_span(r)}: --seed {offset} "
                              f"(an offset in it) with {self.trials} trials needs offsets "
                              f"{offset}-{offset + self.trials - 1}; allowed 0-{len(r) - 1}")
        return range(r.start + offset, r.start + offset + self.trials)


def _span(r: range) -> str:
    return f"{r.start}-{r.stop - 1}"


def split_of(seed: int) -> str | None:
    """The split whose range holds `seed` (None: unsplit)."""
    return next((name for name, r in SPLITS.items() if seed in r), None)


def refuse_test_selected(cfg: EvalConfig) -> None:
    """A `test` evaluation refuses any checkpoint whose sidecar says it was selected on test
    (`"selected_on": "test"`): its test number would not be a held-out measurement."""
    if cfg.split != "test":
        return
    # checkpoint imports torch: only test-split evaluations pay for it
    from tap_core.checkpoint import read_sidecar  # heavy: torch

    for name, path in cfg.models.items():
        weights = _native_checkpoint(path)
        if weights is None:
            continue
        selected = read_sidecar(weights).get("selected_on")
        if selected not in (None, *SPLITS):
            raise ConfigError(f"model {name!r}: the sidecar of {weights} has selected_on "
                              f"{selected!r}; allowed: {', '.join(SPLITS)} (or no such key)")
        if selected == "test":
            raise ConfigError(f"model {name!r}: checkpoint {weights} was selected on the test "
                              "split (its sidecar says selected_on: test), so its test number "
                              "would not be held out; select it on --split val and evaluate "
                              "that checkpoint on test")


def _native_checkpoint(path: str) -> str | None:
    """The safetensors file behind a native checkpoint or `tap:` spec (None otherwise)."""
    native = PolicyRef.parse(path).native_file
    return None if native is None else str(native)


@dataclass
class Job:
    """One evaluation episode."""

    model: str
    checkpoint: str
    task: str
    scenario: str
    trial: int
    seed: int
    perturbation: dict  # Perturbation fields (JSON-able), so a worker rebuilds it exactly
    uid: str


# ----------------------------------------------------------------------------- planning
def perturbation_for(cfg: EvalConfig, scenario: str, trial: int):
    from tap_core.sim import Perturbation, scenario_perturbation  # heavy: mujoco

    if scenario in cfg.overrides:
        return Perturbation(**cfg.overrides[scenario])
    return scenario_perturbation(scenario, trial)


def _check_model(name: str, ref: PolicyRef) -> None:
    if ref.is_expert:
        return
    if not ref.spec:
        if not ref.native_file.is_file():
            raise ConfigError(f"model {name!r}: no checkpoint at {ref.path}")
        return
    # the policies package is slow to import: only evaluations that name a spec pay for it
    from tap_core.policies import kinds  # heavy: torch

    if ref.kind not in kinds():
        raise ConfigError(f"model {name!r}: unknown policy kind {ref.kind!r} in {str(ref)!r}; "
                          f"allowed: {', '.join(kinds())}")
    if not ref.is_code and not ref.is_remote and not ref.files():
        raise ConfigError(f"model {name!r}: nothing at {ref.path} ({str(ref)!r})")


def checkpoint_stamp(path: str) -> float:
    """When what `path` names last changed (0 for the expert): a cache key for loaded agents."""
    return PolicyRef.parse(path).stamp()


def fingerprint(path: str) -> str:
    """What determines a policy's outcome, hashed (PolicyRef.fingerprint)."""
    return PolicyRef.parse(path).fingerprint()


def content_uid(*parts) -> str:
    """Results-store uid of a run: a hash of everything that determines its outcome."""
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:24]


def model_name(path: str | Path) -> str:
    """A checkpoint's default model name: its stem, or its folder's name for `final`."""
    p = Path(path)
    return p.parent.name if p.stem == "final" and p.parent.name else p.stem


def plan_jobs(cfg: EvalConfig) -> list[Job]:
    """Every episode of the protocol, with a uid that names what it measures."""
    jobs = []
    prints = {name: fingerprint(path) for name, path in cfg.models.items()}
    seeds = cfg.seeds()  # a split's seeds lie outside unsplit ones: the uid tells them apart
    for name, path in cfg.models.items():
        for task in cfg.tasks:
            for scenario in cfg.scenarios:
                for trial, seed in enumerate(seeds):
                    pert = asdict(perturbation_for(cfg, scenario, trial))
                    uid = content_uid(prints[name], task, scenario, trial, seed,
                                      sorted(pert.items()))
                    jobs.append(Job(name, path, task, scenario, trial, seed, pert, uid))
    return jobs


# ----------------------------------------------------------------------------- CLI
def parse_models(specs: list[str]) -> dict[str, str]:
    """`NAME=PATH`, `PATH` (named after the checkpoint), `expert`, or a policy spec
    `[NAME=]KIND:PATH` (e.g. `vla=qwen_fast:/models/tap-3b`). A NAME may carry a training
    seed's tag, `tap_stage2@seed1`, as `tap experiment --train-seeds` names its policies."""
    models: dict[str, str] = {}
    for spec in specs:
        named = re.match(r"^([\w.-]+(?:@seed\d+)?)=(.+)$", spec)  # seeded_name's tag allowed
        if spec == EXPERT:
            name, path = EXPERT, EXPERT
        elif named:
            name, path = named.groups()
        else:
            name, path = model_name(PolicyRef.parse(spec).target.rstrip("/")), spec
        if name in models:
            raise ConfigError(f"two models are named {name!r}; use NAME=PATH to tell them apart")
        ref = PolicyRef.parse(path)
        models[name] = path if ref.spec or ref.is_expert else str(ref.native_file)
    return models
