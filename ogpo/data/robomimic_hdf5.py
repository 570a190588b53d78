"""Read and write demonstrations in robomimic's hdf5 layout.

A robomimic file holds one group `data` (attrs `total`: number of samples, `env_args`: JSON with `env_name`,
`type` (1 = robosuite) and `env_kwargs`) and one group per demonstration, `data/demo_<i>` (attr `num_samples`),
with `actions (T, A)`, `states (T, S)` (flattened MuJoCo sim states), `rewards (T,)`, `dones (T,)`,
`obs/<key> (T, d)` and `next_obs/<key> (T, d)`. Optional `mask/<filter>` datasets list demo names as byte
strings (`train`, `valid`, the MH quality splits such as `better_operator_1`), which `filter` selects.

Image data sets (robomimic's `image_v15.hdf5`, made by `dataset_states_to_obs.py --camera_names ...`) add one
`obs/<camera>_image (T, H, W, 3)` uint8 array per camera (robosuite's observation name; frames upright, robosuite's
bottom-up render flipped) and record the cameras in `env_args` (`camera_names`, `camera_heights`, `camera_widths`,
`use_camera_obs`), which robomimic's image policies read to render the same views in their rollouts.

robomimic stores robosuite's sparse reward, 1 on steps where the task is solved and 0 elsewhere. ogpo tasks use
-1 per step until success and 0 on success steps, so the reader converts (0 where the file has 1, else -1) and
the writer converts back, which makes a round trip exact.
"""

from __future__ import annotations

import json
import os
import re

import h5py
import numpy as np

from ogpo import OGPOError
from ogpo.data import replacing
from ogpo.data.demoset import DemoSet

SINGLE_ARM_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
TWO_ARM_KEYS = ("robot1_eef_pos", "robot1_eef_quat", "robot1_gripper_qpos")
OBJECT_KEY = "object"
"""robomimic's low-dim observation order: arm 0 (3 + 4 + 2), arm 1 when present (Transport), then robosuite's
`object-state` (stored as `object`)."""

_DEMO_NAME = re.compile(r"demo_(\d+)")

IMAGE_SUFFIX = "_image"
"""robosuite names a camera's RGB observation `<camera>_image`; robomimic stores it under that name in `obs`."""
IMAGE_COMPRESSION = "gzip"
"""Written image arrays are gzip-compressed (dataset_states_to_obs.py --compress), one chunk per frame so that
reading a window of steps decompresses only those frames; h5py and robomimic decompress transparently."""


def default_obs_keys(obs_group: h5py.Group) -> list[str]:
    """The low-dim keys a policy sees, in robomimic's order; the second arm's keys only when the file has them."""
    arms = SINGLE_ARM_KEYS + (TWO_ARM_KEYS if TWO_ARM_KEYS[0] in obs_group else ())
    return [*arms, OBJECT_KEY]


def _open(path: str) -> h5py.File:
    if os.path.isdir(path):
        raise OGPOError(f"{path} is a directory; pass the path of a robomimic .hdf5 file inside it.")
    if not os.path.isfile(path):
        raise OGPOError(
            f"demonstration file not found: expected a robomimic hdf5 at {path}. Download it with robomimic's "
            f"`download_datasets.py --tasks <task> --dataset_types ph --hdf5_types low_dim` and pass its path."
        )
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise OGPOError(f"{path} is not a readable hdf5 file (truncated, corrupt or another format); "
                        f"download it again.") from exc


def _demo_names(path: str, file: h5py.File, filter: str | None) -> list[str]:
    """Demo group names in numeric order (demo_2 before demo_10), restricted to `mask/<filter>` if given."""
    names = [name for name in file["data"] if _DEMO_NAME.fullmatch(name)]
    if filter is not None:
        masks = file.get("mask")
        available = sorted(masks) if isinstance(masks, h5py.Group) else []
        if filter not in available:
            raise OGPOError(
                f"{path} has no filter {filter!r} (no dataset mask/{filter}); its filters are "
                f"{', '.join(available) or 'none'}. Pass one of them, or no filter to read every demo."
            )
        wanted = {name.decode() if isinstance(name, bytes) else str(name) for name in masks[filter][()]}
        unknown = sorted(wanted - set(names))
        if unknown:
            raise OGPOError(f"{path}: mask/{filter} lists demos the file lacks: {', '.join(unknown[:5])}")
        names = [name for name in names if name in wanted]
    if not names:
        raise OGPOError(f"{path}: group `data` holds no demo_<i> groups" +
                        (f" selected by mask/{filter}" if filter else "") + "; the file is empty or not robomimic.")
    return sorted(names, key=lambda name: int(_DEMO_NAME.fullmatch(name).group(1)))


