"""Read LeRobot data sets (e.g. `lerobot/pusht`) from their parquet files, without the `lerobot` package.

LeRobot v3.0 keeps `meta/info.json` (`codebase_version`, `fps`, `features` {name: {dtype, shape}}, ...),
`meta/stats.json`, `meta/episodes/chunk-000/file-000.parquet` and the frames in `data/chunk-XXX/file-YYY.parquet`,
several episodes per file, one row per frame: `observation.state` (a list of floats), `action`,
`episode_index`, `frame_index`, `index` (global frame number), `timestamp` and optionally `next.reward`,
`next.done`, `next.success`. v2.x has the same columns with one file per episode
(`data/chunk-000/episode_000000.parquet`), so both read the same way: every data file, rows sorted by `index`.

Push-T caveat: `lerobot/pusht`'s `observation.state` is only the 2-D agent position, so it does not match the
5-D Push-T state task (the dimension check reports that); `lerobot/pusht_keypoints` adds the block's keypoints
as `observation.environment_state`, selectable through `obs_keys`.
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

SUPPORTED_VERSIONS = ("v2.", "v3.")
BOOKKEEPING_COLUMNS = ("episode_index", "frame_index", "index", "timestamp", "task_index")


def _read_info(path: str) -> dict:
    info_path = os.path.join(path, "meta", "info.json")
    if not os.path.isfile(info_path):
        raise OGPOError(
            f"LeRobot data set not found: expected {info_path}. Download it with "
            f"`huggingface-cli download --repo-type dataset lerobot/pusht --local-dir {path}` and pass that dir."
        )
    try:
        with open(info_path) as f:
            info = json.load(f)
    except ValueError as exc:
        raise OGPOError(f"{info_path} is not valid JSON; download the data set again.") from exc
    version = str(info.get("codebase_version", "unknown"))
    if not version.startswith(SUPPORTED_VERSIONS):
        raise OGPOError(
            f"{path} is a LeRobot {version} data set; only v2.x and v3.x are read. Convert it with LeRobot's "
            f"scripts (lerobot/datasets/v2/convert_dataset_v1_to_v2.py, then "
            f"lerobot/datasets/v30/convert_dataset_v21_to_v30.py) or download the current version from the hub."
        )
    return info


def _column(table: pa.Table, name: str) -> np.ndarray:
    """A column as [rows, width]: list (or nested list) cells are flattened into the row."""
    column = table.column(name).combine_chunks()
    while isinstance(column, (pa.ListArray, pa.LargeListArray, pa.FixedSizeListArray)):
        column = column.flatten()
    values = column.to_numpy(zero_copy_only=False)
    if len(values) % len(table):
        raise OGPOError(f"column `{name}` has cells of different lengths; LeRobot features have a fixed shape.")
    return values.reshape(len(table), -1)


def read_lerobot(path: str | os.PathLike, obs_keys: tuple[str, ...] = ("observation.state",)) -> DemoSet:
    """Load a LeRobot v3.x (or v2.x) data set dir; observations concatenate the `obs_keys` columns in order.

    Rewards come from `next.reward` (0 when absent), success[e] from any `next.success` in the episode (True
    when absent: LeRobot data sets are recorded demonstrations). `env_meta` is `meta/info.json`.
    """
    path = os.fspath(path)
    info = _read_info(path)
    files = sorted(glob.glob(os.path.join(path, "data", "*", "*.parquet")))
    if not files:
        raise OGPOError(f"{path} has meta/info.json but no data/chunk-*/*.parquet files; the download is incomplete.")
    wanted = [*obs_keys, "action", "episode_index", "index", "next.reward", "next.success"]
    try:
        tables = [pq.read_table(f, columns=[c for c in wanted if c in pq.read_schema(f).names]) for f in files]
        table = pa.concat_tables(tables)
    except (OSError, pa.ArrowException) as exc:
        raise OGPOError(f"{path}: a data parquet file is unreadable or the files disagree on columns "
                        f"({exc}); download the data set again.") from exc
    if len(table) == 0:
        raise OGPOError(f"{path}: the data parquet files hold no frames; the download is incomplete.")
    missing = [c for c in (*obs_keys, "action", "episode_index", "index") if c not in table.column_names]
    if missing:
        features = [name for name in info.get("features", {}) if name not in BOOKKEEPING_COLUMNS]
        raise OGPOError(
            f"{path}: the data files lack column(s) {', '.join(missing)}; its features are {', '.join(features)}. "
            f"Pass obs_keys= a tuple of those (e.g. ('observation.state', 'observation.environment_state'))."
        )

    table = table.take(pa.array(np.argsort(_column(table, "index")[:, 0], kind="stable")))
    episode = _column(table, "episode_index")[:, 0]  # [N]
    ends = np.append(np.flatnonzero(np.diff(episode) != 0) + 1, len(episode))  # [E]
    if len(np.unique(episode)) != len(ends):
        raise OGPOError(f"{path}: frames of one episode are not contiguous in `index`; the data set is damaged.")
    starts = np.concatenate([[0], ends[:-1]])
    observations = np.concatenate([_column(table, key) for key in obs_keys], axis=1)  # [N, O]
    if "next.reward" in table.column_names:
        rewards = _column(table, "next.reward")[:, 0]
    else:
        rewards = np.zeros(len(table), dtype=np.float32)
    if "next.success" in table.column_names:
        success = np.maximum.reduceat(_column(table, "next.success")[:, 0].astype(bool), starts)
    else:
        success = np.ones(len(ends), dtype=bool)
    source = f"{path} (LeRobot {info['codebase_version']}, obs {' + '.join(obs_keys)})"
    return DemoSet(observations, _column(table, "action"), rewards, ends, success, source, info)
