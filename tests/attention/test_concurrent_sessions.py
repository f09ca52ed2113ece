"""Eight sessions of one server share a cached policy (st.cache_resource): half draw Grad-CAM
maps while the others roll it out. Captum hooks the shared layer and a hook fires on every
thread's forward, so without the model's lock (`tap_core.policies.exclusive`) one session's
attribution saw another's activations ("The differentiated Tensor ... not used in the graph").
Every session must finish with the maps a lone session draws."""

from __future__ import annotations

import threading

import numpy as np
import torch

from tap_core.attention.gradcam import gradcam
from tap_core.model import Stage, TapConfig, TapPolicy
from tap_core.policies import NativePolicy, attribution

SMALL = TapConfig(image_size=64, encoder_channels=(8, 8), feature_channels=8, token_grid=4,
                  d_model=16, n_heads=2, head_hidden=16, vocab_size=32, max_words=8)
TEXT = "put the carrot on the plate"
SESSIONS, ROUNDS = 8, 10


def test_eight_sessions_on_one_cached_policy_all_finish_with_the_right_maps() -> None:
    torch.manual_seed(0)
    model = TapPolicy(SMALL)
    model.stage = Stage.BEHAVIOR_CLONING
    shared = NativePolicy(model)
    frames = np.random.default_rng(0).integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)
    texts = [TEXT] * len(frames)
    alone = {"native": gradcam(model, frames, instruction=TEXT),
             "interface": attribution.gradcam(shared, frames, instruction=texts),
             "actions": shared.predict(frames, instruction=texts)}
    got: dict[int, list] = {i: [] for i in range(SESSIONS)}
    errors: list[str] = []
    start = threading.Barrier(SESSIONS)

    def session(i: int) -> None:
        start.wait()
        try:
            for _ in range(ROUNDS):
                if i % 4 == 0:
                    got[i].append(("native", gradcam(model, frames, instruction=TEXT)))
                elif i % 4 == 1:
                    got[i].append(("interface",
                                   attribution.gradcam(shared, frames, instruction=texts)))
                else:
                    got[i].append(("actions", shared.predict(frames, instruction=texts)))
        except Exception as err:  # noqa: BLE001 - the test reports every session's failure
            errors.append(f"session {i}: {err!r}")

    threads = [threading.Thread(target=session, args=(i,)) for i in range(SESSIONS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert errors == []
    assert all(len(v) == ROUNDS for v in got.values())
    for results in got.values():
        for kind, value in results:
            np.testing.assert_allclose(value, alone[kind], rtol=1e-5, atol=1e-7)
    assert model.training is False  # the mode the sessions found is the mode they left
