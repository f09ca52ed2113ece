"""Tables never pool seed splits silently: a split filter in every builder, a refusal for
mixed rows without one, and the report's header naming the split it shows."""

from __future__ import annotations

import pandas as pd
import pytest

from tap_core.errors import ConfigError
from tap_core.evaluation.tables.report import report_markdown
from tap_core.evaluation.tables.splits import default_split, split_caption
from tap_core.evaluation.tables.success import (
    format_tables,
    rate_table,
    real_world_table,
    scenario_table,
    simpler_table,
)
from tap_core.store import read_results
from tap_core.workspace import FIXTURES


def _rows() -> pd.DataFrame:
    """Real-world rows: test all successes, val all failures, unsplit half and half."""
    rows = []
    for split, seeds, success in (("test", range(30000, 30004), True),
                                  ("val", range(20000, 20004), False),
                                  (None, range(1000, 1004), None)):
        for seed in seeds:
            rows.append(dict(model="tap_stage2", task="push_pumpkin_left", scenario="standard",
                             split=split, seed=seed, partial=True,
                             success=seed % 2 == 0 if success is None else success))
    return pd.DataFrame(rows)


def test_mixed_rows_are_refused_without_a_split() -> None:
    df = _rows()
    for build in (real_world_table, simpler_table, scenario_table,
                  format_tables):
        with pytest.raises(ConfigError, match=r"several seed splits \(test, unsplit, val\)"):
            build(df)


def test_split_filter_picks_its_rows() -> None:
    df = _rows()
    rates = {split: real_world_table(df, split=split)["rate"].tolist()
             for split in ("test", "val", "unsplit", "all")}
    assert rates == {"test": [100.0], "val": [0.0], "unsplit": [50.0], "all": [50.0]}
    assert real_world_table(df, split="all")["trials"].tolist() == [12]
    with pytest.raises(ConfigError, match="split 'train' is not one of test, val, unsplit, all"):
        real_world_table(df, split="train")
    # grouping by split is not silent pooling
    by = rate_table(df.fillna({"split": "unsplit"}), ["split", "model"])
    assert dict(zip(by["split"], by["rate"], strict=True)) == {"test": 100.0, "val": 0.0,
                                                                "unsplit": 50.0}


def test_default_split_and_caption() -> None:
    df = _rows()
    assert default_split(df) == "test"
    assert default_split(df[df["split"] != "test"]) == "all"
    assert split_caption(df, "test") == "Split shown: test: seeds 30000-39999; 4 rows."
    assert split_caption(df, "all") == (
        "Split shown: all, the splits pooled (test 4, val 4, unsplit 4 rows).")
    old = df[df["split"].isna()].drop(columns="split")  # rows of a store before splits
    assert split_caption(old, "all").startswith("Split shown: all (every row unsplit): "
                                                       "seeds from 1000")


def test_report_markdown_names_its_split_and_is_unchanged_without_one() -> None:
    df = read_results(f"sqlite:///{FIXTURES / 'results.db'}")
    plain = report_markdown(df, FIXTURES / "paper", fixtures=FIXTURES)
    shown = report_markdown(df, FIXTURES / "paper", split="all", fixtures=FIXTURES)
    caption = split_caption(df, "all")
    assert caption not in plain and shown == plain.replace("._\n\n", f"._\n\n{caption}\n\n", 1)
