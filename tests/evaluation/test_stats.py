"""The across-seed statistics: the hierarchical bootstrap and McNemar's paired test, on data
with known answers."""

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binomtest

from tap_core.evaluation.stats import (
    EXACT_BELOW,
    hierarchical_bootstrap,
    mcnemar,
    mcnemar_counts,
    mcnemar_pairs,
)
from tap_core.evaluation.tables.paper import real_world_markdown, simpler_markdown
from tap_core.evaluation.tables.report import headline_markdown
from tap_core.evaluation.tables.success import format_tables
from tap_core.evaluation.tables.train_seeds import (
    UNTAGGED,
    has_train_seeds,
    paired_table,
    seed_summary,
    with_train_seeds,
)


def rows(rates: dict[int, float], n: int = 40, task: str = "t", scenario: str = "standard"):
    """n trials per training seed, the first round(rate * n) of them successes."""
    return pd.DataFrame([dict(train_seed=s, task=task, scenario=scenario, seed=30000 + i,
                              trial=i, success=i < round(rate * n))
                         for s, rate in rates.items() for i in range(n)])


def test_one_seed_is_the_ordinary_bootstrap_over_trials():
    df = rows({0: 0.5}, n=40)
    got = hierarchical_bootstrap(df, n_boot=2000, rng=7)
    values = df["success"].to_numpy(float)
    ref = values[np.random.default_rng(7).integers(0, 40, size=(2000, 40))].mean(axis=1)
    low, high = np.quantile(ref, [0.025, 0.975])
    assert got.mean == 0.5 and got.n_seeds == 1 and got.trials == 40
    assert (got.low, got.high) == pytest.approx((low, high))
    # and it is what the normal approximation says: 0.5 +- 1.96 * sqrt(0.25 / 40)
    assert got.low == pytest.approx(0.5 - 1.96 * np.sqrt(0.25 / 40), abs=0.03)
    # no seed column: one seed
    assert hierarchical_bootstrap(df.drop(columns="train_seed"), rng=7) == got.__class__(
        got.mean, got.low, got.high, {None: 0.5}, 40)


def test_the_interval_widens_with_the_spread_of_the_seeds():
    alike = hierarchical_bootstrap(rows({0: 0.5, 1: 0.5, 2: 0.5}))
    spread = hierarchical_bootstrap(rows({0: 0.2, 1: 0.5, 2: 0.8}))
    assert alike.mean == pytest.approx(0.5) and spread.mean == pytest.approx(0.5)
    assert spread.per_seed == {0: 0.2, 1: 0.5, 2: 0.8}
    assert spread.high - spread.low > 2 * (alike.high - alike.low)
    assert spread.low < 0.3 and spread.high > 0.7
    # three seeds of 40 trials each are tighter than one seed of 40 at the same rate
    one = hierarchical_bootstrap(rows({0: 0.5}))
    assert alike.high - alike.low < one.high - one.low


def test_seeds_without_trial_noise_resample_only_the_seeds():
    got = hierarchical_bootstrap(rows({0: 0.0, 1: 1.0}), n_boot=4000)
    # each replicate draws two seeds: means 0, 0.5 or 1 with chance 1/4, 1/2, 1/4
    assert (got.low, got.high) == (0.0, 1.0) and got.mean == 0.5


def test_strata_average_their_means_and_are_resampled_apart():
    """A seed's rate over strata is the mean of the strata's rates, whatever their sizes; a
    stratum of all successes stays all successes in every replicate."""
    df = pd.concat([rows({0: 1.0}, n=10, scenario="a"), rows({0: 0.5}, n=40, scenario="b")])
    got = hierarchical_bootstrap(df, strata=("scenario",))
    assert got.mean == pytest.approx(0.75)  # not the pooled 30 / 50 = 0.6
    assert got.low >= 0.5 and got.high <= 1.0
    pooled = hierarchical_bootstrap(df)
    assert pooled.mean == pytest.approx(0.6)


