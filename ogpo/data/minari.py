"""Read Minari data sets (the D4RL Kitchen and Adroit data sets the paper trains on) straight from their files.

A Minari data set lives at `<root>/<namespace>/<name>/<name>-vN/data/main_data.hdf5`, with `metadata.json`
(`env_spec`, `dataset_id`, spaces, ...) beside it in `data/` (Minari >= 0.5) or one level up (older versions).
Each episode is a group `episode_<i>` with `observations (T+1, ...)` (one more row than actions: the final
observation is included), `actions (T, A)`, `rewards (T,)`, `terminations (T,)`, `truncations (T,)` and
`infos/...`. Dict observation spaces are nested groups: Franka Kitchen has `observations/observation (T+1, 59)`
plus `observations/achieved_goal/<task>` and `observations/desired_goal/<task>`.

The `minari` package is not needed: it would rebuild the gymnasium env to decode spaces, which this reader has
no use for. `write_minari` writes the same layout, for locally generated episodes (the Kitchen expert's).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import h5py
import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
_EPISODE_NAME = re.compile(r"episode_(\d+)")


def find_main_file(path: str) -> str | None:
    """`main_data.hdf5` for a data-set dir, its `data` dir, or the file itself; None when there is none."""
    for candidate in (os.path.join(path, "data", MAIN_FILE), os.path.join(path, MAIN_FILE), path):
        if os.path.isfile(candidate):
            return candidate
    return None


def _read_metadata(main_file: str) -> dict | None:
    data_dir = os.path.dirname(os.path.abspath(main_file))
    for directory in (data_dir, os.path.dirname(data_dir)):
        candidate = os.path.join(directory, METADATA_FILE)
        if os.path.isfile(candidate):
            try:
                with open(candidate) as f:
                    return json.load(f)
            except ValueError as exc:
                raise OGPOError(f"{candidate} is not valid JSON; download the data set again.") from exc
    return None


def _episode_obs(episode: h5py.Group, obs_key: str, path: str) -> np.ndarray:
    """Observation rows [T+1, O] of one episode: the dataset itself, or the `obs_key` entry of a dict space."""
    if "observations" not in episode:
        raise OGPOError(f"{path}: {episode.name} lacks `observations`; the file is damaged or not a Minari data set.")
    observations = episode["observations"]
    if isinstance(observations, h5py.Group):
        entry = observations.get(obs_key)
        if not isinstance(entry, h5py.Dataset):
            entries = []
            observations.visititems(lambda name, node: entries.append(name) if isinstance(node, h5py.Dataset) else None)
            raise OGPOError(
                f"{path}: {episode.name}/observations is a dict space without an entry `{obs_key}`; pass obs_key= "
                f"one of its entries: {', '.join(sorted(entries))}."
            )
        observations = entry
    rows = observations[()]
    return rows.reshape(len(rows), -1)


def _episode_array(episode: h5py.Group, key: str, path: str) -> np.ndarray:
    if key not in episode:
        raise OGPOError(
            f"{path}: {episode.name} lacks `{key}` (it has {', '.join(sorted(episode))}); a Minari episode needs "
            f"observations, actions, rewards and terminations. The file is damaged or not a Minari data set."
        )
    return episode[key][()]


def read_minari(path: str | os.PathLike, obs_key: str = "observation") -> DemoSet:
    """Load a Minari hdf5 data set; `path` is the data-set dir (`.../complete-v2`), its `data` dir or the file.

    Policy observations are the T states each action was taken from, so each episode's final observation row is
    dropped. Rewards stay as the file has them (Kitchen: subtasks newly completed per step; Adroit: dense).
    success[e] = any `infos/success` of steps 1..T when the episode records it (Adroit; row 0 is the reset), else any termination (Kitchen
    terminates once all its subtasks are done). `env_meta` is `metadata.json` when present.
    """
    path = os.fspath(path)
    main_file = find_main_file(path)
    if main_file is None:
        raise OGPOError(
            f"Minari data set not found: looked for {os.path.join(path, 'data', MAIN_FILE)}, "
            f"{os.path.join(path, MAIN_FILE)} and {path}. Download it with `minari download <dataset_id>` "
            f"(it lands in ~/.minari/datasets/<dataset_id>) and pass that directory."
        )
    try:
        file = h5py.File(main_file, "r")
    except OSError as exc:
        raise OGPOError(f"{main_file} is not a readable hdf5 file (truncated, corrupt or another format); "
                        f"download the data set again.") from exc

    with file:
        names = sorted((name for name in file if _EPISODE_NAME.fullmatch(name)),
                       key=lambda name: int(_EPISODE_NAME.fullmatch(name).group(1)))
        if not names:
            raise OGPOError(f"{main_file} holds no episode_<i> groups (top-level keys: "
                            f"{', '.join(sorted(file)) or 'none'}); it is not a Minari data set.")
        obs, actions, rewards, lengths, success = [], [], [], [], []
        for name in names:
            episode = file[name]
            rows = _episode_obs(episode, obs_key, main_file)  # [T+1, O]
            act = _episode_array(episode, "actions", main_file)  # [T, A]
            reward = _episode_array(episode, "rewards", main_file).reshape(-1)  # [T]
            terminations = _episode_array(episode, "terminations", main_file).reshape(-1)  # [T]
            steps = len(act)
            if steps == 0 or len(rows) != steps + 1 or len(reward) != steps or len(terminations) != steps:
                raise OGPOError(
                    f"{main_file}: {name} has {len(rows)} observations, {steps} actions, {len(reward)} rewards "
                    f"and {len(terminations)} terminations; Minari stores T+1 observations for T >= 1 steps."
                )
            infos = episode.get("infos")
            if isinstance(infos, h5py.Group) and isinstance(infos.get("success"), h5py.Dataset):
                flags = infos["success"][()]
                # Minari records infos at reset and after each step (T+1 rows): the reset row is no success.
                success.append(bool(np.any(flags[1:] if len(flags) == steps + 1 else flags)))
            else:
                success.append(bool(np.any(terminations)))
            obs.append(rows[:-1])
            actions.append(act.reshape(steps, -1))
            rewards.append(reward)
            lengths.append(steps)

    return DemoSet(np.concatenate(obs), np.concatenate(actions), np.concatenate(rewards), np.cumsum(lengths),
                   np.array(success), f"{main_file} (Minari)", _read_metadata(main_file))


EpisodeRecord = Mapping[str, np.ndarray]
"""One episode as Minari stores it: hdf5 paths inside `episode_<i>` ("observations/observation", "actions",
"infos/success", ...) -> arrays; observations and infos have T+1 rows (reset first), the rest T."""
_STEP_KEYS = ("actions", "rewards", "terminations", "truncations")


@dataclass
class MinariDemoSet(DemoSet):
    """A DemoSet that also keeps its episodes' full Minari records, which a DemoSet has no room for (the final
    observation, goal entries, infos), so `write_demos` can write it as a Minari data set."""

    episodes: tuple[EpisodeRecord, ...] = ()


def _check_episode(index: int, episode: EpisodeRecord) -> int:
    """The episode's step count T, after checking it has Minari's keys with T (steps) or T+1 (observations) rows."""
    missing = [key for key in _STEP_KEYS if key not in episode]
    if missing or not any(key.startswith("observations") for key in episode):
        raise OGPOError(f"episode {index} lacks {', '.join(missing) or 'observations'}; a Minari episode needs "
                        f"observations, actions, rewards, terminations and truncations")
    steps = len(episode["actions"])
    for key, value in episode.items():
        rows = steps if key in _STEP_KEYS else steps + 1
        if len(value) != rows:
            raise OGPOError(f"episode {index}: `{key}` has {len(value)} rows, expected {rows} (T = {steps} steps; "
                            f"observations and infos hold T+1 rows, the reset's first)")
    return steps


def write_minari(dataset_dir: str | os.PathLike, episodes: Sequence[EpisodeRecord], metadata: dict) -> Path:
    """Write `episodes` as the Minari data set `dataset_dir` (`<root>/<dataset_id>`): `data/main_data.hdf5` with
    one `episode_<i>` group per episode, and `data/metadata.json` (`metadata` plus total_episodes and
    total_steps). The directory is built beside its destination and renamed into place, so a crash leaves no
    half-written data set; an existing one is replaced."""
    dataset_dir = Path(dataset_dir)
    if not episodes:
        raise OGPOError(f"cannot write the Minari data set {dataset_dir}: there are no episodes")
    lengths = [_check_episode(i, episode) for i, episode in enumerate(episodes)]
    dataset_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{dataset_dir.name}-", dir=dataset_dir.parent))
    try:
        (staging / "data").mkdir()
        with h5py.File(staging / "data" / MAIN_FILE, "w") as file:
            for i, (episode, steps) in enumerate(zip(episodes, lengths)):
                group = file.create_group(f"episode_{i}")
                group.attrs["id"], group.attrs["total_steps"] = i, steps
                for key, value in episode.items():
                    group.create_dataset(key, data=value)  # "a/b" keys make the nested groups
        meta = {**metadata, "total_episodes": len(episodes), "total_steps": int(sum(lengths))}
        (staging / "data" / METADATA_FILE).write_text(json.dumps(meta, indent=2))
        if dataset_dir.exists():
            shutil.rmtree(dataset_dir)
        staging.rename(dataset_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return dataset_dir