def _array(demo: h5py.Group, key: str, path: str) -> np.ndarray:
    if key not in demo:
        raise OGPOError(
            f"{path}: {demo.name} lacks `{key}` (it has {', '.join(sorted(demo)) or 'nothing'}). A robomimic "
            f"demo needs actions, rewards and obs/<key>; pass obs_keys= to choose other observation keys."
        )
    return demo[key][()]


def file_cameras(obs_group: h5py.Group) -> list[str]:
    """The cameras whose frames a demo's `obs` group holds (`<camera>_image` keys), sorted."""
    return sorted(key[: -len(IMAGE_SUFFIX)] for key in obs_group if key.endswith(IMAGE_SUFFIX))


def _camera_frames(demo: h5py.Group, camera: str, path: str) -> np.ndarray:
    """[T, H, W, 3] uint8 frames of `camera` in one demo, with an error naming the cameras the file does have."""
    key = f"obs/{camera}{IMAGE_SUFFIX}"
    if key not in demo:
        cameras = file_cameras(demo["obs"])
        have = (f"its cameras are {', '.join(cameras)}" if cameras
                else "it has no camera images at all (a low-dim file)")
        raise OGPOError(
            f"{path}: {demo.name} has no `{key}`, so camera {camera!r} cannot be read; {have}. Pass cameras= "
            f"from those, or render the images into the file with robomimic's dataset_states_to_obs.py --dataset "
            f"{path} --camera_names {camera} --camera_height 84 --camera_width 84 (robomimic's image data sets use "
            f"agentview and robot0_eye_in_hand at 84x84)."
        )
    frames = demo[key][()]
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise OGPOError(f"{path}: {demo.name}/{key} is {frames.shape} {frames.dtype}, not RGB frames [T, H, W, 3] "
                        f"uint8; it is a depth map or not an image observation.")
    return frames


def _concatenate_frames(per_demo: list[np.ndarray], camera: str, path: str) -> np.ndarray:
    """[N, H, W, 3] frames of every demo, refusing demos rendered at different sizes."""
    sizes = sorted({frames.shape[1:3] for frames in per_demo})
    if len(sizes) > 1:
        raise OGPOError(f"{path}: camera {camera!r} has frames of sizes {sizes} in different demos; a data set's "
                        f"images must share one size (re-render them with one --camera_height/--camera_width).")
    return np.concatenate(per_demo)