def test_the_bootstrap_is_reproducible_and_ignores_missing_values():
    df = rows({0: 0.3, 1: 0.6})
    assert hierarchical_bootstrap(df, rng=1) == hierarchical_bootstrap(df, rng=1)
    assert hierarchical_bootstrap(df, rng=1) != hierarchical_bootstrap(df, rng=2)
    with_nan = pd.concat([df, df.head(3).assign(success=np.nan)])
    assert hierarchical_bootstrap(with_nan, rng=1) == hierarchical_bootstrap(df, rng=1)
    empty = hierarchical_bootstrap(df.iloc[:0])
    assert np.isnan(empty.mean) and empty.n_seeds == 0


def test_identical_arms_have_p_one():
    a = rows({0: 0.4, 1: 0.7})
    test = mcnemar(a, a.copy())
    assert test.pooled.pvalue == 1.0 and test.pooled.discordant == 0
    assert test.pooled.pairs == 80 and set(test.per_seed) == {0, 1}
    assert all(t.pvalue == 1.0 and t.exact for t in test.per_seed.values())


def test_all_discordant_pairs_give_a_small_exact_p():
    a = rows({0: 1.0}, n=12)
    b = a.assign(success=False)
    test = mcnemar(a, b)
    t = test.per_seed[0]
    assert (t.pairs, t.a_only, t.b_only, t.exact) == (12, 12, 0, True)
    assert t.pvalue == pytest.approx(2 * 0.5 ** 12)  # the exact binomial, two-sided
    assert t.pvalue == pytest.approx(binomtest(12, 12, 0.5).pvalue)
    # symmetric in the arms
    assert mcnemar(b, a).pooled.pvalue == t.pvalue and mcnemar(b, a).pooled.b_only == 12


def test_pairs_are_matched_on_the_episode_not_on_row_order():
    a = rows({0: 0.5}, n=20)
    b = a.iloc[::-1].reset_index(drop=True)  # the same outcomes, shuffled rows
    assert mcnemar(a, b).pooled.discordant == 0
    # an episode only one arm ran is left out
    assert mcnemar(a, b.iloc[1:]).pooled.pairs == 19


def test_pooling_sums_the_discordant_pairs_of_the_seeds():
    a = pd.concat([rows({0: 0.6}, n=20), rows({1: 0.8}, n=20)])
    b = pd.concat([rows({0: 0.4}, n=20), rows({1: 0.5}, n=20)])
    test = mcnemar(a, b)
    assert [(t.a_only, t.b_only) for t in test.per_seed.values()] == [(4, 0), (6, 0)]
    assert (test.pooled.a_only, test.pooled.b_only, test.pooled.pairs) == (10, 0, 40)
    assert test.pooled.pvalue == pytest.approx(binomtest(10, 10, 0.5).pvalue)
    # pooled evidence is stronger than either seed's alone
    assert test.pooled.pvalue < min(t.pvalue for t in test.per_seed.values())
    # a seed one arm lacks is not paired
    assert set(mcnemar(a, b[b.train_seed == 0]).per_seed) == {0}


def test_many_discordant_pairs_use_the_chi_square():
    big = mcnemar_counts(30, 10, 100)
    assert not big.exact and big.pvalue == pytest.approx(0.00266, abs=1e-4)  # (|30-10|-1)^2/40
    small = mcnemar_counts(EXACT_BELOW - 1, 0, 100)
    assert small.exact
    assert mcnemar_pairs([True, False, True], [True, True, False]).discordant == 2
    with pytest.raises(ValueError, match="one shape"):
        mcnemar_pairs([True], [True, False])


