"""The parquet files of a LeRobot dataset: the one module that imports pyarrow (and pandas).

export and import_ import it at call time, so that `import tap_core.data.lerobot` stays cheap.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tap_core.data.lerobot.format import EPISODES_META_DIR, confined
from tap_core.errors import ConfigError, DataError

ArrowException = pa.ArrowException


# ----- writing -----------------------------------------------------------------------------------
def write_data(episodes: Sequence[Mapping[str, np.ndarray]], path: Path) -> None:
    """The frame columns of each episode in one data file, one parquet row group per episode
    (as LeRobot writes its data files). A 2-D column becomes a fixed-size list of float32."""
    table = pa.concat_tables([_frame_table(columns) for columns in episodes])
    path.parent.mkdir(parents=True, exist_ok=True)
    ei = table.column("episode_index").to_numpy()
    starts = np.concatenate(([0], np.nonzero(np.diff(ei))[0] + 1))
    stops = np.append(starts[1:], len(ei))
    with pq.ParquetWriter(str(path), table.schema, compression="snappy") as writer:
        for a, b in zip(starts, stops, strict=True):
            writer.write_table(table.slice(int(a), int(b - a)))


def _frame_table(columns: Mapping[str, np.ndarray]):
    arrays = {}
    for name, values in columns.items():
        if values.ndim == 2:
            arrays[name] = pa.FixedSizeListArray.from_arrays(
                pa.array(values.reshape(-1), pa.float32()), values.shape[1])
        elif values.dtype == np.float32:
            arrays[name] = pa.array(values, pa.float32())
        else:
            arrays[name] = pa.array(values)
    return pa.table(arrays)


def write_episodes(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """The episode index: one row per episode, the union of the rows' columns (missing: null)."""
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    try:
        table = pa.table({k: [row.get(k) for row in rows] for k in keys})
    except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
        raise ConfigError(f"episode_columns values of one column must share a type: {err}") from err
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def write_tasks(tasks: Mapping[str, int], path: Path) -> None:
    """meta/tasks.parquet: task_index by the task string, the pandas index LeRobot reads back."""

    df = pd.DataFrame({"task_index": list(tasks.values())},
                      index=pd.Index(list(tasks), name="task"))
    df.to_parquet(path)


# ----- reading -----------------------------------------------------------------------------------
def read_parquet(path: Path):
    if not path.is_file():
        raise DataError(f"{path} is missing")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises several types for a corrupt file
        raise DataError(f"{path} is not a readable parquet file: {err}") from err


def _task_column(table) -> str | None:
    return next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)


def task_index(path: Path) -> dict[int, str]:
    """task_index -> task string, from meta/tasks.parquet."""
    table = read_parquet(path)
    col = _task_column(table)
    if col is None or "task_index" not in table.column_names:
        raise DataError(f"{path} lacks the 'task' index or the 'task_index' column")
    return {int(i): str(s) for i, s in zip(table.column("task_index").to_pylist(),
                                           table.column(col).to_pylist(), strict=True)}


def task_names(path: Path) -> list[str]:
    """The task strings of meta/tasks.parquet (none if it names no task column)."""
    table = read_parquet(path)
    col = _task_column(table)
    return [str(t) for t in table.column(col).to_pylist()] if col else []


def episodes_table(root: Path):
    """The episode index of the dataset at `root`, all its files in one table."""
    files = [confined(root, f)
             for f in sorted((root / EPISODES_META_DIR).glob("chunk-*/file-*.parquet"))]
    if not files:
        raise DataError(f"{root / EPISODES_META_DIR} holds no "
                        "chunk-XXX/file-XXX.parquet: the episode index is missing")
    tables = [read_parquet(f) for f in files]
    try:
        table = pa.concat_tables(tables, promote_options="permissive")
    except pa.ArrowInvalid as err:
        raise DataError(f"episode files under {root / EPISODES_META_DIR} disagree: {err}") from err
    for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
        if col not in table.column_names:
            raise DataError(f"{files[0]} lacks the column {col!r}")
    return table


class DataFiles:
    """The frames of one episode from the data files, with one file in memory at a time
    (episodes are read in order)."""

    def __init__(self) -> None:
        self._path: Path | None = None
        self._table = None

    def episode(self, path: Path, episode_index: int):
        """The rows of `episode_index` in the data file `path`, by frame_index."""
        if path != self._path:
            self._path = self._table = None
            self._table = read_parquet(path)
            self._path = path
        table = self._table
        for col in ("episode_index", "frame_index", "action"):
            if col not in table.column_names:
                raise DataError(f"{path} lacks the column {col!r}")
        sub = table.filter(pc.equal(table.column("episode_index"), episode_index))
        return sub.sort_by("frame_index")
