"""OGBench single-task envs, their oracle expert, and the OGBench npz reader/writer."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet
from ogpo.data.ogbench_npz import read_ogbench_npz, write_ogbench_npz
from ogpo.envs.registry import Task, get_task
from ogpo.envs.vector import VecEnv

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def task() -> Task:
    return get_task("cube-single")


@pytest.fixture(scope="module")
def demos(task: Task) -> DemoSet:
    # Shared by the expert and file tests: rolling the oracle costs about a second.
    return task.expert(5, 0)


def test_importing_the_suite_does_not_load_the_simulator() -> None:
    # The registry imports this module just to list tasks, so it must not pull in ogbench/mujoco.
    code = "import sys, ogpo.envs.ogbench; assert 'ogbench' not in sys.modules and 'mujoco' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, check=True)


def test_cube_single_task_follows_the_env_convention(task: Task) -> None:
    assert (task.obs_dim, task.act_dim, task.max_episode_steps) == (28, 5, 200)
    assert task.expert is not None and "noise std" in task.demo_source
    env = task.make_env()
    obs, _ = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (28,)
    next_obs, reward, terminated, truncated, info = env.step(np.zeros(5, dtype=np.float32))
    assert next_obs.dtype == np.float32
    assert (reward, terminated, truncated, info["success"]) == (-1.0, False, False, False)
    env.close()


def test_same_seed_gives_the_same_first_observation(task: Task) -> None:
    first, second = task.make_env(), task.make_env()
    np.testing.assert_array_equal(first.reset(seed=7)[0], second.reset(seed=7)[0])
    assert not np.array_equal(first.reset(seed=8)[0], second.reset(seed=7)[0])
    first.close()
    second.close()


def test_vecenv_counts_chunked_steps_exactly(task: Task) -> None:
    vec = VecEnv(task, num_envs=2, seed=0)
    vec.start()
    rng = np.random.default_rng(0)
    total_stepped, finished = 0, []
    running = np.zeros(2, dtype=np.int64)  # steps of each env's unfinished episode
    for _ in range(60):  # 240 steps per env: every env hits the 200-step limit once
        out = vec.step_chunk(rng.uniform(-1.0, 1.0, size=(2, 4, 5)).astype(np.float32))
        total_stepped += out.num_steps
        running += out.stepped.sum(axis=0)
        for record in out.finished:
            assert record.length == running[record.env_index]
            running[record.env_index] = 0
        finished += out.finished
    assert len(finished) == 2
    assert total_stepped == sum(r.length for r in finished) + running.sum()
    for record in finished:  # random actions never solve the task: -1 on each of the 200 steps
        assert (record.length, record.ret, record.success) == (200, -200.0, False)
    vec.close()


def test_expert_succeeds_and_records_the_task_convention(task: Task, demos: DemoSet) -> None:
    assert demos.num_episodes == 5 and demos.success.sum() >= 4
    demos.check_matches(task.obs_dim, task.act_dim, task.name)
    assert np.abs(demos.actions).max() <= 1.0
    last = demos.episode_ends - 1
    np.testing.assert_array_equal(demos.rewards[last][demos.success], 0.0)
    assert np.all(np.delete(demos.rewards, last[demos.success]) == -1.0)
    assert np.all(np.diff(np.concatenate([[0], demos.episode_ends])) <= task.max_episode_steps)


def test_expert_episodes_replay_exactly(task: Task, demos: DemoSet) -> None:
    again = task.expert(2, 0)
    steps = again.episode_ends[-1]
    np.testing.assert_array_equal(again.episode_ends, demos.episode_ends[:2])
    np.testing.assert_array_equal(again.observations, demos.observations[:steps])
    np.testing.assert_array_equal(again.actions, demos.actions[:steps])


@pytest.mark.parametrize("name,obs_dim", [("cube-double", 37), ("scene", 40), ("puzzle-3x3", 55)])
def test_other_ogbench_tasks_construct_and_their_oracle_succeeds(name: str, obs_dim: int) -> None:
    task = get_task(name)
    env = task.make_env()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (obs_dim,) == (task.obs_dim,)
    assert env.step(np.zeros(task.act_dim, dtype=np.float32))[1] == -1.0
    env.close()
    one = task.expert(1, 0)
    one.check_matches(task.obs_dim, task.act_dim, name)
    assert one.success.all()


def test_npz_round_trip(tmp_path: Path, demos: DemoSet) -> None:
    path = tmp_path / "demos.npz"
    qpos = np.arange(len(demos.observations) * 3, dtype=np.float32).reshape(-1, 3)
    write_ogbench_npz(path, demos, qpos=qpos, qvel=-qpos)
    loaded = read_ogbench_npz(path)
    for field in ("observations", "actions", "rewards", "episode_ends", "success"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(demos, field))
    with np.load(path) as raw:
        assert set(raw.files) == {"observations", "actions", "terminals", "rewards", "successes", "qpos", "qvel"}
        np.testing.assert_array_equal(np.flatnonzero(raw["terminals"] == 1.0), demos.episode_ends - 1)
        np.testing.assert_array_equal(raw["qpos"], qpos)


def test_write_uses_the_exact_path_and_leaves_no_temp_file(tmp_path: Path, demos: DemoSet) -> None:
    write_ogbench_npz(tmp_path / "demos.data", demos)
    assert [p.name for p in tmp_path.iterdir()] == ["demos.data"]
    assert read_ogbench_npz(tmp_path / "demos.data").num_episodes == demos.num_episodes


@pytest.mark.parametrize("terminal_dtype", [np.float32, bool])
def test_reads_a_file_in_ogbench_layout_without_rewards(tmp_path: Path, terminal_dtype: type) -> None:
    # The layout of OGBench's released data sets (e.g. cube-single-play-v0.npz): no rewards or successes.
    rng = np.random.default_rng(0)
    terminals = np.zeros(10, dtype=terminal_dtype)
    terminals[[3, 9]] = 1
    path = tmp_path / "cube-single-play-v0.npz"
    np.savez_compressed(
        path, observations=rng.normal(size=(10, 28)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(10, 5)).astype(np.float32), terminals=terminals,
        qpos=np.zeros((10, 21), np.float32), qvel=np.zeros((10, 20), np.float32),
    )
    loaded = read_ogbench_npz(path)
    np.testing.assert_array_equal(loaded.episode_ends, [4, 10])
    np.testing.assert_array_equal(loaded.rewards, np.zeros(10))
    np.testing.assert_array_equal(loaded.success, [False, False])
    assert "no `rewards`" in loaded.source and "no `successes`" in loaded.source
    loaded.check_matches(28, 5, "cube-single")


def test_missing_file_says_how_to_make_one(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.npz"
    with pytest.raises(OGPOError, match=r"not found.*nowhere\.npz.*ogpo demos --task cube-single.*download_datasets"):
        read_ogbench_npz(path)


def test_corrupt_file_is_reported(tmp_path: Path, demos: DemoSet) -> None:
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not an npz archive")
    with pytest.raises(OGPOError, match=r"garbage\.npz is not a readable npz archive"):
        read_ogbench_npz(garbage)
    truncated = tmp_path / "truncated.npz"
    write_ogbench_npz(truncated, demos)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(OGPOError, match=r"truncated\.npz is not a readable npz archive"):
        read_ogbench_npz(truncated)


def test_missing_key_is_named(tmp_path: Path) -> None:
    path = tmp_path / "partial.npz"
    np.savez(path, observations=np.zeros((4, 28), np.float32), actions=np.zeros((4, 5), np.float32))
    with pytest.raises(OGPOError, match=r"partial\.npz lacks the required array\(s\) terminals"):
        read_ogbench_npz(path)


def test_inconsistent_lengths_are_reported(tmp_path: Path) -> None:
    path = tmp_path / "ragged.npz"
    np.savez(path, observations=np.zeros((4, 28), np.float32), actions=np.zeros((3, 5), np.float32),
             terminals=np.array([0, 0, 0, 1], np.float32))
    with pytest.raises(OGPOError, match=r"ragged\.npz has arrays of inconsistent length.*actions: 3"):
        read_ogbench_npz(path)


def test_dimension_mismatch_names_both_sizes(demos: DemoSet) -> None:
    with pytest.raises(OGPOError, match=r"observation size 28 and action size 5.*observation size 37"):
        demos.check_matches(37, 5, "cube-double")
