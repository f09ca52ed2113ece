"""torch.compile against eager for one training step of the default TapPolicy (Stage 1, batch
64, fused AdamW, 1 thread as the side-by-side Stage 2 / BC processes run), interleaved in one
process (eager, compiled, eager, ...) so machine load hits both alike:

    python scripts/compile_bench.py [default|max-autotune-no-cudagraphs]
"""
import time, torch, sys
from tap_core.model import TapConfig, TapPolicy
torch.set_num_threads(1)
torch.manual_seed(0)
b = 64
def make():
    torch.manual_seed(0)
    p = TapPolicy(TapConfig()); o = torch.optim.AdamW(p.parameters(), lr=1e-3, fused=True)
    return p, o
obs, nxt, act = torch.rand(b, 3, 128, 128), torch.rand(b, 3, 128, 128), torch.rand(b, 7)
def stepper(model, p, o):
    def step():
        loss = torch.nn.functional.mse_loss(model(obs, next_obs=nxt), act)
        o.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(p.parameters(), 1.0); o.step()
        return loss.item()
    return step
pe, oe = make(); eager = stepper(pe, pe, oe)
pc, oc = make()
mode = sys.argv[1] if len(sys.argv) > 1 else "default"
cm = torch.compile(pc, mode=None if mode == "default" else mode)
comp = stepper(cm, pc, oc)
t = time.perf_counter(); comp(); comp(); print("compile+2 steps", round(time.perf_counter() - t, 1), "s", flush=True)
eager(); eager()
res = {"eager": [], "compiled": []}
for r in range(3):
    for name, f in (("eager", eager), ("compiled", comp)):
        t = time.perf_counter()
        for _ in range(5): f()
        res[name].append(5 * b / (time.perf_counter() - t))
print({k: [round(x) for x in v] for k, v in res.items()})
print("ratio", round(sum(res["compiled"]) / sum(res["eager"]), 3))
