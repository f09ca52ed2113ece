"""`tap data export-lerobot` then `tap data import-lerobot`: the command line round trip."""

from __future__ import annotations

import numpy as np

from tap_core.cli import main
from tap_core.data.episode import list_episodes, read_episode


def test_export_then_import_round_trips_actions_and_instructions(square_data, tmp_path, capsys):
    dataset = tmp_path / "lerobot"
    assert main(["data", "export-lerobot", "--episodes", str(square_data), "--out",
                 str(dataset), "--codec", "h264"]) == 0
    assert (dataset / "meta" / "info.json").is_file()
    back = tmp_path / "back"
    assert main(["data", "import-lerobot", str(dataset), "--out", str(back)]) == 0
    assert "imported 34 of 34 episodes" in capsys.readouterr().out
    before = [read_episode(p) for p in list_episodes(square_data)]
    after = [read_episode(p) for p in list_episodes(back)]
    assert len(after) == len(before)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.instruction == b.instruction and a.frames.shape == b.frames.shape


def test_import_of_a_folder_that_is_no_dataset_is_one_error_line(tmp_path, capsys):
    assert main(["data", "import-lerobot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tap data: error:") and "info.json" in err
