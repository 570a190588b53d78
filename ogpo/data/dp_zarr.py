"""Read and write diffusion_policy's zarr replay buffer (the Push-T data set `pusht_cchi_v7_replay.zarr`).

The buffer is a zarr group (format 2 in the public file) with per-step arrays concatenated over episodes under
`data/` (Push-T: `state (N, 5)` = agent x, y, block x, y, angle; `action (N, 2)` = target agent position;
`keypoint (N, 9, 2)`; `img (N, 96, 96, 3)`) and `meta/episode_ends (E,)`, the exclusive end of each episode.
Only `state` and `action` are read, so the images are never decompressed. diffusion_policy also saves buffers
as a zip of the same store (`.zarr.zip`), which is read too.

The file has no rewards or success flags. Its episodes are human demonstrations that finished the task, so the
reader sets rewards to 0 and marks every episode successful, and the writer refuses unsuccessful episodes
rather than store them as if they had succeeded.
"""

from __future__ import annotations

import os
import shutil
import uuid
import zipfile

import numpy as np
import zarr

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

REQUIRED_ARRAYS = ("data/state", "data/action", "meta/episode_ends")


def _open(path: str) -> zarr.Group:
    if not os.path.exists(path):
        raise OGPOError(
            f"demonstration store not found: expected a diffusion_policy zarr at {path}. Download Push-T's "
            f"`pusht.zip` from diffusion_policy's data page (it holds pusht/pusht_cchi_v7_replay.zarr), unzip it "
            f"and pass the .zarr directory."
        )
    store = zarr.storage.ZipStore(path, mode="r") if os.path.isfile(path) else path
    try:
        return zarr.open_group(store, mode="r")
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise OGPOError(f"{path} is not a readable zarr group (damaged, or not a zarr store at all); "
                        f"pass the .zarr directory of a diffusion_policy replay buffer.") from exc


def read_diffusion_policy_zarr(path: str | os.PathLike) -> DemoSet:
    """Load `data/state` as observations and `data/action` as actions, split at `meta/episode_ends`.

    Rewards are all 0 and every episode is marked successful: the file stores neither, and its episodes are
    completed human demonstrations.
    """
    path = os.fspath(path)
    root = _open(path)
    missing = [key for key in REQUIRED_ARRAYS if not isinstance(root.get(key), zarr.Array)]
    if missing:
        raise OGPOError(
            f"{path} lacks the array(s) {', '.join(missing)}; a diffusion_policy replay buffer needs "
            f"{', '.join(REQUIRED_ARRAYS)} (top-level groups here: {', '.join(sorted(root.group_keys())) or 'none'})."
        )
    state = root["data/state"][:]  # [N, O]
    action = root["data/action"][:]  # [N, A]
    episode_ends = root["meta/episode_ends"][:]  # [E]
    num_steps = len(state)
    return DemoSet(
        state.reshape(num_steps, -1), action.reshape(len(action), -1), np.zeros(num_steps, dtype=np.float32),
        episode_ends, np.ones(len(episode_ends), dtype=bool),
        f"{path} (diffusion_policy zarr; no rewards stored: rewards 0, every episode successful)",
    )


def write_diffusion_policy_zarr(path: str | os.PathLike, demos: DemoSet) -> None:
    """Write `demos` as a zarr format 2 store `path` with `data/state`, `data/action` and `meta/episode_ends`.

    `data/state` is the simulator state: `demos.sim_states` where the demos carry them (Push-T keypoint episodes,
    whose observations are computed from it), else the observations. Rewards are not stored (the layout has none). The store appears at `path` only once complete; an existing
    store there is replaced.
    """
    path = os.fspath(path)
    if not demos.success.all():
        raise OGPOError(
            f"cannot write {path}: episodes {np.flatnonzero(~demos.success)[:5].tolist()} are unsuccessful, but "
            f"this layout has no success flags and is read back as all successful. Keep the successful ones with "
            f"`demos.select_episodes(demos.success)`."
        )
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp_path = os.path.join(directory, f".{os.path.basename(path)}.{uuid.uuid4().hex}.tmp")
    old_path = tmp_path + ".old"
    try:
        root = zarr.open_group(tmp_path, mode="w-", zarr_format=2)
        state = demos.observations if demos.sim_states is None else demos.sim_states
        root.create_array("data/state", data=np.asarray(state, dtype=np.float32))
        root.create_array("data/action", data=demos.actions)
        root.create_array("meta/episode_ends", data=demos.episode_ends)
        # A directory cannot be swapped in one rename: move an existing store aside, rename, then drop the old.
        if os.path.exists(path):
            os.replace(path, old_path)
        try:
            os.replace(tmp_path, path)
        except BaseException:
            if os.path.exists(old_path):
                os.replace(old_path, path)
            raise
    finally:
        for leftover in (tmp_path, old_path):
            if os.path.isdir(leftover):
                shutil.rmtree(leftover)
            elif os.path.exists(leftover):
                os.unlink(leftover)