def read_robomimic_hdf5(path: str | os.PathLike, filter: str | None = None,
                        obs_keys: list[str] | None = None, cameras: tuple[str, ...] = ()) -> DemoSet:
    """Load a robomimic hdf5 as a DemoSet whose observations concatenate `obs_keys` (default: the low-dim order).

    `cameras` (e.g. ("agentview", "robot0_eye_in_hand")) are read from `obs/<camera>_image` into `images`; none by
    default, since an image file's frames take far more memory than its low-dim observations.

    success[e] is whether the episode reached a file reward >= 1. `dones` does not say it: robomimic's done mode 2
    (the usual one) also marks the last step of every episode, failed or not. `env_meta` is the parsed
    `env_args`, from which the robosuite environment is rebuilt exactly; `model_xml` the first demo's
    `model_file` attribute where present.
    """
    path = os.fspath(path)
    with _open(path) as file:
        data = file.get("data")
        if not isinstance(data, h5py.Group) or "env_args" not in data.attrs:
            raise OGPOError(
                f"{path} is not a robomimic file: it needs a group `data` with attribute `env_args` (top-level "
                f"keys here: {', '.join(sorted(file)) or 'none'})."
            )
        try:
            env_meta = json.loads(data.attrs["env_args"])
        except ValueError as exc:
            raise OGPOError(f"{path}: attribute data.env_args is not valid JSON; the file is damaged.") from exc
        obs, actions, rewards, lengths, success, states, model_xml = [], [], [], [], [], [], None
        frames = {camera: [] for camera in cameras}  # camera -> [T, H, W, 3] per demo
        for name in _demo_names(path, file, filter):
            demo = data[name]
            if "obs" not in demo:
                raise OGPOError(f"{path}: {demo.name} lacks the group `obs`; only low-dim robomimic files "
                                f"with per-key observations are supported.")
            keys = obs_keys or default_obs_keys(demo["obs"])
            parts = [_array(demo, f"obs/{key}", path) for key in keys]
            act = _array(demo, "actions", path)  # [T, A]
            file_reward = _array(demo, "rewards", path).reshape(-1)  # [T]
            for camera in cameras:
                frames[camera].append(_camera_frames(demo, camera, path))
            steps = len(act)
            if (steps == 0 or any(len(p) != steps for p in parts) or len(file_reward) != steps
                    or any(len(f[-1]) != steps for f in frames.values())):
                raise OGPOError(f"{path}: {demo.name} has arrays of different lengths or no steps "
                                f"(actions {steps}, rewards {len(file_reward)}, obs "
                                f"{[len(p) for p in parts]}, images {[len(f[-1]) for f in frames.values()]}); "
                                f"the file is damaged.")
            if model_xml is None and "model_file" in demo.attrs:
                model_xml = str(demo.attrs["model_file"])
            obs.append(np.concatenate([p.reshape(steps, -1) for p in parts], axis=1))  # [T, O]
            actions.append(act)
            rewards.append(np.where(file_reward >= 1, 0.0, -1.0))
            lengths.append(steps)
            success.append(bool((file_reward >= 1).any()))
            states.append(demo["states"][()] if "states" in demo else None)

    source = (f"{path} (robomimic hdf5" + (f", filter {filter}" if filter else "")
              + (f", cameras {', '.join(cameras)}" if cameras else "") + ")")
    sim_states = np.concatenate(states) if all(s is not None for s in states) else None  # [N, S]
    images = {camera: _concatenate_frames(per_demo, camera, path) for camera, per_demo in frames.items()} or None
    return DemoSet(np.concatenate(obs), np.concatenate(actions), np.concatenate(rewards), np.cumsum(lengths),
                   np.array(success), source, env_meta, sim_states, model_xml, images)


def low_dim_obs_keys(num_robots: int, obs_dim: int) -> list[tuple[str, int]]:
    """(key, width) of robomimic's low-dim observation for `num_robots` arms; `object` takes the remaining columns."""
    arms = (SINGLE_ARM_KEYS + TWO_ARM_KEYS)[: 3 * num_robots]
    widths = dict(zip(SINGLE_ARM_KEYS + TWO_ARM_KEYS, (3, 4, 2) * 2))
    return [(key, widths[key]) for key in arms] + [(OBJECT_KEY, obs_dim - 9 * num_robots)]


def camera_env_args(env_args: dict, images: dict[str, np.ndarray]) -> dict:
    """`env_args` with the camera fields dataset_states_to_obs.py records for image observations of `images`' cameras
    ([N, H, W, 3] frames each), so robomimic's image policies render the same views at the same size in rollouts.

    Sizes are single numbers as robomimic writes them when every camera shares one, else per-camera lists (which
    robosuite also takes). ogpo's own envs drop these fields: its policies render on demand (RobomimicEnv).
    """
    heights = [int(frames.shape[1]) for frames in images.values()]
    widths = [int(frames.shape[2]) for frames in images.values()]
    kwargs = {
        **env_args["env_kwargs"], "use_camera_obs": True, "has_offscreen_renderer": True, "camera_depths": False,
        "camera_names": list(images),
        "camera_heights": heights[0] if len(set(heights)) == 1 else heights,
        "camera_widths": widths[0] if len(set(widths)) == 1 else widths,
    }
    return {**env_args, "env_kwargs": kwargs}


def _write_camera_frames(demo: h5py.Group, camera: str, frames: np.ndarray) -> None:
    """One episode's [T, H, W, 3] frames as `obs/<camera>_image` and, shifted by one step, `next_obs/<camera>_image`
    (repeating the last frame, as the low-dim `next_obs`)."""
    chunks = (1, *frames.shape[1:])
    key = f"{camera}{IMAGE_SUFFIX}"
    demo.create_dataset(f"obs/{key}", data=frames, chunks=chunks, compression=IMAGE_COMPRESSION)
    demo.create_dataset(f"next_obs/{key}", data=np.concatenate([frames[1:], frames[-1:]]), chunks=chunks,
                        compression=IMAGE_COMPRESSION)


