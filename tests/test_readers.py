"""Readers for the public data-set formats, on small files built here in exactly the public layout.

The files are made with h5py / zarr / pyarrow directly, not with our writers: the readers must read files made by
others. Our writers are checked separately by round trips.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from ogpo import OGPOError
from ogpo.data import read_demos
from ogpo.data.demoset import DemoSet
from ogpo.data.dp_zarr import read_diffusion_policy_zarr, write_diffusion_policy_zarr
from ogpo.data.lerobot import read_lerobot
from ogpo.data.minari import read_minari
from ogpo.data.robomimic_hdf5 import read_robomimic_hdf5, write_robomimic_hdf5
from ogpo.envs.registry import Task

ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "control_freq": 20}}
ARM_WIDTHS = {"eef_pos": 3, "eef_quat": 4, "gripper_qpos": 2}


def make_task(obs_dim: int = 59, act_dim: int = 9, expert=None) -> Task:
    return Task(name="kitchen-test", suite="test", obs_dim=obs_dim, act_dim=act_dim, max_episode_steps=280,
                make_env=lambda: None, reward="subtasks completed", demo_source="Minari D4RL kitchen", expert=expert,
                datasets=("D4RL/kitchen/complete-v2",))


# ----------------------------------------------------------------------------------------------------- robomimic


def robomimic_episode(rng, steps: int, success_steps: int, arms: int = 1, object_dim: int = 10) -> dict:
    """One demo's arrays as robomimic stores them: float64 obs per key, sparse 0/1 rewards."""
    obs = {f"robot{a}_{key}": rng.normal(size=(steps, width)) for a in range(arms) for key, width in ARM_WIDTHS.items()}
    obs["object"] = rng.normal(size=(steps, object_dim))
    obs["robot0_joint_pos"] = rng.normal(size=(steps, 7))  # in the file but not in the low-dim policy obs
    rewards = np.zeros(steps)
    rewards[steps - success_steps:] = 1.0
    dones = np.zeros(steps, dtype=np.int64)
    dones[-1] = int(success_steps > 0)
    return {"obs": obs, "actions": rng.uniform(-1, 1, size=(steps, 7 * arms)), "rewards": rewards, "dones": dones,
            "states": rng.normal(size=(steps, 32))}


def write_public_robomimic(path: Path, episodes: dict[str, dict], masks: dict[str, list[str]] | None = None) -> None:
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(len(e["actions"]) for e in episodes.values())
        data.attrs["env_args"] = json.dumps(ENV_ARGS)
        for name, episode in episodes.items():
            demo = data.create_group(name)
            demo.attrs["num_samples"] = len(episode["actions"])
            for key in ("actions", "rewards", "dones", "states"):
                demo.create_dataset(key, data=episode[key])
            for key, value in episode["obs"].items():
                demo.create_dataset(f"obs/{key}", data=value)
                demo.create_dataset(f"next_obs/{key}", data=np.concatenate([value[1:], value[-1:]]))
        for name, demos in (masks or {}).items():
            f.create_dataset(f"mask/{name}", data=np.array(demos, dtype="S"))


def low_dim(episode: dict, arms: int = 1) -> np.ndarray:
    keys = [f"robot{a}_{k}" for a in range(arms) for k in ARM_WIDTHS] + ["object"]
    return np.concatenate([episode["obs"][k] for k in keys], axis=1)


@pytest.fixture
def robomimic_file(tmp_path: Path):
    rng = np.random.default_rng(0)
    # Written out of order: the reader must sort demo_2 before demo_10.
    episodes = {"demo_10": robomimic_episode(rng, 5, 0), "demo_0": robomimic_episode(rng, 4, 2),
                "demo_2": robomimic_episode(rng, 6, 1)}
    path = tmp_path / "low_dim_v15.hdf5"
    write_public_robomimic(path, episodes, masks={"train": [b"demo_10", b"demo_0"], "valid": [b"demo_2"]})
    return path, episodes


