"""The resume state of a training run: model and optimiser at a step, written atomically beside
the run's checkpoints, and what a resume restores from it (tap train --resume; the experiment's
retried training tasks)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from tap_core.errors import DataError
from tap_core.model import TapPolicy


def resume_paths(out: Path) -> tuple[Path, Path]:
    return out / "resume.safetensors", out / "resume.json"


def save_resume(out: Path, policy: TapPolicy, optimizer, step: int, losses: list[float]) -> None:
    """Model + optimiser state at `step`, atomically (temporary files, then rename)."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    opt_state = optimizer.state_dict()
    for idx, state in opt_state["state"].items():
        for key, value in state.items():
            tensors[f"opt.{idx}.{key}"] = torch.as_tensor(value).detach().cpu().contiguous()
    weights, meta = resume_paths(out)
    tmp_w, tmp_m = out / ".resume.safetensors.tmp", out / ".resume.json.tmp"
    save_file(tensors, str(tmp_w))
    tmp_m.write_text(json.dumps({
        "step": step, "param_groups": opt_state["param_groups"], "recent_losses": losses,
    }))
    os.replace(tmp_w, weights)
    os.replace(tmp_m, meta)


def resumed_step(out: Path) -> int:
    """The step the resume state in `out` holds; 0 without a readable one."""
    try:
        return int(json.loads(resume_paths(Path(out))[1].read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def load_resume(out: Path, policy: TapPolicy, optimizer) -> int:
    """Restore model and optimiser; returns the step to continue from."""
    weights, meta_path = resume_paths(out)
    if not (weights.is_file() and meta_path.is_file()):
        raise DataError(f"--resume: no resume state in {out} (expected {weights.name})")
    tensors = load_file(str(weights))
    meta = json.loads(meta_path.read_text())
    policy.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith("opt."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    for group in optimizer.param_groups:  # moments in their parameter's memory layout (saved
        for param in group["params"]:  # contiguous; phi's weights are channels-last)
            moments = optimizer.state[param]
            for name, value in moments.items():
                if value.shape == param.shape and value.stride() != param.stride():
                    moments[name] = torch.empty_like(param).copy_(value)
    return int(meta["step"])


def metrics_until(out: Path, step: int) -> None:
    """Drop metrics lines after `step` (written by a run stopped before its resume state of
    that step): the resumed run writes them again, once."""
    path = out / "metrics.jsonl"
    if not path.is_file():
        return
    lines = path.read_text().splitlines()
    kept = [line for line in lines if json.loads(line).get("step", 0) <= step]
    if len(kept) != len(lines):
        path.write_text("".join(line + "\n" for line in kept))
