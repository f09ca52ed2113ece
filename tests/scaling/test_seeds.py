"""The training-seed comparison read back from seeds.csv: checks, sentences and the figure."""

from __future__ import annotations

from pathlib import Path

import pytest

from tap_core.errors import AnalysisError
from tap_core.scaling import seeds as sd


def comparison(folder: Path) -> Path:
    """seeds.csv as `tap experiment --train-seeds 0 1` writes it, from store rows of two seeds
    per arm (TAP 20 / 40 %, BC 60 / 80 % entire; every trial a partial success)."""
    from tap_core.evaluation.tables import seed_summary
    from tests.evaluation.test_stats import seeded_store_rows

    path = folder / sd.FILE
    seed_summary(seeded_store_rows()).to_csv(path, index=False)
    return path


def test_the_seed_table_reads_back_and_says_bc_is_ahead_where_the_intervals_part(tmp_path):
    df = sd.read_seeds(comparison(tmp_path))
    lines = sd.describe(df)
    avg_all = next(line for line in lines if line.startswith("SIMPLER Avg-All"))
    # TAP (30 + 100) / 2 = 65, BC (70 + 100) / 2 = 85 per seed pair's mean
    assert "TAP (Stage 2) 65.0%" in avg_all and "Standard BC 85.0%" in avg_all
    assert "over 2 seeds, seeds 60–70" in avg_all
    assert "do not overlap: Standard BC is ahead" in avg_all
    assert any("five-scenario average (push_pumpkin_left)" in line for line in lines)
    fig = sd.seeds_figure(df)
    assert len(fig.axes) == 3  # SIMPLER Avg-All and one five-scenario average per task
    shown = sd.percent_table(df).set_index("model")["per_seed"]
    assert shown["tap_stage2"].str.fullmatch(r"s0 \d+, s1 \d+").all()
    assert (shown["expert"] == "one run 100").all()


def test_one_seed_is_marked_and_overlapping_intervals_tell_nothing_apart(tmp_path):
    df = sd.read_seeds(comparison(tmp_path))
    one = df.assign(seeds=1, per_seed='{"0": 50.0}', ci_low=0.0, ci_high=100.0)
    line = sd.describe(one)[0]
    assert line.count("**1 seed**") == 2 and "not told apart" in line


@pytest.mark.parametrize("change,message", [
    (lambda t: t.replace('"{""0"": 20.0', '"{""0"": ""x""'), "per_seed must map"),
    (lambda t: t.replace('"{""0"": 20.0', '"[1'), "per_seed"),
    (lambda t: t.replace(",2,", ",0,", 1), "seeds and trials"),
    (lambda t: t.replace("metric,", "metrik,", 1), "missing column"),
])
def test_a_malformed_seed_table_is_refused_with_its_reason(tmp_path, change, message):
    path = comparison(tmp_path)
    path.write_text(change(path.read_text()))
    with pytest.raises(AnalysisError, match=message):
        sd.read_seeds(path)


def test_a_third_arm_is_paired_with_both_others_and_shown_beside_them(tmp_path):
    """--phi-only's arm: McNemar against BC and against TAP, its own dots and sentences."""
    import pandas as pd

    from tap_core.evaluation import tables
    from tests.evaluation.test_stats import seeded_store_rows

    rows = seeded_store_rows()
    tap = rows[rows.model.str.startswith("tap_stage2@")]
    phi = tap.assign(model=tap.model.str.replace("tap_stage2", "tap_phi_only"),
                     success=True)  # solves every episode: ahead of both
    df = pd.concat([rows, phi], ignore_index=True)
    paired = tables.paired_tables(df)
    assert list(dict.fromkeys(zip(paired.a, paired.b, strict=True))) == list(tables.ARM_PAIRS)
    pooled = paired[(paired.a == "tap_phi_only") & (paired.b == "tap_stage2")
                    & (paired.train_seed == "pooled") & (paired.episodes == "SIMPLER four")]
    # 4 tasks x 10 trials x 2 seeds, of which TAP solves 2 and 4 of 10 per task
    assert pooled.a_only.item() == 80 - 4 * (2 + 4) and pooled.b_only.item() == 0
    assert tables.paired_markdown(paired).count("paired on the same test episodes") == 3
    path = tmp_path / sd.FILE
    tables.seed_summary(df).to_csv(path, index=False)
    seeds = sd.read_seeds(path)
    line = next(x for x in sd.describe(seeds) if x.startswith("SIMPLER Avg-All"))
    assert "TAP, Stage 1's φ only 100.0%" in line
    assert "The intervals of TAP, Stage 1's φ only and TAP (Stage 2) do not overlap: " \
           "TAP, Stage 1's φ only is ahead" in line
    assert len(sd.seeds_figure(seeds).axes[0].get_xticks()) == 3
