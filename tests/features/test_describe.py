"""Feature descriptions: a planted correlation is found, generality counts episodes, and the
paired steering statistics tell a shift from none."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tap_core.features.collect import ACTIONS, STATE
from tap_core.features.describe import MEMORISED, describe, summary, top_frames
from tap_core.features.steer import measures, paired


def frames(n_ep: int = 10, steps: int = 20, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    n = n_ep * steps
    df = pd.DataFrame({"episode": np.repeat(np.arange(n_ep), steps),
                       "t": np.tile(np.arange(steps), n_ep),
                       "uid": np.repeat([f"u{i}" for i in range(n_ep)], steps),
                       "episode_id": np.repeat(np.arange(n_ep) + 100, steps),
                       "task": np.repeat(["a", "b"] * (n_ep // 2), steps),
                       "scenario": "standard"})
    for c in (*STATE, *ACTIONS):
        df[c] = rng.normal(size=n)
    return df


def test_a_planted_correlation_and_a_memorised_feature_are_found():
    df = frames()
    z = np.zeros((len(df), 3))
    z[:, 0] = np.maximum(df["ee_vz"], 0) * 2  # general: follows the z velocity everywhere
    z[df.episode == 3, 1] = 1.0 + np.arange(20)  # memorised: fires in one episode only
    table = describe(z, df)
    assert table.at[0, "best_state"] == "ee_vz" and table.at[0, "r_state"] > 0.7
    assert table.at[0, "top_episodes"] == 10 and not table.at[0, "memorised"]
    assert table.at[1, "top_episodes"] == 1 <= MEMORISED and table.at[1, "memorised"]
    assert table.at[1, "effective_episodes"] < 1.01 < table.at[0, "effective_episodes"]
    assert table.at[2, "fires"] == 0  # dead: no correlation to claim
    assert np.isnan(table.at[2, "r:ee_vz"])
    s = summary(table)
    assert s["live"] == 2 and s["memorised"] == 0.5
    tops = top_frames(z, df, n=3)
    assert set(tops.feature) == {0, 1} and (tops[tops.feature == 1].episode_id == 103).all()


def test_paired_tests_tell_a_shift_from_none():
    rng = np.random.default_rng(0)
    base = rng.normal(size=30)
    rows = [{"condition": "none", "task": "t", "seed": i, "v": base[i], "success": i % 2 == 0}
            for i in range(30)]
    rows += [{"condition": "up", "task": "t", "seed": i, "v": base[i] + 0.5 + 0.1 *
              rng.normal(), "success": True} for i in range(30)]
    rows += [{"condition": "same", "task": "t", "seed": i, "v": base[i] + 0.1 * rng.normal(),
              "success": i % 2 == 0} for i in range(30)]
    table = pd.DataFrame(rows)
    up, same = paired(table, "up", "v"), paired(table, "same", "v")
    assert up["p"] < 1e-4 and up["lo"] > 0.4 and up["hi"] < 0.6
    assert same["p"] > 0.01 and same["lo"] < 0 < same["hi"]
    win = paired(table, "up", "success")
    assert win["delta"] == 0.5 and win["p"] < 0.01  # 15 gained, none lost
    assert paired(table, "same", "success")["p"] == 1.0


def test_episode_measures():
    t = np.arange(6)[:, None]
    log = np.c_[0.1 * t, np.zeros((6, 1)), 0.2 - 0.01 * t, np.r_[4, 4, 4, 1, 1, 1][:, None],
                np.ones((6, 3))]
    m = measures(log, np.zeros((6, 7)), control_hz=5.0)
    assert np.isclose(m["ee_vx"], 0.5) and np.isclose(m["ee_vz"], -0.05)
    assert m["first_close"] == 3.0 and m["gripper"] == 2.5
