"""Read and write diffusion_policy's zarr replay buffer (the Push-T data set `pusht_cchi_v7_replay.zarr`).

The buffer is a zarr group (format 2 in the public file) with per-step arrays concatenated over episodes under
`data/` (Push-T: `state (N, 5)` = agent x, y, block x, y, angle; `action (N, 2)` = target agent position;
`keypoint (N, 9, 2)`; `img (N, 96, 96, 3)`) and `meta/episode_ends (E,)`, the exclusive end of each episode.
`state` and `action` are always read; `img` only when asked (`images=True`), since decompressing the public
file's 25,650 frames takes a while. Its `img` is float32 holding whole 0-255 pixel values (LeRobot's Push-T port
notes the same), read as uint8 into `images["image"]`. diffusion_policy also saves buffers as a zip of the same
store (`.zarr.zip`), which is read too.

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
IMAGE_ARRAY = "data/img"
IMAGE_CAMERA = "image"
"""The layout has one unnamed camera; its frames are `DemoSet.images[IMAGE_CAMERA]`."""
IMAGE_CHUNK = 100
"""Frames per written chunk of `data/img` (27 KB each at 96x96): small enough to read a few steps cheaply."""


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


def _as_pixels(block: np.ndarray, path: str) -> np.ndarray:
    """Frames of `data/img` as uint8, refusing values that are not whole 0-255 pixels (e.g. images scaled to [0, 1],
    which a plain cast would turn black)."""
    if block.dtype == np.uint8:
        return block
    low, high = float(block.min()), float(block.max())
    if low < 0 or high > 255 or not np.array_equal(block, np.round(block)):
        hint = "; these look scaled to [0, 1]: multiply them by 255" if high <= 1 else ""
        raise OGPOError(f"{path}: {IMAGE_ARRAY} holds {block.dtype} values in [{low:g}, {high:g}], not whole 0-255 "
                        f"pixel values (uint8, or floats as in the public Push-T file){hint}.")
    return block.astype(np.uint8)


def _read_images(root: zarr.Group, path: str) -> np.ndarray:
    """`data/img` as [N, H, W, 3] uint8, converted one chunk of frames at a time: the public file's float32 frames
    would take 2.8 GB at once, four times the uint8 result."""
    array = root.get(IMAGE_ARRAY)
    if not isinstance(array, zarr.Array):
        raise OGPOError(
            f"{path} has no {IMAGE_ARRAY} array, so images=True cannot read camera frames: it is a low-dim replay "
            f"buffer (ogpo's own pusht-keypoints demos store none). Use the image replay buffer "
            f"pusht_cchi_v7_replay.zarr, or read without images."
        )
    if array.ndim != 4 or array.shape[-1] != 3:
        raise OGPOError(f"{path}: {IMAGE_ARRAY} has shape {array.shape}; RGB frames are [N, H, W, 3].")
    frames = np.empty(array.shape, dtype=np.uint8)  # [N, H, W, 3]
    rows = array.chunks[0]
    for start in range(0, array.shape[0], rows):
        frames[start:start + rows] = _as_pixels(array[start:start + rows], path)
    return frames


def read_diffusion_policy_zarr(path: str | os.PathLike, images: bool = False) -> DemoSet:
    """Load `data/state` as observations and `data/action` as actions, split at `meta/episode_ends`; with `images`,
    also `data/img` as `images["image"]` ([N, H, W, 3] uint8).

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
        images={IMAGE_CAMERA: _read_images(root, path)} if images else None,
    )


def _single_camera(demos: DemoSet, path: str) -> np.ndarray | None:
    """The frames to store as `data/img`, or None without images; the layout holds one camera."""
    if not demos.images:
        return None
    if len(demos.images) > 1:
        raise OGPOError(
            f"cannot write {path}: the diffusion_policy layout holds one camera ({IMAGE_ARRAY}), but the "
            f"demonstrations have {', '.join(demos.images)}. Keep one with "
            f"`dataclasses.replace(demos, images={{name: demos.images[name]}})`, or write a robomimic .hdf5."
        )
    return next(iter(demos.images.values()))


def write_diffusion_policy_zarr(path: str | os.PathLike, demos: DemoSet) -> None:
    """Write `demos` as a zarr format 2 store `path` with `data/state`, `data/action` and `meta/episode_ends`.

    `data/state` is the simulator state: `demos.sim_states` where the demos carry them (Push-T keypoint episodes,
    whose observations are computed from it), else the observations. Rewards are not stored (the layout has none).
    `demos.images` with one camera become `data/img`, as uint8: the same 0-255 values as the public file's float32
    in a quarter of the space (diffusion_policy's image data set divides by 255 either way). The store appears at
    `path` only once complete; an existing store there is replaced.
    """
    path = os.fspath(path)
    if not demos.success.all():
        raise OGPOError(
            f"cannot write {path}: episodes {np.flatnonzero(~demos.success)[:5].tolist()} are unsuccessful, but "
            f"this layout has no success flags and is read back as all successful. Keep the successful ones with "
            f"`demos.select_episodes(demos.success)`."
        )
    frames = _single_camera(demos, path)  # [N, H, W, 3] or None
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
        if frames is not None:
            root.create_array(IMAGE_ARRAY, data=frames, chunks=(min(len(frames), IMAGE_CHUNK), *frames.shape[1:]))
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