def test_robomimic_reads_every_demo_in_numeric_order(robomimic_file) -> None:
    path, episodes = robomimic_file
    demos = read_robomimic_hdf5(path)
    order = [episodes[name] for name in ("demo_0", "demo_2", "demo_10")]
    np.testing.assert_allclose(demos.observations, np.concatenate([low_dim(e) for e in order]), rtol=1e-6)
    np.testing.assert_allclose(demos.actions, np.concatenate([e["actions"] for e in order]), rtol=1e-6)
    np.testing.assert_array_equal(demos.episode_ends, [4, 10, 15])
    # File rewards 1 on success steps -> task convention 0 there, -1 elsewhere.
    np.testing.assert_array_equal(demos.rewards, [-1, -1, 0, 0, -1, -1, -1, -1, -1, 0, -1, -1, -1, -1, -1])
    np.testing.assert_array_equal(demos.success, [True, True, False])
    assert demos.obs_dim == 19 and demos.env_meta == ENV_ARGS and "robomimic" in demos.source


def test_robomimic_filter_selects_the_mask(robomimic_file) -> None:
    path, episodes = robomimic_file
    train = read_robomimic_hdf5(path, filter="train")
    np.testing.assert_array_equal(train.episode_ends, [4, 9])  # demo_0 then demo_10
    np.testing.assert_allclose(train.observations[4:], low_dim(episodes["demo_10"]), rtol=1e-6)
    assert read_demos(path, filter="valid").num_episodes == 1
    with pytest.raises(OGPOError, match=r"no filter 'expert'.*filters are train, valid"):
        read_robomimic_hdf5(path, filter="expert")


