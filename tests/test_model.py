import pytest
import torch

from tap_core.errors import ConfigError
from tap_core.model import TapConfig, TapPolicy, Vocabulary, action_bounds


@pytest.fixture
def policy():
    torch.manual_seed(0)
    p = TapPolicy(TapConfig())
    p.set_vocabulary(Vocabulary.build(["put the carrot on the plate"], 128))
    return p


def test_default_feature_grid_is_at_least_16(policy):
    fmap = policy.phi.feature_map(torch.rand(2, 3, 128, 128))
    assert fmap.shape[-2:] == (16, 16)
    assert TapConfig().feature_grid == 16


def test_shapes_both_stages(policy):
    obs = torch.rand(3, 3, 128, 128)
    assert policy.predict(obs, next_obs=torch.rand(3, 3, 128, 128)).shape == (3, 7)
    assert policy.predict(obs, instruction=["put the carrot"] * 3).shape == (3, 7)


def test_exactly_one_goal(policy):
    obs = torch.rand(1, 3, 128, 128)
    with pytest.raises(ValueError, match="exactly one"):
        policy.predict(obs)
    with pytest.raises(ValueError, match="exactly one"):
        policy.predict(obs, next_obs=obs, instruction=["x"])
    with pytest.raises(ValueError, match=r"\[B, 3, 128, 128\]"):
        policy.predict(torch.rand(1, 3, 64, 64), instruction=["x"])


def test_unknown_words_do_not_crash(policy):
    ids = policy.encode_instruction(["grab the zucchini quickly"])
    assert ids[0, 0] == 1 and (ids[0, :4] == 1).sum() == 3  # 'the' is known
    assert policy.predict(torch.rand(1, 3, 128, 128), instruction=["zzz"]).shape == (1, 7)


def test_gradients_reach_every_component(policy):
    obs = torch.rand(2, 3, 128, 128)
    loss = policy(obs, next_obs=torch.rand(2, 3, 128, 128)).pow(2).sum() + policy(
        obs, instruction_ids=policy.encode_instruction(["put the carrot", "plate"])
    ).pow(2).sum()
    loss.backward()
    for name in ("phi", "psi", "f_theta", "head"):
        grads = [p.grad for p in getattr(policy, name).parameters() if p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads), name


def test_phi_is_called_once_for_both_frames(policy):
    calls = []
    policy.phi.feature_layer.register_forward_hook(lambda m, i, o: calls.append(o.shape[0]))
    policy.predict(torch.rand(4, 3, 128, 128), next_obs=torch.rand(4, 3, 128, 128))
    assert calls == [8]


def test_normalisation_round_trip(policy):
    acts = torch.randn(500, 7) * torch.tensor([0.01, 0.02, 0.01, 0.1, 0.1, 0.1, 1.0])
    low, high = action_bounds(acts)
    policy.action_low.copy_(low)
    policy.action_high.copy_(high)
    inside = acts.clamp(low, high)
    assert torch.allclose(policy.denormalize(policy.normalize(inside)), inside, atol=1e-5)
    assert policy.normalize(acts).abs().max() <= 1.0


@pytest.mark.parametrize("bad", [{"d_model": 30, "n_heads": 4}, {"image_size": 100},
                                 {"dropout": 1.5}, {"vocab_size": 1}])
def test_tap_config_refuses_out_of_range_fields(bad):
    with pytest.raises(ConfigError):
        TapConfig(**bad)


def test_vocabulary_too_large():
    with pytest.raises(ConfigError, match="vocab_size"):
        Vocabulary.build([f"w{i}" for i in range(200)], 128)


def test_film_is_the_identity_until_trained_and_then_depends_on_the_instruction(policy):
    obs = torch.rand(1, 3, 128, 128).expand(2, -1, -1, -1)
    ids = policy.encode_instruction(["put the carrot on the plate", "put the plate"])
    _, _, film = policy.psi(ids)
    with torch.no_grad():
        plain = policy.phi.feature_map(obs)
        assert torch.equal(policy.phi.feature_map(obs, film), plain)  # zero-initialised
        torch.nn.init.normal_(policy.psi.film.weight, std=0.5)
        _, _, film = policy.psi(ids)
        conditioned = policy.phi.feature_map(obs, film)
    assert not torch.allclose(conditioned[0], conditioned[1])  # one frame, two instructions
    # Stage 1 (no instruction) never sees FiLM
    nxt = torch.rand(2, 3, 128, 128)
    before = policy(obs, next_obs=nxt)
    torch.nn.init.normal_(policy.psi.film.bias, std=0.5)
    assert torch.equal(policy(obs, next_obs=nxt), before)


def test_the_film_gradient_reaches_psi_in_stage2_only(policy):
    obs = torch.rand(2, 3, 128, 128)
    policy(obs, next_obs=torch.rand(2, 3, 128, 128)).pow(2).sum().backward()
    assert policy.psi.film.weight.grad is None
    ids = policy.encode_instruction(["put the carrot", "plate"])
    policy(obs, instruction_ids=ids).pow(2).sum().backward()
    assert policy.psi.film.weight.grad.abs().sum() > 0


def test_a_model_without_film():
    p = TapPolicy(TapConfig(film=False))
    assert p.psi.film is None
    out = p(torch.rand(2, 3, 128, 128), instruction_ids=p.encode_instruction(["a", "b"]))
    assert out.shape == (2, 7)


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_patch_embedding_is_the_convolution_over_image_and_coordinates(layout):
    """PatchEmbed (one matmul over patches, coordinates as a bias) computes what a 4x4 stride-4
    Conv2d over [image * 2 - 1 ; x ; y] with the same parameters does, in either layout, and
    passes the same gradients to its weights."""
    from tap_core.model import PatchEmbed, coord_channels

    torch.manual_seed(0)
    embed = PatchEmbed(16, 32)
    images = torch.rand(3, 3, 32, 32).contiguous(memory_format=layout)
    coords = coord_channels(32).expand(3, -1, -1, -1)
    conv = torch.nn.Conv2d(5, 16, 4, stride=4)
    conv.load_state_dict(embed.state_dict())
    want = conv(torch.cat([images * 2 - 1, coords], dim=1))
    got = embed(images)
    assert got.shape == (3, 16, 8, 8)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    (got * want.detach()).sum().backward()
    (want * want.detach()).sum().backward()
    torch.testing.assert_close(embed.weight.grad, conv.weight.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(embed.bias.grad, conv.bias.grad, rtol=1e-4, atol=1e-4)
    assert set(embed.state_dict()) == {"weight", "bias"}  # checkpoints keep their keys


@pytest.mark.parametrize("layout", [torch.channels_last, torch.contiguous_format])
def test_map_gelu_is_gelu_in_value_gradient_and_layout(layout):
    from tap_core.model import MapGELU

    torch.manual_seed(0)
    x = (3 * torch.randn(4, 32, 8, 8)).to(memory_format=layout).requires_grad_()
    ref = x.detach().clone().requires_grad_()
    y, want = MapGELU()(x), torch.nn.GELU()(ref)
    assert y.is_contiguous(memory_format=layout)
    torch.testing.assert_close(y, want, rtol=1e-5, atol=1e-6)
    g = torch.randn_like(want)
    y.backward(g)
    want.backward(g)
    torch.testing.assert_close(x.grad, ref.grad, rtol=1e-5, atol=1e-6)
    assert x.grad.is_contiguous(memory_format=layout)
    assert isinstance(TapPolicy(TapConfig()).phi.feature_act, MapGELU)
