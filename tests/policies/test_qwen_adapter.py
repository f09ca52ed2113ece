"""The Qwen2.5-VL FAST adapter on a tiny, randomly initialised model saved to a temporary
folder and loaded back offline (local_files_only; HF_HUB_OFFLINE set)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from tap_core.errors import AnalysisError, CheckpointError, ConfigError
from tap_core.policies import EITHER, Policy, QwenFastPolicy, discover, load_policy
from tap_core.policies.attribution import capture, gradcam
from tap_core.policies.qwen import ACTION_TOKEN_MIN
from tap_core.policies.tiny import tiny_norm_stats, write_tiny_qwen

TEXT = ["put the carrot on the plate", "push the pumpkin to the left"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_tiny_qwen(tmp_path_factory.mktemp("vla") / "tap-tiny", seed=0)


@pytest.fixture(scope="module")
def policy(folder):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_OFFLINE", "1")
        return load_policy(f"qwen_fast:{folder}?name=tiny")


def frames(n: int = 2, size: int = 224, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_loads_as_a_policy(policy, folder):
    assert isinstance(policy, QwenFastPolicy) and isinstance(policy, Policy)
    assert policy.name == "tiny" and policy.conditioning == EITHER
    assert policy.input_size == (224, 224) and policy.tokens_per_image == 64
    assert discover(folder.parent) == [("tap-tiny", "qwen_fast:tap-tiny")]


def test_prompts_follow_the_authors(policy):
    s1 = policy.prompt_ids("next_obs")
    s2 = policy.prompt_ids("instruction", TEXT[0])
    tail = policy.tokenizer("<|im_end|>\n<|im_start|>assistant\n",
                            add_special_tokens=False)["input_ids"]
    for ids, n_img in ((s1, 2), (s2, 1)):
        assert ids.count(151655) == 64 * n_img  # one <|image_pad|> per merged token
        assert ids.count(151652) == n_img and ids.count(151653) == n_img
        assert ids[-len(tail):] == tail  # the generation prompt
    # Stage 1: the two images directly followed by the (empty) text and the turn's end
    assert policy.tokenizer.decode(s1[s1.index(151653, s1.index(151653) + 1) + 1:]) == \
        policy.tokenizer.decode(tail)
    assert policy.tokenizer.decode(s2).count(TEXT[0]) == 1


def test_pixel_values_equal_the_qwen_image_processor(policy, folder):
    from transformers import Qwen2VLImageProcessorPil

    rgb = frames(2)
    ref = Qwen2VLImageProcessorPil.from_pretrained(folder, local_files_only=True)(
        list(rgb), return_tensors="pt")
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0
    pv, grid = policy.preprocess.pixel_values(x)
    assert torch.equal(grid, ref["image_grid_thw"])
    torch.testing.assert_close(pv, ref["pixel_values"], rtol=1e-5, atol=1e-5)


def test_predict_shapes_ranges_and_batching(policy):
    q01, q99 = np.array(tiny_norm_stats()["bridge_orig"]["action"]["q01"]), \
        np.array(tiny_norm_stats()["bridge_orig"]["action"]["q99"])
    rgb, nxt = frames(2), frames(2, seed=1)
    s1 = policy.predict(rgb, next_obs=nxt)
    s2 = policy.predict(rgb, instruction=TEXT)
    for out in (s1, s2):
        assert out.shape == (2, 7) and out.dtype == np.float32
        assert (out >= q01 - 1e-6).all() and (out <= q99 + 1e-6).all()
    assert policy.decode_failures == 0  # constrained decoding always spells 7 coefficients
    # left-padded batches give each row what it gets alone
    np.testing.assert_allclose(s2[1:], policy.predict(rgb[1:], instruction=TEXT[1:]), atol=1e-6)
    np.testing.assert_allclose(s1[:1], policy.predict(rgb[:1], next_obs=nxt[:1]), atol=1e-6)
    # other frame sizes are resized to 224
    assert policy.predict(frames(1, 128), instruction=TEXT[:1]).shape == (1, 7)
    assert policy.predict_chunk(rgb, instruction=TEXT).shape == (2, 1, 7)


def test_known_tokens_decode_to_a_known_action(policy):
    want = np.array([0.3, -0.2, 0.0, 0.1, -0.5, 0.7, 1.0])
    fast = policy.fast
    ids = [fast.bpe.encode(chr(c)).ids[0] for c in np.round(want * 10).astype(int) - fast.min_token]
    norm = policy.decode_tokens([ids])
    np.testing.assert_allclose(norm, want[None, None], atol=1e-12)
    q = tiny_norm_stats()["bridge_orig"]["action"]
    env = policy.unnormalize(norm)[0, 0]
    np.testing.assert_allclose(env, 0.5 * (want + 1) * (np.array(q["q99"]) - q["q01"]) + q["q01"])
    assert env[6] == pytest.approx(1.0)  # gripper +1 -> fully open (Bridge: 1 = open)


def test_teacher_forcing_reproduces_the_greedy_tokens(policy):
    spec = policy.attribution()
    x, goal = spec.inputs(frames(2), instruction=TEXT)
    seqs = [p + [ACTION_TOKEN_MIN + t for t in g] for p, g in zip(goal.prompts, goal.tokens,
                                                                   strict=True)]
    with torch.no_grad():
        logits = policy.model(**policy.model_inputs(x, goal.next_x, seqs)).logits
    for i, g in enumerate(goal.tokens):
        assert len(g) >= 1
        first = logits.shape[1] - len(g) - 1
        for j, tok in enumerate(g):
            row = logits[i, first + j, ACTION_TOKEN_MIN:ACTION_TOKEN_MIN + policy.n_action]
            row = row.masked_fill(~goal.valid[i][j], float("-inf"))
            assert int(row.argmax()) == tok
    with torch.no_grad():
        soft = spec.forward(x, goal)
    np.testing.assert_allclose(goal.base.numpy(), policy.decode_tokens(goal.tokens)[:, 0],
                               atol=1e-6)
    assert soft.shape == (2, 7) and torch.isfinite(soft).all()


def test_blanking_one_block_changes_only_its_token(policy):
    """With the vision tower's attention outputs zeroed, tokens cannot mix, so the hooked
    output's row k must be the 28 x 28 block at (k // 8, k % 8), for both images of Stage 1."""
    visual = policy.model.model.visual
    saved = {}
    for i, blk in enumerate(visual.blocks):
        for n, p in blk.attn.proj.named_parameters():
            saved[(i, n)] = p.detach().clone()
            p.data.zero_()
    spec = policy.attribution()
    try:
        rgb, nxt = frames(1), frames(1, seed=1)
        blanked = rgb.copy()
        r, c = 2, 5
        blanked[0, 28 * r:28 * r + 28, 28 * c:28 * c + 28] = 0
        outs = []
        for img in (rgb, blanked):
            x, goal = spec.inputs(img, next_obs=nxt)
            with capture(spec) as seen, torch.no_grad():
                spec.forward(x, goal)
            outs.append(seen[0])
        assert outs[0].shape == (128, 64)  # 2 images x 64 merged tokens, out_hidden_size 64
        changed = (outs[0] - outs[1]).abs().amax(dim=1) > 1e-6
        assert changed.nonzero().flatten().tolist() == [8 * r + c]
        grids = [spec.to_grid(o, 1) for o in outs]
        assert grids[0].shape == (1, 64, 8, 8)
        diff = (grids[0] - grids[1]).abs().amax(dim=1)[0]
        assert diff.nonzero().tolist() == [[r, c]]
    finally:
        for i, blk in enumerate(visual.blocks):
            for n, p in blk.attn.proj.named_parameters():
                p.data.copy_(saved[(i, n)])