def write_robomimic_hdf5(
    path: str | os.PathLike,
    demos: DemoSet,
    env_args: dict,
    obs_keys: list[tuple[str, int]],
    states: list[np.ndarray] | None = None,
    masks: dict[str, list[int]] | None = None,
) -> None:
    """Write `demos` as a robomimic hdf5, splitting observation columns into `obs_keys` (name, width) in order.

    `states` ([T_e, S] per episode) are stored only when given, and so is `demos.model_xml` as every demo's
    `model_file` attribute (robomimic's playback and re-rendering scripts read it). `masks` maps a filter name
    to episode indices. `dones` follows robomimic's done mode 2: 1 on the success step and on the last step of
    every episode. `rewards` are robomimic's sparse 0/1. One difference from files robomimic records:
    `next_obs` is each episode's observations shifted by one, repeating its last row, since the observation
    after the final action is not in a DemoSet. Rewards must follow the ogpo convention (-1, or 0 on success
    steps), and an episode is marked successful exactly when it has a 0 reward, since robomimic encodes success
    in the reward alone. `demos.images` (camera -> frames), where set, become robomimic's image observations
    `obs/<camera>_image` (and `next_obs/`, likewise shifted), and `env_args` gains their camera fields
    (`camera_env_args`).
    """
    path = os.fspath(path)
    widths = [width for _, width in obs_keys]
    if sum(widths) != demos.obs_dim:
        raise OGPOError(f"cannot write {path}: obs_keys {obs_keys} cover {sum(widths)} observation columns but the "
                        f"demonstrations have {demos.obs_dim}; give every column to one key.")
    if not np.isin(demos.rewards, (-1.0, 0.0)).all():
        raise OGPOError(f"cannot write {path}: robomimic files hold a sparse success reward, but these rewards "
                        f"are not all -1 or 0 (the ogpo success convention); they would be lost.")
    starts, ends = demos.episode_starts, demos.episode_ends
    reached = np.maximum.reduceat(demos.rewards == 0.0, starts)  # [E] any success step
    if np.any(reached != demos.success):
        raise OGPOError(f"cannot write {path}: episodes {np.flatnonzero(reached != demos.success)[:5].tolist()} "
                        f"are marked successful without a success-step reward (0), or the reverse; robomimic "
                        f"records success only as that reward.")
    for name, episodes in (masks or {}).items():
        if not all(0 <= e < demos.num_episodes for e in episodes):
            raise OGPOError(f"cannot write {path}: mask {name!r} lists episodes outside 0..{demos.num_episodes - 1}.")
    if states is not None and [len(s) for s in states] != (ends - starts).tolist():
        raise OGPOError(f"cannot write {path}: states must be one [T_e, S] array per episode, one row per step.")

    if demos.images:
        env_args = camera_env_args(env_args, demos.images)

    with replacing(path) as tmp_path, h5py.File(tmp_path, "x") as file:
        data = file.create_group("data")
        data.attrs["total"] = len(demos.observations)
        data.attrs["env_args"] = json.dumps(env_args)
        columns = np.cumsum([0, *widths])
        for e, (start, end) in enumerate(zip(starts, ends)):
            demo = data.create_group(f"demo_{e}")
            demo.attrs["num_samples"] = end - start
            obs = demos.observations[start:end]  # [T, O]
            next_obs = np.concatenate([obs[1:], obs[-1:]])
            for (key, _), lo, hi in zip(obs_keys, columns[:-1], columns[1:]):
                demo.create_dataset(f"obs/{key}", data=obs[:, lo:hi])
                demo.create_dataset(f"next_obs/{key}", data=next_obs[:, lo:hi])
            for camera, frames in (demos.images or {}).items():
                _write_camera_frames(demo, camera, frames[start:end])
            demo.create_dataset("actions", data=demos.actions[start:end])
            demo.create_dataset("rewards", data=(demos.rewards[start:end] == 0.0).astype(np.float64))
            dones = (demos.rewards[start:end] == 0.0).astype(np.int64)
            dones[-1] = 1
            demo.create_dataset("dones", data=dones)
            if states is not None:
                demo.create_dataset("states", data=np.asarray(states[e]))
            if demos.model_xml is not None:
                demo.attrs["model_file"] = demos.model_xml
        for name, episodes in (masks or {}).items():
            file.create_dataset(f"mask/{name}", data=np.array([f"demo_{e}" for e in episodes], dtype="S"))
