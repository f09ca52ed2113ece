"""Dictionaries of a served policy: `tap serve` of a native checkpoint sends f_theta's readout
as each reply's `features`, the `remote:` client keeps it, and `tap features train` learns a
dictionary on it (layer `served`); the spliced action cannot be had (named in the table),
steering is refused by name, and a server that sends no features is named."""

from __future__ import annotations

import numpy as np
import pytest

from tap_core.errors import ConfigError
from tap_core.features.layers import capture
from tap_core.features.pipeline import Recipe, train_models
from tap_core.features.readers import SERVED, NotSteerable, reader_of
from tap_core.features.report import dictionary
from tap_core.features.steer import Intervention, SteeredAgent
from tap_core.model import frames_to_tensor
from tap_core.policies import NativePolicy
from tap_core.policies.base import AttributionUnavailable
from tap_core.policies.remote import FEATURES_KEY, FeaturesUnavailable, RemotePolicy
from tap_core.policies.serve import READOUT, serving
from tests.evaluation.test_robustness import tiny_checkpoint
from tests.features.test_pipeline import episode

EPISODES = [episode(i, steps=6) for i in range(5)]


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    return NativePolicy.from_checkpoint(tiny_checkpoint(tmp_path_factory.mktemp("srv") / "bc",
                                                        seed=2))


@pytest.fixture(scope="module")
def url(native):
    with serving(native) as address:
        yield address


class Plain:
    """A policy with no layer to offer: its server's replies carry no features."""

    name, conditioning, input_size = "plain", frozenset({"instruction"}), None

    def predict(self, rgb, *, instruction=None, next_obs=None):
        return np.zeros((len(rgb), 7), np.float32)

    def attribution(self, layer=None):
        raise AttributionUnavailable("plain")


def test_a_served_native_policys_readout_arrives_and_trains_a_dictionary(native, url,
                                                                         tmp_path, capsys):
    from tap_core.cli import main

    remote = RemotePolicy(url)
    assert remote.metadata[FEATURES_KEY] == {"layer": READOUT, "width": 32}
    ep = EPISODES[0]
    actions, feats = remote.predict_features(ep.frames[:3], instruction=[ep.instruction] * 3)
    rows, _ = capture(native.model, frames_to_tensor(ep.frames[:3]), [ep.instruction] * 3)
    np.testing.assert_allclose(feats, rows["readout"].numpy(), atol=1e-5)  # the readout
    np.testing.assert_allclose(actions, native.predict(ep.frames[:3],
                                                       instruction=[ep.instruction] * 3),
                               atol=1e-5)
    recipe = Recipe(ks=(4,), expansion=2, steps=60, max_rows=3000)
    recon, table = train_models({"srv": f"remote:{url}"}, EPISODES, tmp_path, recipe,
                                progress=False)
    (row,) = recon.to_dict("records")
    assert row["layer"] == SERVED and row["d_in"] == 32 and 0 < row["fve"] <= 1
    assert np.isnan(row["action_err"]) and row["action_from"].startswith("none: served")
    assert len(table) == 64
    sae, meta = dictionary(tmp_path, "srv", SERVED)
    with pytest.raises(NotSteerable, match="weights are in another process"):
        SteeredAgent(remote, {SERVED: sae}, Intervention(SERVED, 0, "add", 1.0))
    remote.close()
    assert main(["features", "steer", "--dir", str(tmp_path), "--model", "srv",
                 "--feature", "served:0:1"]) == 2  # refused before the server is reached
    assert "weights are in another process" in capsys.readouterr().err


def test_a_server_without_features_is_named(tmp_path):
    with serving(Plain()) as address:
        remote = RemotePolicy(address)
        assert FEATURES_KEY not in remote.metadata
        frames = EPISODES[0].frames[:2]
        with pytest.raises(FeaturesUnavailable, match="offers no features"):
            remote.predict_features(frames, instruction=["go"] * 2)
        with pytest.raises(FeaturesUnavailable, match="offers no features"):
            train_models({"plain": f"remote:{address}"}, EPISODES[:2], tmp_path,
                         Recipe(ks=(2,), steps=5), progress=False)
        remote.close()
    with pytest.raises(ConfigError, match="offers no layer"):
        reader_of(Plain())