@pytest.mark.parametrize("size, goal_kind", [(224, "next_obs"), (112, "instruction")])
def test_qwen_gradcam_maps_are_frame_shaped_finite_and_non_negative(policy, size, goal_kind):
    rgb = frames(2, size)
    goal = {"next_obs": frames(2, size, seed=1)} if goal_kind == "next_obs" else \
        {"instruction": TEXT}
    maps = gradcam(policy, rgb, **goal)
    assert maps.shape == (2, size, size) and maps.dtype == np.float32
    assert np.isfinite(maps).all() and (maps >= 0).all() and maps.max() > 0
    env = gradcam(policy, rgb[:1], target="gripper", action_space="env",
                  **{k: v[:1] for k, v in goal.items()})
    assert env.shape == (1, size, size) and (env >= 0).all()


def test_attribution_and_loading_errors(policy, folder, tmp_path):
    with pytest.raises(AnalysisError, match="visual"):
        policy.attribution("merger")
    with pytest.raises(CheckpointError, match="qwen2_5_vl"):
        load_policy(f"qwen_fast:{tmp_path}")
    with pytest.raises(ConfigError, match="allowed: bridge_orig"):
        load_policy(f"qwen_fast:{folder}?unnorm_key=fractal")
    with pytest.raises(ConfigError, match="integer"):
        load_policy(f"qwen_fast:{folder}?size=big")
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "norm_stats.json"):
        shutil.copy(folder / name, bare / name)
    with pytest.raises(ConfigError, match="no FAST tokenizer"):
        load_policy(f"qwen_fast:{bare}")
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["model_type"] == "qwen2_5_vl"