# ----------------------------------------------------------------------------- the tables
def seeded_store_rows() -> pd.DataFrame:
    """Test rows of tap_stage2 and standard_bc at two training seeds and the expert: the
    real-world tasks in two scenarios and the SIMPLER four, 10 trials each."""
    from tap_core.evaluation.protocol import REAL_WORLD_TASKS, SIMPLER_TASKS

    cells = [(t, s) for t in REAL_WORLD_TASKS for s in ("standard", "viewpoint")]
    cells += [(t, "standard") for t in SIMPLER_TASKS if t not in REAL_WORLD_TASKS]
    rate = {"tap_stage2@seed0": 0.2, "tap_stage2@seed1": 0.4, "standard_bc@seed0": 0.6,
            "standard_bc@seed1": 0.8, "expert": 1.0}
    return pd.DataFrame([dict(model=m, task=t, scenario=s, seed=30000 + i, trial=i,
                              success=i < round(10 * r), partial=True, split="test",
                              suggestion_category="semantic")
                         for m, r in rate.items() for t, s in cells for i in range(10)])


def test_tables_of_several_training_seeds_show_the_mean_interval_and_each_seed(tmp_path):
    from tap_core.workspace import FIXTURES

    df = seeded_store_rows()
    assert has_train_seeds(df) and not has_train_seeds(
        df[df.model == "expert"])
    arms = with_train_seeds(df)
    assert set(zip(arms.model, arms.train_seed, strict=True)) == {
        ("tap_stage2", 0), ("tap_stage2", 1), ("standard_bc", 0), ("standard_bc", 1),
        ("expert", UNTAGGED)}
    summary = seed_summary(df)
    row = summary[(summary.metric == "real_world") & (summary.model == "tap_stage2")
                  & (summary.task == "push_pumpkin_left")
                  & (summary.scenario == "standard")].iloc[0]
    assert row.seeds == 2 and row["mean"] == pytest.approx(30.0) and row.trials == 20
    assert row.ci_low < 30 < row.ci_high and row.per_seed == '{"0": 20.0, "1": 40.0}'
    avg = summary[summary.metric == "simpler_avg_all"].set_index("model")
    assert avg.loc["standard_bc", "mean"] == pytest.approx((80 + 90) / 2)  # (partial + entire)/2
    paired = paired_table(df)
    pooled = paired[paired.train_seed == "pooled"].set_index("episodes")
    # BC succeeds on every trial TAP does and on 4 more per cell
    assert pooled.loc["SIMPLER four", "a_only"] == 0
    assert pooled.loc["SIMPLER four", "b_only"] == 2 * 4 * 4
    assert pooled.loc["SIMPLER four", "pvalue"] < 1e-6
    text = real_world_markdown(df, FIXTURES / "paper")
    assert "| push_pumpkin_left | standard | tap_stage2 | 2 | 30 [" in text
    assert "s0 20, s1 40 (10 each)" in text and "| expert | 1 seed |" in text
    assert "| put_carrot_on_plate | pooled | 40 | 0 | 16 |" in text
    sim = simpler_markdown(df, FIXTURES / "paper")
    assert "| ours: standard_bc | 2 |" in sim and "paper: Standard BC | - |" in sim
    assert "| SIMPLER four | s1 | 40 | 0 | 16 |" in sim
    assert "(2 seeds)" in headline_markdown(df)
    assert "Across training seeds" in format_tables(df)


def test_rows_of_one_training_run_keep_the_single_seed_tables():
    from tap_core.store import read_results
    from tap_core.workspace import FIXTURES

    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    assert not has_train_seeds(df)
    text = real_world_markdown(df, FIXTURES / "paper")
    assert text.startswith("| task | scenario | model | ours: success % [Wilson 95%] (n) |")
    assert "McNemar" not in text and "Across training seeds" not in format_tables(df)
    # one seed tagged: the seed tables, marked
    one = df.assign(model=[m if m == "expert" else f"{m}@seed4" for m in df.model])
    marked = real_world_markdown(one, FIXTURES / "paper")
    assert "| tap_stage2 | 1 seed |" in marked and "s4 " in marked
