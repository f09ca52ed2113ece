"""Attention core: Grad-CAM maps, region masses, pointing game, aggregation, sanity checks.

The key model sees only one image region: its phi stem is followed by a mask that zeroes
every feature cell outside that region, so its action depends on that region alone and the
attention must fall there."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from tap_core.attention.gradcam import (
    ActionScalar,
    AttentionConfig,
    attend,
    gradcam,
    normalise_maps,
    spatial_layers,
)
from tap_core.attention.regions import (
    bootstrap_mean,
    chance_levels,
    measure_episode,
    pointing_game,
    pointing_summary,
    region_mass,
    region_masses,
    summarize_masses,
)
from tap_core.attention.sanity import deletion_curve, parameter_randomisation, randomised_copy
from tap_core.bench import BenchOptions
from tap_core.bench.attention import bench
from tap_core.checkpoint import default_checkpoints, find_checkpoints
from tap_core.data.episode import Episode
from tap_core.errors import AnalysisError
from tap_core.model import TapConfig, TapPolicy, Vocabulary
from tap_core.sim import CATEGORIES

SMALL = TapConfig(image_size=64, encoder_channels=(8, 8), feature_channels=8, token_grid=4,
                  d_model=16, n_heads=2, head_hidden=16, vocab_size=32, max_words=8)
GRID = SMALL.feature_grid  # 8 cells of 8 pixels
CELL = SMALL.image_size // GRID
TOP_RIGHT = (slice(0, GRID // 2), slice(GRID // 2, GRID))  # feature cells the model sees
BOTTOM_LEFT = (slice(GRID // 2, GRID), slice(0, GRID // 2))
INSTRUCTION = "put the carrot on the plate"


class RegionMask(nn.Module):
    """Zeroes everything outside one region of a (B, C, h, w) map of any resolution."""

    def __init__(self, cells: tuple[slice, slice], size: int):
        super().__init__()
        mask = torch.zeros(1, 1, GRID, GRID)
        mask[0, 0][cells] = 1.0
        self.register_buffer("mask", nn.functional.interpolate(mask, size=(size, size)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.mask


def region_policy(cells=TOP_RIGHT, seed: int = 0, stage: str = "untrained") -> TapPolicy:
    """A small policy whose action depends on the pixels of `cells` only: the patch embedding's
    output (image and coordinate channels, one cell per 4x4 patch) is masked to the region, and
    so are the stem's output features, so that the Grad-CAM layer's activations vanish outside
    it too."""
    torch.manual_seed(seed)
    policy = TapPolicy(SMALL, Vocabulary(Vocabulary.split(INSTRUCTION) + ["bowl", "spoon"]))
    policy.phi.stem.insert(1, RegionMask(cells, SMALL.image_size // 4))
    policy.phi.stem.append(RegionMask(cells, GRID))
    with torch.no_grad():
        policy.phi.feature_layer.bias.zero_()
    policy.stage = stage
    return policy.eval()


def pixel_mask(cells: tuple[slice, slice], dilate_px: int = 0) -> np.ndarray:
    """The region's pixels, dilated by `dilate_px` (SPILL: the 3x3 conv's one cell plus the
    half cell that bilinear upsampling blends across)."""
    out = np.zeros((SMALL.image_size, SMALL.image_size), bool)
    r, c = cells
    d = dilate_px
    out[max(r.start * CELL - d, 0): r.stop * CELL + d, max(c.start * CELL - d, 0): c.stop * CELL + d] = True
    return out


SPILL = CELL + CELL // 2


def frames(n: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    size = SMALL.image_size
    return torch.rand(n, 3, size, size, generator=gen), torch.rand(n, 3, size, size, generator=gen)


def block_seg(n: int) -> np.ndarray:
    """Segmentation: the top-right quadrant is the gripper, bottom-left the target, rest table."""
    seg = np.full((n, SMALL.image_size, SMALL.image_size), CATEGORIES.index("table"), np.uint8)
    seg[:, pixel_mask(TOP_RIGHT)] = CATEGORIES.index("gripper")
    seg[:, pixel_mask(BOTTOM_LEFT)] = CATEGORIES.index("target")
    seg[:, :4, :4] = CATEGORIES.index("background")
    return seg


def make_episode(steps: int = 4, seed: int = 0, instruction: str = INSTRUCTION) -> Episode:
    rng = np.random.default_rng(seed)
    size = SMALL.image_size
    return Episode(
        frames=rng.integers(0, 256, (steps + 1, size, size, 3), dtype=np.uint8),
        actions=rng.normal(0, 0.01, (steps, 7)).astype(np.float32),
        states=rng.normal(0, 0.1, (steps + 1, 13)).astype(np.float32),
        seg=block_seg(steps + 1), instruction=instruction, task="put_carrot_on_plate",
        source="expert", seed=seed,
    )


# ----------------------------------------------------------------------------- maps
@pytest.mark.parametrize("cells", [TOP_RIGHT, BOTTOM_LEFT], ids=["top_right", "bottom_left"])
@pytest.mark.parametrize("goal", ["next_obs", "instruction"])
def test_gradcam_peak_falls_in_the_only_region_the_action_depends_on(cells, goal) -> None:
    policy = region_policy(cells)
    obs, nxt = frames(3)
    kw = {"next_obs": nxt} if goal == "next_obs" else {"instruction": INSTRUCTION}
    cams = gradcam(policy, obs, **kw)
    inside = pixel_mask(cells, dilate_px=SPILL)
    for cam in cams:
        assert cam.sum() > 0
        assert inside[np.unravel_index(np.argmax(cam), cam.shape)]
        assert cam[inside].sum() / cam.sum() > 0.99


@pytest.mark.parametrize("method", ["guided_gradcam", "integrated_gradients", "occlusion"])
def test_comparison_methods_also_localise_the_region(method) -> None:
    policy = region_policy(TOP_RIGHT)
    obs, _ = frames(2)
    cfg = AttentionConfig(method=method, ig_steps=8, occlusion_window=8, occlusion_stride=8)
    cams = gradcam(policy, obs, instruction=INSTRUCTION, config=cfg)
    assert cams.shape == (2, 64, 64) and (cams >= 0).all()
    inside = pixel_mask(TOP_RIGHT, dilate_px=SPILL)
    for cam in cams:
        assert cam[inside].sum() / cam.sum() > 0.99


def test_maps_are_non_negative_frame_shaped_and_deterministic() -> None:
    policy = region_policy(seed=1)
    obs, nxt = frames(4, seed=1)
    first = gradcam(policy, obs, next_obs=nxt)
    again = gradcam(policy, obs, next_obs=nxt)
    assert first.shape == (4, 64, 64) and first.dtype == np.float32
    assert (first >= 0).all() and first.max() > 0
    np.testing.assert_array_equal(first, again)
    # uint8 frames (B, H, W, 3) give the same maps as the float tensors they encode
    as_uint8 = (obs.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    back = torch.as_tensor(as_uint8).permute(0, 3, 1, 2).float() / 255
    np.testing.assert_allclose(gradcam(policy, as_uint8, next_obs=nxt),
                               gradcam(policy, back, next_obs=nxt), rtol=1e-5)


def test_stage1_attributes_only_the_o_t_half_of_the_batched_encoder_call() -> None:
    torch.manual_seed(3)
    policy = TapPolicy(SMALL).eval()
    obs, nxt = frames(2, seed=3)
    store = {}
    handle = policy.phi.feature_layer.register_forward_hook(
        lambda m, i, o: store.update(out=o) or o.retain_grad())
    ActionScalar(policy, "action_direction")(obs, nxt).sum().backward()
    handle.remove()
    acts, grads = store["out"][:2], store["out"].grad[:2]  # the o_t half
    manual = (grads.mean(dim=(2, 3), keepdim=True) * acts).sum(1, keepdim=True).clamp_min(0)
    manual = nn.functional.interpolate(manual, size=(64, 64), mode="bilinear")[:, 0]
    cfg = AttentionConfig(target="action_direction", layer="feature_layer")  # the hooked ones
    np.testing.assert_allclose(gradcam(policy, obs, next_obs=nxt, config=cfg),
                               manual.detach().numpy(), rtol=1e-4, atol=1e-7)


def test_maps_are_raw_so_a_larger_output_gives_a_larger_map() -> None:
    policy = region_policy(seed=2)
    obs, _ = frames(2, seed=2)
    cfg = AttentionConfig(target="dim:2")
    base = gradcam(policy, obs, instruction=INSTRUCTION, config=cfg)
    with torch.no_grad():
        policy.head.net[-1].weight.mul_(10.0)
        policy.head.net[-1].bias.mul_(10.0)
    louder = gradcam(policy, obs, instruction=INSTRUCTION, config=cfg)
    np.testing.assert_allclose(louder, 10.0 * base, rtol=1e-4, atol=1e-9)
    per_map = normalise_maps([base[0], louder[0]], "per_map")
    assert per_map[0].max() == pytest.approx(1.0) and per_map[1].max() == pytest.approx(1.0)
    # 'shared' compares like with like: each model by its own 99th percentile, so a model
    # whose raw maps are 10 times larger does not blank the other one
    shared = normalise_maps([base, louder], "shared")
    np.testing.assert_allclose(shared[0], shared[1], rtol=1e-4, atol=1e-6)
    assert shared[0].max() == pytest.approx(1.0)
    assert (shared[0] >= 1.0).mean() == pytest.approx(0.01, abs=0.01)  # the top 1% clip to 1


def test_targets_differ_and_a_negated_dimension_flips_the_evidence() -> None:
    policy = region_policy(seed=4)
    obs, _ = frames(2, seed=4)
    maps = {t: gradcam(policy, obs, instruction=INSTRUCTION, target=t)
            for t in ("action_direction", "translation_norm", "gripper", "dim:0", "-dim:0")}
    assert not np.allclose(maps["action_direction"], maps["gripper"])
    assert not np.allclose(maps["dim:0"], maps["-dim:0"])
    # "-dim:0" explains -a_0: the same as "dim:0" of a policy whose head outputs -a_0
    with torch.no_grad():
        policy.head.net[-1].weight[0].neg_()
        policy.head.net[-1].bias[0].neg_()
    flipped = gradcam(policy, obs, instruction=INSTRUCTION, target="dim:0")
    np.testing.assert_allclose(flipped, maps["-dim:0"], rtol=1e-5, atol=1e-10)


def test_smoothgrad_is_seeded() -> None:
    policy = region_policy(seed=5)
    obs, nxt = frames(2, seed=5)
    cfg = AttentionConfig(smoothgrad_samples=4, smoothgrad_sigma=0.2, seed=7)
    a = gradcam(policy, obs, next_obs=nxt, config=cfg)
    b = gradcam(policy, obs, next_obs=nxt, config=cfg)
    c = gradcam(policy, obs, next_obs=nxt,
                          config=AttentionConfig(smoothgrad_samples=4, smoothgrad_sigma=0.2, seed=8))
    plain = gradcam(policy, obs, next_obs=nxt)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, plain)
    assert (a >= 0).all()


def test_gradcam_runs_at_every_spatial_layer_it_lists() -> None:
    policy = region_policy()
    obs, _ = frames(1)
    assert "feature_layer" in spatial_layers(policy)
    for layer in ("stem.3", "feature_act", "phi.feature_layer"):
        cam = gradcam(policy, obs, instruction=INSTRUCTION,
                                config=AttentionConfig(layer=layer))
        assert cam.shape == (1, 64, 64) and (cam >= 0).all()


# ----------------------------------------------------------------------------- bad requests
def test_bad_requests_give_clear_errors() -> None:
    policy = region_policy()
    obs, nxt = frames(1)
    with pytest.raises(AnalysisError, match="unknown layer 'proj'.*feature_layer"):
        gradcam(policy, obs, instruction=INSTRUCTION, config=AttentionConfig(layer="proj"))
    with pytest.raises(AnalysisError, match="empty instruction"):
        gradcam(policy, obs, instruction="  ")
    with pytest.raises(AnalysisError, match="exactly one"):
        gradcam(policy, obs)
    with pytest.raises(AnalysisError, match="exactly one"):
        gradcam(policy, obs, next_obs=nxt, instruction=INSTRUCTION)
    with pytest.raises(AnalysisError, match="another config"):
        gradcam(policy, torch.rand(1, 3, 128, 128), instruction=INSTRUCTION)
    with pytest.raises(AnalysisError, match="unknown target 'dim:9'"):
        AttentionConfig(target="dim:9")
    with pytest.raises(AnalysisError, match="unknown method"):
        AttentionConfig(method="lime")
    with pytest.raises(AnalysisError, match="frame index 4 out of range.*0..3"):
        attend(policy, make_episode(4), [4], kind="next_obs")
    with pytest.raises(AnalysisError, match="does not say which goal"):
        attend(policy, make_episode(4), [0])


# ----------------------------------------------------------------------------- region mass
def test_region_mass_sums_to_one_and_puts_mass_where_the_map_is() -> None:
    seg = block_seg(1)[0]
    cam = np.zeros(seg.shape, np.float32)
    cam[pixel_mask(TOP_RIGHT)] = 2.0
    masses = region_mass(cam, seg)
    assert list(masses) == list(CATEGORIES)
    assert sum(masses.values()) == pytest.approx(1.0)
    assert masses["gripper"] == pytest.approx(1.0)
    cam[seg == CATEGORIES.index("target")] = 2.0  # equal mass on gripper and target
    masses = region_mass(cam, seg)
    assert masses["gripper"] == pytest.approx(masses["target"]) == pytest.approx(0.5)
    chance = chance_levels(seg)
    assert sum(chance.values()) == pytest.approx(1.0)
    assert chance["gripper"] == pytest.approx(pixel_mask(TOP_RIGHT).mean())


def test_region_mass_of_real_maps_and_bad_inputs() -> None:
    policy = region_policy(TOP_RIGHT)
    obs, _ = frames(3)
    cams = gradcam(policy, obs, instruction=INSTRUCTION)
    gripper = CATEGORIES.index("gripper")
    seg = np.full((3, 64, 64), CATEGORIES.index("table"), np.uint8)
    seg[:, pixel_mask(TOP_RIGHT, SPILL)] = gripper  # the region with its conv spill
    rows = region_masses(cams, seg)
    np.testing.assert_allclose(rows.sum(1), 1.0)
    assert (rows[:, gripper] > 0.99).all()
    assert np.isnan(region_masses(np.zeros((1, 64, 64)), block_seg(1))).all()
    with pytest.raises(AnalysisError, match="no positive mass"):
        region_mass(np.zeros((64, 64)), block_seg(1)[0])
    with pytest.raises(AnalysisError, match="differ in shape"):
        region_mass(cams[0], block_seg(1)[0][:32])
    with pytest.raises(AnalysisError, match="ids must be in 0..6"):
        region_mass(cams[0], np.full((64, 64), 9, np.uint8))


def test_pointing_game_names_the_category_under_each_maps_peak() -> None:
    seg = block_seg(3)
    cams = np.zeros((3, 64, 64), np.float32)
    cams[0, 5, 50] = 1.0  # gripper
    cams[1, 50, 5] = 1.0  # target
    cams[2, 40, 40] = 1.0  # table
    result = pointing_game(cams, seg)
    assert result["peak_on_gripper"] == pytest.approx(1 / 3)
    assert result["peak_on_target"] == pytest.approx(1 / 3)
    assert result["hit_rate"] == pytest.approx(2 / 3)
    # a tolerance lets a peak beside the gripper count
    cams[2] = 0
    cams[2, 33, 31] = 1.0
    assert pointing_game(cams, seg, tolerance=2)["hit_rate"] == pytest.approx(1.0)
    with pytest.raises(AnalysisError, match="unknown category"):
        pointing_game(cams, seg, hits=("plate",))


def test_bootstrap_interval_brackets_the_mean_with_the_normal_width_and_repeats_with_its_seed() -> None:
    rng = np.random.default_rng(0)
    values = rng.normal([0.2, 0.8], 0.05, size=(200, 2))
    mean, lo, hi = bootstrap_mean(values, seed=1)
    assert (lo < mean).all() and (mean < hi).all()
    assert hi[0] - lo[0] == pytest.approx(2 * 1.96 * 0.05 / np.sqrt(200), rel=0.25)
    again = bootstrap_mean(values, seed=1)
    np.testing.assert_array_equal(lo, again[1])
    # resampling whole groups widens the interval when frames within a group agree
    groups = np.repeat(np.arange(10), 20)
    grouped = values + np.repeat(rng.normal(0, 0.1, size=(10, 2)), 20, axis=0)
    _, glo, ghi = bootstrap_mean(grouped, groups, seed=1)
    _, flo, fhi = bootstrap_mean(grouped, seed=1)
    assert (ghi - glo > 2 * (fhi - flo)).all()


def test_measure_and_summarize_over_episodes() -> None:
    models = {"Stage 1": region_policy(TOP_RIGHT, stage="inverse_dynamics"),
              "Stage 2": region_policy(BOTTOM_LEFT, seed=1, stage="behavior_cloning")}
    records, segs = [], []
    for i in range(3):
        rec, seg = measure_episode(models, make_episode(4, seed=i), f"ep{i}")
        records += rec
        segs.append(seg)
    assert len(records) == 2 * 3 * 4
    table = summarize_masses(records, segs, n_boot=200)
    assert set(table["model"]) == {"Stage 1", "Stage 2"}
    for _, part in table.groupby("model"):
        assert part["share"].sum() == pytest.approx(1.0)
        assert part["chance"].sum() == pytest.approx(1.0)
        assert (part["lo"] <= part["share"] + 1e-12).all()
        assert (part["share"] <= part["hi"] + 1e-12).all()
    share = table.set_index(["model", "category"])["share"]
    assert share["Stage 1", "gripper"] > 0.5 > share["Stage 1", "target"]
    assert share["Stage 2", "target"] > 0.5 > share["Stage 2", "gripper"]
    pointing = pointing_summary(records, n_boot=200).set_index(["model", "measure"])
    rate = pointing["rate"]  # peaks may also land in the conv spill beside the region (table)
    assert rate["Stage 1", "peak on gripper"] >= 0.5 and rate["Stage 1", "peak on target"] == 0
    assert rate["Stage 2", "peak on target"] >= 0.5 and rate["Stage 2", "peak on gripper"] == 0
    assert rate["Stage 1", "peak on gripper or target"] == rate["Stage 1", "peak on gripper"]
    no_seg = make_episode(2)
    no_seg.seg = None
    with pytest.raises(AnalysisError, match="no segmentation"):
        measure_episode(models, no_seg, "bare")


# ----------------------------------------------------------------------------- sanity checks
def test_randomised_copy_changes_only_the_named_parts_and_keeps_the_global_rng() -> None:
    policy = region_policy()
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    twin = randomised_copy(policy, ["head", "f_theta"], seed=1)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert not torch.equal(twin.head.net[0].weight, policy.head.net[0].weight)
    assert not torch.equal(twin.f_theta.readout, policy.f_theta.readout)
    assert torch.equal(twin.phi.feature_layer.weight, policy.phi.feature_layer.weight)
    with pytest.raises(AnalysisError, match="unknown part"):
        randomised_copy(policy, ["decoder"])


def test_parameter_randomisation_decorrelates_the_maps() -> None:
    policy = region_policy(seed=6)
    obs, nxt = frames(3, seed=6)
    table = parameter_randomisation(policy, obs, next_obs=nxt, seed=0)
    assert list(table["randomised"]) == ["head", "head + f_theta", "head + f_theta + psi",
                                         "head + f_theta + psi + phi"]
    assert (table["rank_correlation"].abs() < 0.95).all()


def test_deletion_curve_beats_random_pixels_on_the_region_model() -> None:
    policy = region_policy(TOP_RIGHT, seed=0)
    obs, _ = frames(3)
    cams = gradcam(policy, obs, instruction=INSTRUCTION)
    curve = deletion_curve(policy, obs, cams, instruction=INSTRUCTION,
                                     fractions=(0.0, 0.1, 0.2), random_draws=3)
    assert curve.loc[0, "attended"] == 0.0 and curve.loc[0, "random"] == 0.0
    assert (curve["attended"][1:] > curve["random"][1:]).all()
    with pytest.raises(AnalysisError, match="do not match"):
        deletion_curve(policy, obs, cams[:1], instruction=INSTRUCTION)
    from tap_core.attention.figures import deletion_figure

    long = "Stage 2 (instruction), a long column title"
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = deletion_figure({long: curve, "BC": curve})
    FigureCanvasAgg(fig).draw()  # the legend lies under the axes, inside the figure: uncut
    renderer = fig.canvas.get_renderer()
    legend, axes = fig.legends[0], fig.axes[0]
    assert [t.get_text() for t in legend.get_texts()][:2] == [f"{long}: attended",
                                                              f"{long}: random"]
    box, frame = legend.get_window_extent(renderer), fig.bbox
    assert box.x0 >= frame.x0 and box.x1 <= frame.x1
    assert box.y0 >= frame.y0 and box.y1 <= axes.get_tightbbox(renderer).y0


# ----------------------------------------------------------------------------- workspace / bench
def test_default_checkpoints_by_stage_and_name(tmp_path) -> None:
    from tap_core import checkpoint

    for name, stage in [("stage1", "inverse_dynamics"), ("stage2", "behavior_cloning"),
                        ("bc", "behavior_cloning"), ("stage1_wrong", "behavior_cloning")]:
        policy = region_policy()
        policy.stage = stage
        checkpoint.save(policy, tmp_path / "checkpoints" / name)
    (tmp_path / "checkpoints" / "broken.safetensors").write_bytes(b"junk")
    found = find_checkpoints(tmp_path)
    assert {c.rel for c in found} == {f"checkpoints/{n}.safetensors"
                                      for n in ("stage1", "stage2", "bc", "stage1_wrong")}
    defaults = default_checkpoints(tmp_path, found)
    assert defaults["stage1"].rel == "checkpoints/stage1.safetensors"
    assert defaults["stage2"].rel == "checkpoints/stage2.safetensors"
    assert defaults["bc"].rel == "checkpoints/bc.safetensors"
    assert default_checkpoints(tmp_path / "nothing", [])["stage1"] is None


def test_bench_reports_the_named_metrics() -> None:
    out = bench(BenchOptions(quick=True))
    for key in ("attention.stage1_ms_per_frame", "attention.stage2_ms_per_frame",
                "attention.model_fwd_bwd_ms_per_frame", "attention.overhead_ratio"):
        assert out[key] > 0
    assert out["attention.overhead_ratio"] == pytest.approx(
        out["attention.both_stages_ms_per_frame"] / (2 * out["attention.model_fwd_bwd_ms_per_frame"]))
    if "attention.gradcam_lib_ms_per_frame" in out:  # pytorch-grad-cam installed (dev only)
        assert out["attention.gradcam_lib_ms_per_frame"] > 0


def test_approach_frame_is_halfway_from_the_start_to_the_closest_gripper_target_distance():
    from tap_core.attention.regions import approach_frame
    from tap_core.sim import CATEGORIES

    g, o = CATEGORIES.index("gripper"), CATEGORIES.index("target")
    segs = np.zeros((8, 40, 40), np.uint8)
    segs[:, 20:22, 30:32] = o  # the target stays put
    for t, col in enumerate((2, 6, 10, 14, 18, 22, 24, 24)):  # the gripper closes in, then stops
        segs[t, 20:22, col:col + 2] = g
    # distances 28, 24, 20, ... 8, 6, 6: halfway between 28 and 6 is 17 -> first at t=3 (16)
    assert approach_frame(segs) == 3
    assert approach_frame(np.where(segs == o, 0, segs)) is None  # no target in view: none


def test_map_shift_is_zero_for_the_same_place_one_for_disjoint_places_and_scale_free() -> None:
    from tap_core.attention.regions import map_shift

    a = np.zeros((8, 8), np.float32)
    a[1, 1] = 1.0
    b = np.zeros((8, 8), np.float32)
    b[6, 6] = 3.0
    assert map_shift(a, 5 * a) == 0.0 and map_shift(a, b) == 1.0
    assert map_shift(a, a + b / 3) == pytest.approx(0.5)
    assert np.isnan(map_shift(a, np.zeros_like(a)))
    with pytest.raises(AnalysisError, match="do not compare"):
        map_shift(a, np.zeros((4, 4)))
