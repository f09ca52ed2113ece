"""General against memorised over training seeds (tap_core.features.seeds, `tap features
compare`): arms of several seeds read from several folders, paired seed by seed; a planted
difference is found with an interval clear of zero, equal arms give one that covers it."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tap_core.cli.features import run
from tap_core.errors import ConfigError
from tap_core.features.pipeline import FEATURES, RECON
from tap_core.features.seeds import comparison, paired, parse_arm, read_folders, seed_table


def features(model: str, spread: float, rng: np.random.Generator, n: int = 60,
             layers=("phi_map", "readout")) -> pd.DataFrame:
    """A model's feature table: live features whose effective episodes centre on `spread`,
    and two dead ones that must not count."""
    rows = []
    for layer in layers:
        eff = rng.lognormal(np.log(spread), 0.3, n)
        top = np.maximum(1, np.round(eff / 4))
        rows += [{"model": model, "layer": layer, "feature": f, "fires": 0.1,
                  "effective_episodes": e, "top_episodes": t, "memorised": bool(t <= 2)}
                 for f, (e, t) in enumerate(zip(eff, top, strict=True))]
        rows += [{"model": model, "layer": layer, "feature": n + f, "fires": 0.0,
                  "effective_episodes": 0.0, "top_episodes": 0, "memorised": False}
                 for f in range(2)]
    return pd.DataFrame(rows)


def write(folder, feats: pd.DataFrame) -> None:
    folder.mkdir(parents=True)
    feats.to_csv(folder / FEATURES, index=False)
    recon = feats[["model", "layer"]].drop_duplicates().assign(
        n_features=62, k=16, fve=0.95, l0=16.0, dead=0.03, action_err=0.1,
        mean_ablation_err=1.0, recovered=0.9, loss_first=1.0, loss_last=0.1, kept=True)
    recon.to_csv(folder / RECON, index=False)


def arms_table(gap: float, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    return pd.concat([features(f"tap_s{s}", 20 * (1 + gap), rng) for s in range(3)]
                     + [features(f"bc_s{s}", 20.0, rng) for s in range(3)], ignore_index=True)


ARMS = {"tap": ["tap_s0", "tap_s1", "tap_s2"], "bc": ["bc_s0", "bc_s1", "bc_s2"]}


def test_a_planted_gap_is_found_and_equal_arms_are_not_told_apart():
    per_seed, over = comparison(arms_table(gap=1.0), ARMS, "bc", boot=500)
    eff = over[over["stat"] == "median_effective_episodes"]
    assert set(eff.layer) == {"phi_map", "readout"} and (eff.seeds == 3).all()
    assert (eff.hier_lo > 0).all() and (eff.seeds_same_sign == 3).all()
    assert eff.mean_diff.between(10, 30).all()  # about 20: 40 against 20
    rows = per_seed[per_seed["stat"] == "median_effective_episodes"]
    assert (rows["lo"] <= rows["diff"]).all() and (rows["diff"] <= rows["hi"]).all()
    _, same = comparison(arms_table(gap=0.0, seed=1), ARMS, "bc", boot=500)
    same = same[same["stat"] == "median_effective_episodes"]
    assert ((same.hier_lo < 0) & (same.hier_hi > 0)).all()


def test_seed_table_counts_live_features_only_and_pairs_by_position():
    feats = arms_table(gap=1.0)
    table = seed_table(feats, ARMS)
    assert len(table) == 12 and (table.live == 60).all()
    rows, over = paired(feats, ["tap_s2", "tap_s0"], ["bc_s0", "bc_s1"], "readout", boot=200)
    assert list(rows.model) == ["tap_s2", "tap_s0"] and list(rows.baseline) == ["bc_s0", "bc_s1"]
    assert over["seeds"] == 2
    with pytest.raises(ConfigError, match="no dictionaries"):
        seed_table(feats, {"tap": ["tap_s9"]})
    with pytest.raises(ConfigError):
        parse_arm("tap")
    with pytest.raises(ConfigError):
        parse_arm("tap=a,a")


def test_the_cli_reads_several_folders_and_refuses_a_model_twice(tmp_path, capsys):
    feats = arms_table(gap=1.0)
    for s in range(3):
        write(tmp_path / f"s{s}", feats[feats.model.str.endswith(f"_s{s}")])
    dirs = [str(tmp_path / f"s{s}") for s in range(3)]
    assert len(read_folders(dirs)[1]) == len(feats)
    argv = ["compare", "--arm", "tap=tap_s0,tap_s1,tap_s2", "bc=bc_s0,bc_s1,bc_s2",
            "--dir", *dirs, "--boot", "200", "--out", str(tmp_path / "out")]
    assert run(argv, "tap features") == 0
    text = capsys.readouterr().out
    assert "Against bc, over seeds" in text and "tap_s2" in text
    over = pd.read_csv(tmp_path / "out" / "over_seeds.csv")
    assert (over[over["stat"] == "median_effective_episodes"].hier_lo > 0).all()
    write(tmp_path / "again", feats[feats.model == "tap_s0"])
    with pytest.raises(ConfigError, match="in both"):
        read_folders([dirs[0], str(tmp_path / "again")])
