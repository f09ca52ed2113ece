"""torch.compile against eager for one training step of the default TapPolicy (Stage 1, batch
64, fused AdamW, 1 thread as the side-by-side Stage 2 / BC processes run), interleaved in one
process (eager, compiled, eager, ...) so machine load hits both alike:

    python scripts/compile_bench.py [default|max-autotune-no-cudagraphs]
"""

import sys
import time

import torch
from torch.nn.functional import mse_loss

from tap_core.model import TapConfig, TapPolicy

BATCH, STEPS, ROUNDS = 64, 5, 3


def stepper(model, policy, optimizer, batch):
    obs, nxt, act = batch

    def step() -> float:
        loss = mse_loss(model(obs, next_obs=nxt), act)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        optimizer.step()
        return loss.item()

    return step


def fresh(batch, compile_mode: str | None):
    torch.manual_seed(0)
    policy = TapPolicy(TapConfig())
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3, fused=True)
    model = policy if compile_mode is None else torch.compile(
        policy, mode=None if compile_mode == "default" else compile_mode)
    return stepper(model, policy, optimizer, batch)


def main(mode: str) -> None:
    torch.set_num_threads(1)
    size = TapConfig().image_size
    batch = (torch.rand(BATCH, 3, size, size), torch.rand(BATCH, 3, size, size),
             torch.rand(BATCH, 7))
    eager, compiled = fresh(batch, None), fresh(batch, mode)
    t = time.perf_counter()
    compiled()
    compiled()
    print(f"compile + 2 steps: {time.perf_counter() - t:.1f} s", flush=True)
    eager()
    eager()
    rates = {"eager": [], "compiled": []}
    for _ in range(ROUNDS):
        for name, step in (("eager", eager), ("compiled", compiled)):
            t = time.perf_counter()
            for _ in range(STEPS):
                step()
            rates[name].append(STEPS * BATCH / (time.perf_counter() - t))
    print({k: [round(x) for x in v] for k, v in rates.items()})
    print(f"ratio compiled / eager: {sum(rates['compiled']) / sum(rates['eager']):.3f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "default")
