"""Camera frames in the demonstration readers and writers, on small files built here in the public layouts.

As in test_readers.py, the files are written with h5py / zarr / pyarrow (and imageio's ffmpeg for LeRobot's
videos) directly, not with our writers. Every frame encodes its step, so a test sees whether frame r belongs to
data row r: red = step % 256, green = step // 256, blue = a camera's offset + the pixel row (so a frame turned
upside down differs too).
"""

from __future__ import annotations

import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path

import h5py
import imageio.v2 as imageio
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from PIL import Image

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet
from ogpo.data.dp_zarr import read_diffusion_policy_zarr, write_diffusion_policy_zarr
from ogpo.data.lerobot import read_lerobot
from ogpo.data.robomimic_hdf5 import read_robomimic_hdf5, write_robomimic_hdf5
from test_readers import (ENV_ARGS, lerobot_frames, robomimic_episode, write_lerobot_info,
                          write_public_robomimic)

SIZE = 8
LOW_DIM_KEYS = [("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("object", 10)]


def step_frames(steps: np.ndarray, camera: int = 0, size: int = SIZE) -> np.ndarray:
    """[len(steps), size, size, 3] uint8 frames saying which step they are (see the module docstring)."""
    frames = np.empty((len(steps), size, size, 3), dtype=np.uint8)
    frames[..., 0] = (steps % 256)[:, None, None]
    frames[..., 1] = (steps // 256)[:, None, None]
    frames[..., 2] = 40 * camera + np.arange(size)[None, :, None]
    return frames


# ----------------------------------------------------------------------------------------------------- robomimic


def write_public_robomimic_images(path: Path, lengths: dict[str, int], cameras: dict[str, int]) -> np.ndarray:
    """A robomimic image file as dataset_states_to_obs.py writes it: low-dim keys plus `obs/<camera>_image`
    (T, H, W, 3) uint8 and `next_obs/` likewise, camera fields in env_args. Returns the step numbers each demo's
    frames encode, in the demos' numeric order (demo_2 before demo_10)."""
    rng = np.random.default_rng(0)
    episodes = {name: robomimic_episode(rng, steps, 1) for name, steps in lengths.items()}
    write_public_robomimic(path, episodes)
    order = sorted(lengths, key=lambda name: int(name.split("_")[1]))
    starts = dict(zip(order, np.cumsum([0] + [lengths[name] for name in order])))
    with h5py.File(path, "a") as f:
        env_args = {**ENV_ARGS, "env_kwargs": {**ENV_ARGS["env_kwargs"], "camera_names": list(cameras),
                                               "camera_heights": SIZE, "camera_widths": SIZE,
                                               "use_camera_obs": True}}
        f["data"].attrs["env_args"] = json.dumps(env_args)
        for name, steps in lengths.items():
            step = starts[name] + np.arange(steps)
            for camera, offset in cameras.items():
                f.create_dataset(f"data/{name}/obs/{camera}_image", data=step_frames(step, offset))
                f.create_dataset(f"data/{name}/next_obs/{camera}_image", data=step_frames(step + 1, offset))
    return np.arange(sum(lengths.values()))


def test_robomimic_image_file_reads_the_requested_cameras(tmp_path: Path) -> None:
    path = tmp_path / "image_v15.hdf5"
    steps = write_public_robomimic_images(path, {"demo_10": 3, "demo_0": 4, "demo_2": 2},
                                          {"agentview": 0, "robot0_eye_in_hand": 1})
    demos = read_robomimic_hdf5(path, cameras=("agentview", "robot0_eye_in_hand"))
    assert sorted(demos.images) == ["agentview", "robot0_eye_in_hand"]
    for camera, offset in (("agentview", 0), ("robot0_eye_in_hand", 1)):
        frames = demos.images[camera]
        assert frames.shape == (9, SIZE, SIZE, 3) and frames.dtype == np.uint8
        np.testing.assert_array_equal(frames, step_frames(steps, offset))  # frame r is step r's
    plain = read_robomimic_hdf5(path)
    assert plain.images is None  # frames are read only when asked for
    np.testing.assert_array_equal(plain.observations, demos.observations)
    np.testing.assert_array_equal(demos.select_episodes(np.array([False, True, False])).images["agentview"],
                                  step_frames(np.arange(4, 6)))  # demo_2 holds steps 4-5


def test_robomimic_missing_camera_names_the_file_cameras(tmp_path: Path) -> None:
    path = tmp_path / "image.hdf5"
    write_public_robomimic_images(path, {"demo_0": 3}, {"agentview": 0, "robot0_eye_in_hand": 1})
    with pytest.raises(OGPOError, match=r"no `obs/sideview_image`.*its cameras are agentview, robot0_eye_in_hand"):
        read_robomimic_hdf5(path, cameras=("sideview",))
    low_dim = tmp_path / "low_dim_v15.hdf5"
    write_public_robomimic(low_dim, {"demo_0": robomimic_episode(np.random.default_rng(1), 3, 1)})
    with pytest.raises(OGPOError, match=r"no camera images at all \(a low-dim file\).*dataset_states_to_obs\.py "
                                        r"--dataset .*low_dim_v15\.hdf5 --camera_names agentview"):
        read_robomimic_hdf5(low_dim, cameras=("agentview",))


def image_demos(lengths: list[int], cameras: dict[str, int]) -> DemoSet:
    rng = np.random.default_rng(2)
    n, ends = sum(lengths), np.cumsum(lengths)
    rewards = -np.ones(n)
    rewards[ends - 1] = 0.0  # every episode succeeds on its last step
    images = {camera: step_frames(np.arange(n), offset) for camera, offset in cameras.items()}
    return DemoSet(rng.normal(size=(n, 19)), rng.uniform(-1, 1, size=(n, 7)), rewards, ends, [True] * len(lengths),
                   "mine", images=images)


def test_robomimic_writer_round_trips_images(tmp_path: Path) -> None:
    demos = image_demos([3, 5], {"agentview": 0, "robot0_eye_in_hand": 1})
    path = tmp_path / "demos.hdf5"
    write_robomimic_hdf5(path, demos, ENV_ARGS, LOW_DIM_KEYS)
    back = read_robomimic_hdf5(path, cameras=("agentview", "robot0_eye_in_hand"))
    for camera in demos.images:
        np.testing.assert_array_equal(back.images[camera], demos.images[camera])
    np.testing.assert_array_equal(back.observations, demos.observations)
    kwargs = back.env_meta["env_kwargs"]
    assert (kwargs["camera_names"], kwargs["camera_heights"], kwargs["camera_widths"]) == (
        ["agentview", "robot0_eye_in_hand"], SIZE, SIZE)
    assert kwargs["use_camera_obs"] and kwargs["has_offscreen_renderer"] and kwargs["control_freq"] == 20
    with h5py.File(path) as f:  # robomimic's layout: next_obs is obs shifted by one, the last frame repeated
        obs, next_obs = f["data/demo_1/obs/agentview_image"], f["data/demo_1/next_obs/agentview_image"]
        assert obs.dtype == np.uint8 and obs.compression == "gzip" and obs.chunks == (1, SIZE, SIZE, 3)
        np.testing.assert_array_equal(next_obs[()], np.concatenate([obs[1:], obs[-1:]]))
    low_dim = tmp_path / "low_dim.hdf5"
    write_robomimic_hdf5(low_dim, DemoSet(demos.observations, demos.actions, demos.rewards, demos.episode_ends,
                                          demos.success), ENV_ARGS, LOW_DIM_KEYS)
    with h5py.File(low_dim) as f:  # without images: no image keys, env_args as given
        assert sorted(f["data/demo_0/obs"]) == sorted(key for key, _ in LOW_DIM_KEYS)
        assert json.loads(f["data"].attrs["env_args"]) == ENV_ARGS


# ------------------------------------------------------------------------------------------ diffusion_policy zarr


def write_public_pusht_images(path: Path, lengths: list[int], img: np.ndarray | None) -> None:
    """A diffusion_policy replay buffer (zarr format 2) whose `data/img` is `img` (the public file: float32)."""
    n = sum(lengths)
    root = zarr.open_group(path, mode="w", zarr_format=2)
    root.create_array("data/state", data=np.zeros((n, 5), dtype=np.float32))
    root.create_array("data/action", data=np.zeros((n, 2), dtype=np.float32))
    root.create_array("meta/episode_ends", data=np.cumsum(lengths).astype(np.int64))
    if img is not None:
        root.create_array("data/img", data=img, chunks=(4, *img.shape[1:]))  # several chunks, the last partial


def test_diffusion_policy_zarr_reads_float_pixels_as_uint8(tmp_path: Path) -> None:
    path = tmp_path / "pusht_cchi_v7_replay.zarr"
    frames = step_frames(np.arange(11), size=96)
    write_public_pusht_images(path, [4, 7], frames.astype(np.float32))
    assert read_diffusion_policy_zarr(path).images is None  # not decompressed unless asked
    demos = read_diffusion_policy_zarr(path, images=True)
    assert demos.images["image"].dtype == np.uint8 and demos.images["image"].shape == (11, 96, 96, 3)
    np.testing.assert_array_equal(demos.images["image"], frames)


def test_diffusion_policy_zarr_image_errors(tmp_path: Path) -> None:
    scaled = tmp_path / "scaled.zarr"
    write_public_pusht_images(scaled, [3], step_frames(np.arange(3)).astype(np.float32) / 255)
    with pytest.raises(OGPOError, match=r"not whole 0-255 pixel values.*scaled to \[0, 1\]: multiply them by 255"):
        read_diffusion_policy_zarr(scaled, images=True)
    low_dim = tmp_path / "low_dim.zarr"
    write_public_pusht_images(low_dim, [3], None)
    with pytest.raises(OGPOError, match=r"has no data/img array.*low-dim replay buffer"):
        read_diffusion_policy_zarr(low_dim, images=True)


def test_diffusion_policy_zarr_writer_round_trips_one_camera(tmp_path: Path) -> None:
    demos = image_demos([3, 5], {"agentview": 0})
    demos = DemoSet(demos.observations[:, :5], demos.actions[:, :2], np.zeros(8), demos.episode_ends, demos.success,
                    images=demos.images)
    path = tmp_path / "expert.zarr"
    write_diffusion_policy_zarr(path, demos)
    assert zarr.open_group(path, mode="r")["data/img"].dtype == np.uint8
    np.testing.assert_array_equal(read_diffusion_policy_zarr(path, images=True).images["image"],
                                  demos.images["agentview"])
    two = DemoSet(demos.observations, demos.actions, demos.rewards, demos.episode_ends, demos.success,
                  images={"agentview": demos.images["agentview"], "wrist": demos.images["agentview"]})
    with pytest.raises(OGPOError, match=r"holds one camera \(data/img\).*have agentview, wrist"):
        write_diffusion_policy_zarr(tmp_path / "two.zarr", two)


# ------------------------------------------------------------------------------------------------------- LeRobot


def add_camera_features(root: Path, features: dict[str, str]) -> None:
    """Add camera features {key: "image" | "video"} to the info.json test_readers.write_lerobot_info wrote."""
    info = json.loads((root / "meta" / "info.json").read_text())
    for key, dtype in features.items():
        info["features"][key] = {"dtype": dtype, "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]}
    (root / "meta" / "info.json").write_text(json.dumps(info))


def png(frame: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return buffer.getvalue()


def write_rows(path: Path, frames: dict[str, np.ndarray], rows: np.ndarray,
               images: dict[str, list] | None = None) -> None:
    """Data rows `rows` as LeRobot writes them: vectors as list<float32>, images as {bytes, path} structs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {name: pa.array(list(values[rows]), type=pa.list_(pa.float32())) if values.ndim == 2
               else pa.array(values[rows]) for name, values in frames.items()}
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    columns |= {name: pa.array([cells[r] for r in rows], type=image_type) for name, cells in (images or {}).items()}
    pq.write_table(pa.table(columns), path)


def write_mp4(path: Path, frames: np.ndarray, lossless: bool = True) -> None:
    """H.264 in RGB at qp 0 (lossless, so frames compare exactly), or AV1 in yuv420p as LeRobot encodes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    codec = dict(codec="libx264rgb", pixelformat="rgb24", output_params=["-qp", "0"]) if lossless else dict(
        codec="libsvtav1", pixelformat="yuv420p")
    writer = imageio.get_writer(path, fps=10, macro_block_size=1, ffmpeg_log_level="error", **codec)
    for frame in frames:
        writer.append_data(frame)
    writer.close()


def test_lerobot_v3_image_column(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    frames = lerobot_frames(rng, [4, 3, 5])
    write_lerobot_info(tmp_path)
    add_camera_features(tmp_path, {"observation.image": "image"})
    pixels = step_frames(frames["index"])
    cells = [{"bytes": png(frame), "path": f"frame_{i:06d}.png"} for i, frame in enumerate(pixels)]
    # One cell with only a path (bytes not embedded), relative to the data set root.
    Image.fromarray(pixels[5]).save(tmp_path / "frame_000005.png")
    cells[5] = {"bytes": None, "path": "frame_000005.png"}
    # Rows shuffled within each file: the frames must follow the sort by `index`.
    write_rows(tmp_path / "data" / "chunk-000" / "file-000.parquet", frames, rng.permutation(7),
               {"observation.image": cells})
    write_rows(tmp_path / "data" / "chunk-000" / "file-001.parquet", frames, 7 + rng.permutation(5),
               {"observation.image": cells})
    demos = read_lerobot(tmp_path, image_keys=("observation.image",))
    assert demos.images["observation.image"].shape == (12, SIZE, SIZE, 3)
    np.testing.assert_array_equal(demos.images["observation.image"], pixels)
    np.testing.assert_array_equal(demos.observations, frames["observation.state"])
    assert read_lerobot(tmp_path).images is None
    with pytest.raises(OGPOError, match=r"observation.wrist is not an image or video feature.*camera features are "
                                        r"observation.image \(image\)"):
        read_lerobot(tmp_path, image_keys=("observation.wrist",))


def test_lerobot_v3_video_spans_files_at_episode_offsets(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    lengths = [4, 3, 5]
    frames = lerobot_frames(rng, lengths)
    write_lerobot_info(tmp_path)
    key = "observation.image"
    add_camera_features(tmp_path, {key: "video"})
    write_rows(tmp_path / "data" / "chunk-000" / "file-000.parquet", frames, rng.permutation(12))
    pixels = step_frames(frames["index"])
    # Episodes 0 and 1 share file-000 (episode 1 from 0.4 s); episode 2 has file-001 to itself.
    write_mp4(tmp_path / "videos" / key / "chunk-000" / "file-000.mp4", pixels[:7])
    write_mp4(tmp_path / "videos" / key / "chunk-000" / "file-001.mp4", pixels[7:])
    episodes = {"episode_index": [0, 1, 2], "length": lengths, f"videos/{key}/chunk_index": [0, 0, 0],
                f"videos/{key}/file_index": [0, 0, 1], f"videos/{key}/from_timestamp": [0.0, 0.4, 0.0],
                f"videos/{key}/to_timestamp": [0.4, 0.7, 0.5]}
    (tmp_path / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(episodes), tmp_path / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    demos = read_lerobot(tmp_path, image_keys=(key,))
    np.testing.assert_array_equal(demos.images[key], pixels)  # lossless: exactly frame r for row r
    (tmp_path / "videos" / key / "chunk-000" / "file-001.mp4").unlink()
    with pytest.raises(OGPOError, match=r"video not found: .*file-001\.mp4"):
        read_lerobot(tmp_path, image_keys=(key,))


def test_lerobot_v2_av1_video_per_episode(tmp_path: Path) -> None:
    frames = lerobot_frames(np.random.default_rng(5), [3, 4], rewards=False)
    write_lerobot_info(tmp_path, version="v2.1")
    key = "observation.image"
    add_camera_features(tmp_path, {key: "video"})
    gray = np.repeat(np.repeat((20 * frames["index"]).astype(np.uint8)[:, None, None, None], SIZE, 1), SIZE, 2)
    gray = np.repeat(gray, 3, axis=3)  # [7, 8, 8, 3] flat frames of value 20 * step: AV1 keeps them within a few levels
    for e, rows in enumerate((np.arange(3), np.arange(3, 7))):
        write_rows(tmp_path / "data" / "chunk-000" / f"episode_{e:06d}.parquet", frames, rows)
        write_mp4(tmp_path / "videos" / "chunk-000" / key / f"episode_{e:06d}.mp4", gray[rows], lossless=False)
    images = read_lerobot(tmp_path, image_keys=(key,)).images[key]
    assert images.shape == (7, SIZE, SIZE, 3) and images.dtype == np.uint8
    assert np.abs(images.astype(int) - gray).max() <= 4  # each row's own frame: neighbours differ by 20


# ------------------------------------------------------------------------------------- scripted expert images

EXPERT_SCRIPT = """
import sys
from ogpo.data import write_demos
from ogpo.envs.robosuite_experts import expert_image_demos
write_demos(sys.argv[1], expert_image_demos("lift", 1, seed=0))
"""


@pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="robosuite is not installed")
def test_scripted_lift_episode_with_agentview_images(tmp_path: Path) -> None:
    from ogpo.envs.robosuite_experts import expert_demos

    # A fresh process, so the OpenGL backend is chosen before anything imports MuJoCo.
    path = tmp_path / "image.hdf5"
    proc = subprocess.run([sys.executable, "-c", EXPERT_SCRIPT, str(path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    demos = read_robomimic_hdf5(path, cameras=("agentview",))
    frames = demos.images["agentview"]
    assert frames.shape == (len(demos.actions), 96, 96, 3) and frames.dtype == np.uint8
    kwargs = demos.env_meta["env_kwargs"]
    assert (kwargs["camera_names"], kwargs["camera_heights"], kwargs["camera_widths"]) == (["agentview"], 96, 96)
    # Rendering leaves the simulation alone: the episode is the low-dim expert's, step for step.
    plain = expert_demos("lift", 1, seed=0)
    np.testing.assert_array_equal(demos.actions, plain.actions)
    np.testing.assert_array_equal(demos.sim_states, plain.sim_states)
    assert demos.success.all()
    # Upright as robomimic stores agentview: the white table fills the bottom, the robot and backdrop the top.
    assert frames[0, -24:].mean() > frames[0, :24].mean() + 30
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 3  # the arm moved into view


def test_image_demos_need_a_camera() -> None:
    from ogpo.envs.robosuite_experts import expert_image_demos

    with pytest.raises(OGPOError, match=r"needs at least one camera.*use expert_demos"):
        expert_image_demos("lift", 1, seed=0, cameras=())


def test_read_demos_passes_the_requested_cameras_to_every_reader(tmp_path: Path) -> None:
    from ogpo.data import read_demos

    hdf5 = tmp_path / "image_v15.hdf5"
    steps = write_public_robomimic_images(hdf5, {"demo_0": 3, "demo_1": 2}, {"agentview": 0})
    np.testing.assert_array_equal(read_demos(hdf5, images=("agentview",)).images["agentview"], step_frames(steps))
    assert read_demos(hdf5).images is None
    store = tmp_path / "pusht.zarr"
    write_public_pusht_images(store, [2, 3], step_frames(np.arange(5), size=96).astype(np.float32))
    assert read_demos(store, images=("image",)).images["image"].shape == (5, 96, 96, 3)
    with pytest.raises(OGPOError, match=r"one camera is `data/img`: ask for images=\('image',\)"):
        read_demos(store, images=("agentview",))
    npz = tmp_path / "demos.npz"
    np.savez(npz, observations=np.zeros((3, 2)), actions=np.zeros((3, 1)), terminals=np.array([0, 0, 1]))
    with pytest.raises(OGPOError, match="stores no camera frames"):
        read_demos(npz, images=("agentview",))