def test_the_qwen_bench_reports_positive_latency_gradcam_time_and_flops(folder):
    from tap_core.bench.adapters import bench_qwen_tiny

    out = bench_qwen_tiny(rounds=1, folder=folder)
    for key in ("adapter.qwen_tiny_ms_per_action", "adapter.qwen_tiny_gradcam_ms",
                "adapter.qwen_tiny_flops_per_action"):
        assert out[key] > 0
    assert out["adapter.qwen_tiny_flops_per_action"] == pytest.approx(
        out["adapter.qwen_tiny_prefill_flops"] + out["adapter.qwen_tiny_decode_flops"])


def test_sanity_checks_run_on_the_vla_and_put_every_weight_back(policy):
    from tap_core.attention.sanity import deletion_curve, parameter_randomisation

    rgb = frames(2, 128)
    before = {k: v.clone() for k, v in policy.model.state_dict().items()}
    actions = policy.predict(rgb, instruction=TEXT)
    table = parameter_randomisation(policy, rgb, instruction=TEXT)
    assert list(table["randomised"])[0] == "lm_head" and len(table) == 5
    assert table["randomised"].iloc[-1].endswith("visual.patch_embed")
    assert (table["frames"] == 2).all()
    # a weight-independent map would keep a rank correlation of 1 under every randomisation
    assert (table["rank_correlation"].dropna() < 0.99).all()
    after = policy.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    np.testing.assert_array_equal(policy.predict(rgb, instruction=TEXT), actions)
    cams = gradcam(policy, rgb, instruction=TEXT)  # (2, 128, 128): the camera frame's size
    curve = deletion_curve(policy, rgb, cams, instruction=TEXT, fractions=(0.0, 0.2, 0.5),
                           random_draws=2)
    assert list(curve["fraction"]) == [0.0, 0.2, 0.5]
    assert curve.loc[0, "attended"] == 0.0 and curve.loc[0, "random"] == 0.0
    assert (curve[["attended", "random"]].iloc[1:] > 0).all().all()
    with pytest.raises(AnalysisError, match="do not match"):
        deletion_curve(policy, rgb, cams[:1], instruction=TEXT)


def test_a_plain_callable_has_no_sanity_checks():
    from tap_core.attention.sanity import parameter_randomisation
    from tap_core.policies import AttributionUnavailable

    user = load_policy("callable:tests.evaluation.user_policy:load@0.01")
    with pytest.raises(AttributionUnavailable, match="names no layer"):
        parameter_randomisation(user, frames(1, 128), instruction=TEXT[:1])


def test_a_device_this_machine_lacks_or_pickled_weights_are_named_errors(tmp_path, monkeypatch):
    import shutil

    from tap_core.errors import CheckpointError, ConfigError
    from tap_core.policies import load_policy
    from tap_core.policies.tiny import write_tiny_qwen

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = write_tiny_qwen(tmp_path / "tiny")
    with pytest.raises(ConfigError, match="device 'cuda:99' is not one this machine has"):
        load_policy(f"qwen_fast:{folder}?device=cuda:99")
    pickled = tmp_path / "pickled"
    shutil.copytree(folder, pickled)
    for weights in pickled.glob("*.safetensors"):
        weights.rename(weights.with_name("pytorch_model.bin"))
    with pytest.raises(CheckpointError, match="no \\*.safetensors weights"):
        load_policy(f"qwen_fast:{pickled}")
