"""`tap bench` entry of the simulator: transitions, physics and rendering rates.

sim.transitions_per_s: one process, 5 Hz control, 128x128 RGB + segmentation per step,
scripted-expert actions with resets at the episode limit.
sim.physics_steps_per_s: physics substeps per second on the same scene.
sim.render_fps: observation frames (RGB + segmentation) per second.
sim.transitions_bound_per_s: the rate those two allow together
(1 / (substeps / physics rate + 1 / render rate)); the gap to transitions_per_s is the
controller, IK, contacts and Python overhead.
sim.transitions_per_cpu_s: transitions per second of this process's CPU time; on a machine
shared with other jobs it estimates the rate the process would reach on a free core.
sim.jitter_physics_ratio: physics substeps per second with TAP_PHYSICS_JITTER at 1e-9 over
those with it off, the two timed in turn on one scene (best of three each): what running the
tests as another machine costs the physics.
"""

from __future__ import annotations

import os
import time

import mujoco

from tap_core.bench import BenchOptions
from tap_core.sim import make_env, make_expert
from tap_core.sim.jitter import PhysicsStepper


def bench(args: BenchOptions) -> dict[str, float]:
    """Measure the simulator's rates (shorter with --quick)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    quick = bool(args.quick)
    n_steps = 150 if quick else 1000
    env = make_env("put_carrot_on_plate", seed=0)
    obs = env.reset()
    expert = make_expert(env)
    for _ in range(5):  # warm-up (GL context, caches)
        obs, _info = env.step(expert.act(obs))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_steps):
        obs, info = env.step(expert.act(obs))
        if info.done:
            obs = env.reset(seed=i)
            expert = make_expert(env)
    transitions = n_steps / (time.perf_counter() - t0)
    transitions_cpu = n_steps / (time.process_time() - c0)

    m, d = env.model, env.data
    n_phys = (20 if quick else 100) * env.n_substeps
    t0 = time.perf_counter()
    mujoco.mj_step(m, d, nstep=n_phys)
    physics = n_phys / (time.perf_counter() - t0)

    jitter = _jitter_ratio(m, d, n_phys)

    n_frames = 100 if quick else 500
    t0 = time.perf_counter()
    for _ in range(n_frames):
        env._observe()
    render = n_frames / (time.perf_counter() - t0)
    env.close()
    bound = 1.0 / (env.n_substeps / physics + 1.0 / render)
    return {
        "sim.transitions_per_s": transitions,
        "sim.transitions_per_cpu_s": transitions_cpu,
        "sim.physics_steps_per_s": physics,
        "sim.render_fps": render,
        "sim.transitions_bound_per_s": bound,
        "sim.jitter_physics_ratio": jitter,
    }


def _jitter_ratio(m: mujoco.MjModel, d: mujoco.MjData, n: int) -> float:
    steppers = {scale: PhysicsStepper(m, scale, 0) for scale in (0.0, 1e-9)}
    best = dict.fromkeys(steppers, float("inf"))
    for _ in range(3):
        for scale, stepper in steppers.items():
            t0 = time.perf_counter()
            stepper.step(d, n)
            best[scale] = min(best[scale], time.perf_counter() - t0)
    return best[0.0] / best[1e-9]