def test_robomimic_two_arm_key_order_and_explicit_keys(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    episodes = {"demo_0": robomimic_episode(rng, 3, 1, arms=2, object_dim=41)}
    path = tmp_path / "transport.hdf5"
    write_public_robomimic(path, episodes)
    demos = read_robomimic_hdf5(path)
    assert demos.obs_dim == 2 * 9 + 41 and demos.act_dim == 14
    np.testing.assert_allclose(demos.observations, low_dim(episodes["demo_0"], arms=2), rtol=1e-6)
    chosen = read_robomimic_hdf5(path, obs_keys=["object", "robot0_joint_pos"])
    np.testing.assert_allclose(chosen.observations[:, 41:], episodes["demo_0"]["obs"]["robot0_joint_pos"], rtol=1e-6)
    with pytest.raises(OGPOError, match=r"demo_0 lacks `obs/robot0_eef_vel`.*obs_keys="):
        read_robomimic_hdf5(path, obs_keys=["robot0_eef_vel"])


def test_robomimic_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    ends = np.array([3, 7, 12])
    rewards = -np.ones(12)
    rewards[[5, 6]] = 0.0  # episode 1 succeeds on its last two steps
    demos = DemoSet(rng.normal(size=(12, 19)), rng.uniform(-1, 1, size=(12, 7)), rewards, ends,
                    [False, True, False], "mine", model_xml="<mujoco model='base'/>")
    states = [rng.normal(size=(n, 5)) for n in np.diff(np.concatenate([[0], ends]))]
    path = tmp_path / "out" / "demos.hdf5"
    keys = [("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("object", 10)]
    write_robomimic_hdf5(path, demos, ENV_ARGS, keys, states=states, masks={"train": [0, 2], "valid": [1]})
    back = read_robomimic_hdf5(path)
    for name in ("observations", "actions", "rewards", "episode_ends", "success"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
    assert back.env_meta == ENV_ARGS
    np.testing.assert_array_equal(read_robomimic_hdf5(path, filter="train").episode_ends, [3, 8])
    with h5py.File(path) as f:  # robomimic's own conventions in the file
        assert f["data"].attrs["total"] == 12 and f["data/demo_1"].attrs["num_samples"] == 4
        np.testing.assert_array_equal(f["data/demo_1/rewards"][()], [0, 0, 1, 1])
        # robomimic's done mode 2: the success steps and every episode's last step
        np.testing.assert_array_equal(f["data/demo_0/dones"][()], [0, 0, 1])
        np.testing.assert_array_equal(f["data/demo_1/dones"][()], [0, 0, 1, 1])
        assert all(f[f"data/demo_{e}"].attrs["model_file"] == "<mujoco model='base'/>" for e in range(3))
        np.testing.assert_array_equal(f["data/demo_2/states"][()], states[2])
        np.testing.assert_array_equal(f["data/demo_0/next_obs/object"][()][:2], f["data/demo_0/obs/object"][()][1:])
    assert [p.name for p in path.parent.iterdir()] == ["demos.hdf5"]  # no temp file left behind
    assert back.model_xml == "<mujoco model='base'/>"
    unmarked = DemoSet(demos.observations, demos.actions, demos.rewards, ends, [False, True, True], "mine")
    with pytest.raises(OGPOError, match=r"episodes \[2\] are marked successful without a success-step reward"):
        write_robomimic_hdf5(tmp_path / "bad.hdf5", unmarked, ENV_ARGS, keys)


@pytest.mark.parametrize("fmt", ["robomimic", "ogbench"])
def test_a_failed_write_keeps_the_file_already_there_and_leaves_no_temp_file(fmt, tmp_path: Path, monkeypatch) -> None:
    """Both demo writers write through `ogpo.data.replacing`: an error mid-write (here while the archive or a
    dataset is written) keeps the earlier file byte for byte and deletes the partial one."""
    import ogpo.data.ogbench_npz as ogbench_npz
    import ogpo.data.robomimic_hdf5 as robomimic_hdf5

    demos = DemoSet(np.zeros((4, 3)), np.zeros((4, 1)), [-1.0, 0.0, -1.0, 0.0], [2, 4], [True, True])
    path = tmp_path / ("demos.hdf5" if fmt == "robomimic" else "demos.npz")
    write = {"robomimic": lambda: robomimic_hdf5.write_robomimic_hdf5(path, demos, ENV_ARGS, [("object", 3)]),
             "ogbench": lambda: ogbench_npz.write_ogbench_npz(path, demos)}[fmt]
    write()
    before = path.read_bytes()

    def fail(*args, **kwargs):
        raise OSError("disk full")

    if fmt == "robomimic":
        monkeypatch.setattr(robomimic_hdf5, "_write_camera_frames", fail)
        demos = DemoSet(demos.observations, demos.actions, demos.rewards, demos.episode_ends, demos.success,
                        images={"agentview": np.zeros((4, 8, 8, 3), np.uint8)})
    else:
        monkeypatch.setattr(ogbench_npz.np, "savez_compressed", fail)
    with pytest.raises(OSError, match="disk full"):
        write()
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == [path.name]


def test_robomimic_writer_refuses_rewards_it_cannot_store(tmp_path: Path) -> None:
    demos = DemoSet(np.zeros((2, 3)), np.zeros((2, 1)), [0.5, -1.0], [2], [True])
    with pytest.raises(OGPOError, match="not all -1 or 0"):
        write_robomimic_hdf5(tmp_path / "x.hdf5", demos, ENV_ARGS, [("object", 3)])
    with pytest.raises(OGPOError, match="cover 2 observation columns"):
        write_robomimic_hdf5(tmp_path / "x.hdf5", demos, ENV_ARGS, [("object", 2)])
    assert not list(tmp_path.iterdir())


# -------------------------------------------------------------------------------------------------------- Minari


def write_public_minari(data_dir: Path, episodes: list[dict], metadata: dict, metadata_in_data_dir: bool = True):
    data_dir.mkdir(parents=True)
    with h5py.File(data_dir / "main_data.hdf5", "w") as f:
        for i, episode in enumerate(episodes):
            group = f.create_group(f"episode_{i}")
            group.attrs["id"] = i
            group.attrs["total_steps"] = len(episode["actions"])
            for key, value in episode.items():
                group.create_dataset(key, data=value)  # "a/b" keys make the nested groups
    (data_dir if metadata_in_data_dir else data_dir.parent).joinpath("metadata.json").write_text(json.dumps(metadata))


def kitchen_episode(rng, steps: int, terminated: bool) -> dict:
    terminations = np.zeros(steps, dtype=bool)
    terminations[-1] = terminated
    return {
        "observations/observation": rng.normal(size=(steps + 1, 59)),
        "observations/achieved_goal/microwave": rng.normal(size=(steps + 1, 1)),
        "observations/achieved_goal/kettle": rng.normal(size=(steps + 1, 7)),
        "observations/desired_goal/microwave": rng.normal(size=(steps + 1, 1)),
        "observations/desired_goal/kettle": rng.normal(size=(steps + 1, 7)),
        "actions": rng.uniform(-1, 1, size=(steps, 9)).astype(np.float32),
        "rewards": rng.integers(0, 2, size=steps).astype(np.float64),
        "terminations": terminations,
        "truncations": ~terminations & (np.arange(steps) == steps - 1),
        "infos/step_task_completions/microwave": np.zeros(steps, dtype=bool),
    }


@pytest.fixture
def kitchen_root(tmp_path: Path):
    rng = np.random.default_rng(3)
    # 11 episodes so that episode_10 would sort before episode_2 as text.
    episodes = [kitchen_episode(rng, 3 + i % 3, terminated=i % 2 == 0) for i in range(11)]
    metadata = {"dataset_id": "D4RL/kitchen/complete-v2", "env_spec": "{}", "total_episodes": 11}
    root = tmp_path / "datasets"
    write_public_minari(root / "D4RL" / "kitchen" / "complete-v2" / "data", episodes, metadata)
    return root, episodes, metadata


def test_minari_kitchen_dict_observations(kitchen_root) -> None:
    root, episodes, metadata = kitchen_root
    dataset_dir = root / "D4RL" / "kitchen" / "complete-v2"
    demos = read_minari(dataset_dir)
    lengths = [len(e["actions"]) for e in episodes]
    np.testing.assert_array_equal(demos.episode_ends, np.cumsum(lengths))
    np.testing.assert_allclose(demos.observations,
                               np.concatenate([e["observations/observation"][:-1] for e in episodes]), rtol=1e-6)
    np.testing.assert_array_equal(demos.actions, np.concatenate([e["actions"] for e in episodes]))
    np.testing.assert_array_equal(demos.rewards, np.concatenate([e["rewards"] for e in episodes]))  # as stored
    np.testing.assert_array_equal(demos.success, [i % 2 == 0 for i in range(11)])  # from terminations
    assert demos.env_meta == metadata
    for other in (dataset_dir / "data", dataset_dir / "data" / "main_data.hdf5"):  # the data dir, or the file
        np.testing.assert_array_equal(read_minari(other).observations, demos.observations)
    goal = read_minari(dataset_dir, obs_key="achieved_goal/kettle")
    np.testing.assert_allclose(goal.observations[:3], episodes[0]["observations/achieved_goal/kettle"][:-1], rtol=1e-6)
    entries = r"entries: achieved_goal/kettle, .*desired_goal/microwave, observation\."
    with pytest.raises(OGPOError, match=rf"without an entry `state`.*{entries}"):
        read_minari(dataset_dir, obs_key="state")


def test_minari_adroit_flat_observations_and_info_success(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    episodes = []
    for solved in (False, True):
        success = np.zeros(5, dtype=bool)
        success[3:] = solved
        episodes.append({"observations": rng.normal(size=(6, 39)), "actions": rng.normal(size=(5, 28)),
                         "rewards": rng.normal(size=5), "terminations": np.zeros(5, dtype=bool),
                         "truncations": np.eye(5, dtype=bool)[4], "infos/success": success})
    # Older Minari versions put metadata.json beside `data`, not in it.
    dataset_dir = tmp_path / "D4RL" / "door" / "human-v2"
    write_public_minari(dataset_dir / "data", episodes, {"dataset_id": "D4RL/door/human-v2"}, False)
    demos = read_demos(dataset_dir)
    np.testing.assert_allclose(demos.observations, np.concatenate([e["observations"][:-1] for e in episodes]),
                               rtol=1e-6)
    np.testing.assert_allclose(demos.rewards, np.concatenate([e["rewards"] for e in episodes]), rtol=1e-6)
    np.testing.assert_array_equal(demos.episode_ends, [5, 10])
    np.testing.assert_array_equal(demos.success, [False, True])
    assert demos.env_meta == {"dataset_id": "D4RL/door/human-v2"}


def test_minari_rejects_observations_without_the_final_row(tmp_path: Path) -> None:
    episode = {"observations": np.zeros((4, 3)), "actions": np.zeros((4, 2)), "rewards": np.zeros(4),
               "terminations": np.zeros(4, dtype=bool), "truncations": np.zeros(4, dtype=bool)}
    write_public_minari(tmp_path / "data", [episode], {})
    with pytest.raises(OGPOError, match=r"episode_0 has 4 observations, 4 actions.*T\+1 observations"):
        read_minari(tmp_path)
    with h5py.File(tmp_path / "data" / "main_data.hdf5", "a") as f:
        del f["episode_0/rewards"]
    with pytest.raises(OGPOError, match=r"episode_0 lacks `rewards`"):
        read_minari(tmp_path)


# ------------------------------------------------------------------------------------------------------- LeRobot


def write_lerobot_info(root: Path, version: str = "v3.0") -> None:
    features = {"observation.state": {"dtype": "float32", "shape": [2]},
                "observation.environment_state": {"dtype": "float32", "shape": [16]},
                "action": {"dtype": "float32", "shape": [2]}, "episode_index": {"dtype": "int64", "shape": [1]},
                "frame_index": {"dtype": "int64", "shape": [1]}, "index": {"dtype": "int64", "shape": [1]},
                "timestamp": {"dtype": "float32", "shape": [1]}, "next.reward": {"dtype": "float32", "shape": [1]},
                "next.done": {"dtype": "bool", "shape": [1]}, "next.success": {"dtype": "bool", "shape": [1]}}
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": version, "fps": 10, "total_episodes": 3, "features": features,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "stats.json").write_text(json.dumps({"action": {"mean": [0.0, 0.0]}}))


def lerobot_frames(rng, lengths: list[int], rewards: bool = True) -> dict[str, np.ndarray]:
    episode = np.repeat(np.arange(len(lengths)), lengths)
    frame = np.concatenate([np.arange(n) for n in lengths])
    n = len(episode)
    success = frame == np.repeat(np.array(lengths) - 1, lengths)
    success &= np.repeat(np.arange(len(lengths)) != 1, lengths)  # episode 1 fails
    frames = {"observation.state": rng.normal(size=(n, 2)).astype(np.float32),
              "observation.environment_state": rng.normal(size=(n, 16)).astype(np.float32),
              "action": rng.normal(size=(n, 2)).astype(np.float32), "episode_index": episode,
              "frame_index": frame, "index": np.arange(n), "timestamp": (frame / 10).astype(np.float32)}
    if rewards:
        frames |= {"next.reward": rng.uniform(size=n).astype(np.float32), "next.done": success,
                   "next.success": success}
    return frames


def write_parquet(path: Path, frames: dict[str, np.ndarray], rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {}
    for name, values in frames.items():
        values = values[rows]
        # Vector features are list<float32> cells, as LeRobot (HF datasets) stores them.
        columns[name] = pa.array(list(values), type=pa.list_(pa.float32())) if values.ndim == 2 else pa.array(values)
    pq.write_table(pa.table(columns), path)


def test_lerobot_v3_split_over_two_chunks(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    frames = lerobot_frames(rng, [4, 3, 5])
    write_lerobot_info(tmp_path)
    # Episodes 0-1 in chunk 0, episode 2 in chunk 1; rows shuffled within a file to test the sort by `index`.
    write_parquet(tmp_path / "data" / "chunk-000" / "file-000.parquet", frames, rng.permutation(7))
    write_parquet(tmp_path / "data" / "chunk-001" / "file-000.parquet", frames, 7 + rng.permutation(5))
    episodes_meta = tmp_path / "meta" / "episodes" / "chunk-000" / "file-000.parquet"  # present, never read
    episodes_meta.parent.mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": [0, 1, 2], "length": [4, 3, 5]}), episodes_meta)
    demos = read_demos(tmp_path)
    np.testing.assert_array_equal(demos.observations, frames["observation.state"])
    np.testing.assert_array_equal(demos.actions, frames["action"])
    np.testing.assert_array_equal(demos.rewards, frames["next.reward"])
    np.testing.assert_array_equal(demos.episode_ends, [4, 7, 12])
    np.testing.assert_array_equal(demos.success, [True, False, True])
    assert demos.env_meta["fps"] == 10
    both = read_lerobot(tmp_path, obs_keys=("observation.state", "observation.environment_state"))
    np.testing.assert_array_equal(both.observations[:, 2:], frames["observation.environment_state"])
    with pytest.raises(OGPOError, match=r"lack column\(s\) observation.image.*observation.environment_state"):
        read_lerobot(tmp_path, obs_keys=("observation.image",))


def test_lerobot_v2_episode_files_without_rewards(tmp_path: Path) -> None:
    frames = lerobot_frames(np.random.default_rng(6), [3, 2], rewards=False)
    write_lerobot_info(tmp_path, version="v2.1")
    for e, rows in enumerate((np.arange(3), np.arange(3, 5))):
        write_parquet(tmp_path / "data" / "chunk-000" / f"episode_{e:06d}.parquet", frames, rows)
    demos = read_lerobot(tmp_path)
    np.testing.assert_array_equal(demos.episode_ends, [3, 5])
    np.testing.assert_array_equal(demos.rewards, np.zeros(5))
    np.testing.assert_array_equal(demos.success, [True, True])


def test_lerobot_rejects_old_codebase_versions(tmp_path: Path) -> None:
    write_lerobot_info(tmp_path, version="v1.6")
    with pytest.raises(OGPOError, match=r"LeRobot v1.6 data set; only v2.x and v3.x.*convert_dataset_v21_to_v30"):
        read_lerobot(tmp_path)


# ------------------------------------------------------------------------------------------ diffusion_policy zarr


def write_public_pusht(path: Path, lengths: list[int], rng) -> dict[str, np.ndarray]:
    n = sum(lengths)
    arrays = {"data/state": rng.uniform(0, 512, size=(n, 5)).astype(np.float32),
              "data/action": rng.uniform(0, 512, size=(n, 2)).astype(np.float32),
              "data/keypoint": rng.uniform(0, 512, size=(n, 9, 2)).astype(np.float32),
              "data/img": rng.integers(0, 255, size=(n, 96, 96, 3)).astype(np.uint8),
              "meta/episode_ends": np.cumsum(lengths).astype(np.int64)}
    root = zarr.open_group(path, mode="w", zarr_format=2)  # the public file is zarr format 2
    for name, value in arrays.items():
        root.create_array(name, data=value, chunks=(max(n // 2, 1), *value.shape[1:]))
    return arrays


def test_diffusion_policy_zarr_public_layout(tmp_path: Path) -> None:
    path = tmp_path / "pusht_cchi_v7_replay.zarr"
    arrays = write_public_pusht(path, [4, 6, 3], np.random.default_rng(7))
    assert (path / ".zgroup").is_file()
    demos = read_demos(path)
    np.testing.assert_array_equal(demos.observations, arrays["data/state"])
    np.testing.assert_array_equal(demos.actions, arrays["data/action"])
    np.testing.assert_array_equal(demos.episode_ends, [4, 10, 13])
    np.testing.assert_array_equal(demos.rewards, np.zeros(13))
    np.testing.assert_array_equal(demos.success, [True, True, True])
    renamed = tmp_path / "replay"  # no .zarr suffix: found by its .zgroup and data/state
    path.rename(renamed)
    assert read_demos(renamed).num_episodes == 3


def test_diffusion_policy_zarr_round_trip_and_zip(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    demos = DemoSet(rng.normal(size=(9, 5)), rng.normal(size=(9, 2)), np.zeros(9), [2, 9], [True, True])
    path = tmp_path / "expert.zarr"
    write_diffusion_policy_zarr(path, DemoSet(np.zeros((1, 5)), np.zeros((1, 2)), [0.0], [1], [True]))
    write_diffusion_policy_zarr(path, demos)  # replaces the older store
    assert zarr.open_group(path, mode="r").metadata.zarr_format == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["expert.zarr"]
    zipped = tmp_path / "expert.zarr.zip"
    with zipfile.ZipFile(zipped, "w") as archive:
        for member in path.rglob("*"):
            if member.is_file():
                archive.write(member, member.relative_to(path).as_posix())
    for source in (path, zipped):
        back = read_demos(source)
        for name in ("observations", "actions", "rewards", "episode_ends", "success"):
            np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
    failed = DemoSet(np.zeros((2, 5)), np.zeros((2, 2)), np.zeros(2), [1, 2], [True, False])
    with pytest.raises(OGPOError, match=r"episodes \[1\] are unsuccessful.*select_episodes"):
        write_diffusion_policy_zarr(tmp_path / "failed.zarr", failed)


def test_diffusion_policy_zarr_names_missing_arrays(tmp_path: Path) -> None:
    root = zarr.open_group(tmp_path / "partial.zarr", mode="w", zarr_format=2)
    root.create_array("data/state", data=np.zeros((3, 5), dtype=np.float32))
    with pytest.raises(OGPOError, match=r"lacks the array\(s\) data/action, meta/episode_ends"):
        read_diffusion_policy_zarr(tmp_path / "partial.zarr")


# ------------------------------------------------------------------------------------ dispatch and common errors


def test_missing_path_lists_candidates_and_the_expected_data_set(tmp_path: Path) -> None:
    with pytest.raises(OGPOError, match=r"not found: looked for .*nowhere, .*nowhere/D4RL/kitchen/complete-v2\. "
                                        r"Task 'kitchen-test' trains on Minari D4RL kitchen.*D4RL/kitchen/complete-v2"):
        read_demos(tmp_path / "nowhere", task=make_task())
    empty_root = tmp_path / "root"
    empty_root.mkdir()
    with pytest.raises(OGPOError, match=r"looked for .*root, .*root/D4RL/kitchen/complete-v2.*ogpo demos --task"):
        read_demos(empty_root, task=make_task(expert=lambda n, seed: None))
    with pytest.raises(OGPOError, match=r"missing\.npz"):
        read_demos(tmp_path / "missing.npz")


def test_data_set_root_resolves_through_task_datasets(kitchen_root) -> None:
    root, _, _ = kitchen_root
    demos = read_demos(root, task=make_task())
    assert demos.num_episodes == 11 and demos.obs_dim == 59
    with pytest.raises(OGPOError, match=r"observation size 59 and action size 9.*observation size 60 and action "
                                        r"size 9"):
        read_demos(root, task=make_task(obs_dim=60))


def test_filter_is_refused_for_formats_without_masks(kitchen_root) -> None:
    root, _, _ = kitchen_root
    with pytest.raises(OGPOError, match=r"is a Minari data set; filters .* only in robomimic files"):
        read_demos(root / "D4RL" / "kitchen" / "complete-v2", filter="train")


def test_corrupt_and_unrelated_files_are_reported(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all")
    for reader in (read_demos, read_robomimic_hdf5, read_minari):
        with pytest.raises(OGPOError, match=r"garbage\.hdf5 is not a readable hdf5 file"):
            reader(garbage)
    unrelated = tmp_path / "unrelated.h5"
    with h5py.File(unrelated, "w") as f:
        f.create_dataset("weights", data=np.zeros(3))
    with pytest.raises(OGPOError, match=r"neither robomimic .* nor Minari .*keys are weights"):
        read_demos(unrelated)
    with pytest.raises(OGPOError, match=r"unrelated\.h5 is not a robomimic file.*`env_args`"):
        read_robomimic_hdf5(unrelated)
    notes = tmp_path / "notes.txt"
    notes.write_text("x")
    with pytest.raises(OGPOError, match=r"unknown demonstration format '\.txt'"):
        read_demos(notes)
    with pytest.raises(OGPOError, match=r"no known demonstration layout"):
        read_demos(tmp_path)
    not_zip = tmp_path / "broken.zarr.zip"
    not_zip.write_bytes(b"nope")
    with pytest.raises(OGPOError, match=r"broken\.zarr\.zip is not a readable zarr group"):
        read_demos(not_zip)


def test_missing_robomimic_key_is_named(robomimic_file) -> None:
    path, _ = robomimic_file
    with h5py.File(path, "a") as f:
        del f["data/demo_2/actions"]
    with pytest.raises(OGPOError, match=r"/data/demo_2 lacks `actions`"):
        read_demos(path)


def test_minari_success_at_reset_does_not_count(tmp_path: Path) -> None:
    """Minari stores T+1 info rows (reset, then after each step): a True only in the reset row is no success,
    while a True in a step row is."""
    rng = np.random.default_rng(5)
    episodes = []
    for flagged_row in (0, 3):
        success = np.zeros(6, dtype=bool)
        success[flagged_row] = True
        episodes.append({"observations": rng.normal(size=(6, 39)), "actions": rng.normal(size=(5, 28)),
                         "rewards": rng.normal(size=5), "terminations": np.zeros(5, dtype=bool),
                         "truncations": np.eye(5, dtype=bool)[4], "infos/success": success})
    write_public_minari(tmp_path / "data", episodes, {"dataset_id": "D4RL/door/human-v2"}, False)
    np.testing.assert_array_equal(read_demos(tmp_path).success, [False, True])
