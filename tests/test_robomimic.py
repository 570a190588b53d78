"""Robomimic tasks on robosuite 1.5: construction, seeding, chunked episodes, rebuilding from a file's env_args."""

from __future__ import annotations

import copy
import subprocess
import sys

import json

import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.data import read_demos, write_demos
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import get_task, task_from_metadata
from ogpo.envs.robomimic import default_env_args
from ogpo.envs.vector import VecEnv
from ogpo.utils import task_metadata

SIZES = {"lift": (19, 7, 300), "can": (23, 7, 300), "square": (23, 7, 400), "tool_hang": (53, 7, 1000),
         "transport": (59, 14, 800)}


def test_importing_the_suite_does_not_load_robosuite() -> None:
    code = "import sys, ogpo.envs.robomimic; assert 'robosuite' not in sys.modules and 'mujoco' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", list(SIZES))
def test_task_constructs_seeds_and_follows_the_convention(name: str) -> None:
    task = get_task(name)
    assert (task.obs_dim, task.act_dim, task.max_episode_steps) == SIZES[name]
    env = task.make_env()
    try:
        first, _ = env.reset(seed=7)
        again, _ = env.reset(seed=7)
        other, _ = env.reset(seed=8)
        assert first.shape == (task.obs_dim,) and first.dtype == np.float32
        np.testing.assert_array_equal(first, again)
        assert not np.array_equal(first, other)  # object placement depends on the seed
        obs, reward, terminated, truncated, info = env.step(np.zeros(task.act_dim, np.float32))
        assert obs.shape == (task.obs_dim,) and reward == -1.0 and not terminated and info["success"] is False
    finally:
        env.close()


def test_observation_is_robomimics_low_dim_concatenation() -> None:
    env = get_task("lift").make_env()
    try:
        obs, _ = env.reset(seed=0)
        raw = env.sim_env._get_observations(force_update=True)
        expected = np.concatenate([raw["robot0_eef_pos"], raw["robot0_eef_quat"], raw["robot0_gripper_qpos"],
                                   raw["object-state"]])
        np.testing.assert_allclose(obs, expected, rtol=0, atol=1e-6)
    finally:
        env.close()


def test_success_is_rewarded_zero_and_ends_the_episode() -> None:
    env = get_task("lift").make_env()
    try:
        env.reset(seed=0)
        sim = env.sim_env.sim
        # Raise the cube 10 cm: Lift's success check is the cube above the table by 4 cm.
        joint = env.sim_env.cube.joints[0]
        qpos = sim.data.get_joint_qpos(joint).copy()
        qpos[2] += 0.10
        sim.data.set_joint_qpos(joint, qpos)
        sim.forward()
        _, reward, terminated, _, info = env.step(np.zeros(7, np.float32))
        assert info["success"] and reward == 0.0 and terminated
    finally:
        env.close()


def test_chunked_episodes_in_worker_processes_count_every_step() -> None:
    task = get_task("lift")
    vec = VecEnv(task, 2, seed=0, workers=2)
    try:
        assert vec.num_workers == 2
        vec.start(1)
        total, finished = 0, []
        rng = np.random.default_rng(0)
        while not vec.all_idle:
            chunk = vec.step_chunk(rng.uniform(-1, 1, (2, 7, 7)).astype(np.float32))  # 7 does not divide 300
            total += chunk.num_steps
            finished += chunk.finished
        assert [r.length for r in finished] == [300, 300] and total == 600
    finally:
        vec.close()


def _random_demos(task, env_args: dict, episodes: int = 2, steps: int = 5) -> DemoSet:
    rng = np.random.default_rng(0)
    n = episodes * steps
    return DemoSet(rng.normal(size=(n, task.obs_dim)), rng.uniform(-1, 1, (n, task.act_dim)), -np.ones(n),
                   np.arange(1, episodes + 1) * steps, np.zeros(episodes, bool), "random", env_args)


def test_env_is_rebuilt_from_a_files_env_args(tmp_path) -> None:
    task = get_task("lift")
    env_args = default_env_args("lift")
    env_args["env_kwargs"]["controller_configs"]["kp"] = 90  # a robosuite-1.4 per-arm config, not the default
    path = write_demos(tmp_path / "lift.hdf5", _random_demos(task, env_args))
    demos = read_demos(path, task)
    rebuilt = task.in_env(demos.env_meta)
    assert rebuilt.env_meta == env_args
    # A checkpoint records the metadata, and loading rebuilds the same environment without extra flags.
    env = task_from_metadata(task_metadata(rebuilt)).make_env()
    try:
        arm = env.sim_env.robots[0].part_controllers["right"]
        assert np.allclose(arm.kp[:3], 90)  # the 1.4 config was converted and applied
    finally:
        env.close()


def test_a_file_from_another_environment_is_refused(tmp_path) -> None:
    env_args = copy.deepcopy(default_env_args("can"))
    with pytest.raises(OGPOError, match="PickPlaceCan.*lift"):
        get_task("lift").in_env(env_args)


def test_scripted_demos_are_written_as_robomimic_hdf5_and_read_back(tmp_path) -> None:
    from ogpo.cli import main

    import h5py
    import robosuite

    path = tmp_path / "lift.hdf5"
    assert main(["demos", "--task", "lift", "--episodes", "10", "--out", str(path)]) == 0
    task = get_task("lift")
    demos = read_demos(path, task)
    again = task.expert(10, 0)
    np.testing.assert_array_equal(demos.observations, again.observations)
    np.testing.assert_array_equal(demos.actions, again.actions)
    np.testing.assert_array_equal(demos.rewards, again.rewards)
    np.testing.assert_array_equal(demos.sim_states, again.sim_states)
    assert demos.success.all() and demos.env_meta == {**default_env_args("lift"), "env_version": robosuite.__version__}
    # Read the way robomimic's tools do. SequenceDataset(filter_by_attribute="train"): the mask's demo names, then
    # per demo its num_samples, obs/<key>, actions, rewards and dones.
    with h5py.File(path) as f:
        train = [name.decode("utf-8") for name in np.array(f["mask/train"][:])]
        valid = [name.decode("utf-8") for name in np.array(f["mask/valid"][:])]
        assert len(valid) == 1 and len(train) == 9 and set(train) | set(valid) == set(f["data"])
        for name in train:
            demo = f[f"data/{name}"]
            steps = demo.attrs["num_samples"]
            assert all(demo[f"obs/{key}"].shape[0] == steps for key in ("robot0_eef_pos", "object"))
            assert demo["actions"].shape == (steps, 7) and demo["dones"][-1] == 1 and demo["rewards"][-1] == 1
        # playback_dataset.py / dataset_states_to_obs.py: env_args (with env_version), then per demo the model XML
        # and the simulator states to reset to.
        env_meta = json.loads(f["data"].attrs["env_args"])
        assert env_meta["env_name"] == "Lift" and env_meta["env_version"] == robosuite.__version__
        xml = f["data/demo_0"].attrs["model_file"]
        assert xml.startswith("<mujoco") and f["data/demo_0/states"].shape[0] == f["data/demo_0"].attrs["num_samples"]
    env = task.make_env()  # the stored XML rebuilds the same model: reset to a stored state, step, compare
    try:
        env.sim_env.reset_from_xml_string(xml)
        env.sim_env.sim.set_state_from_flattened(demos.sim_states[0])
        env.sim_env.sim.forward()
        np.testing.assert_allclose(env.sim_state(), demos.sim_states[0], atol=1e-9)
    finally:
        env.close()


@pytest.mark.parametrize("name", list(SIZES))
def test_every_task_runs_a_chunked_episode_with_exact_step_counts(name: str) -> None:
    # A shortened limit keeps the test fast; the chunk of 7 does not divide it, so the last chunk is cut.
    from dataclasses import replace

    task = replace(get_task(name), max_episode_steps=30)
    vec = VecEnv(task, 1, seed=0, workers=0)
    try:
        vec.start(1)
        rng = np.random.default_rng(0)
        total, finished = 0, []
        while not vec.all_idle:
            chunk = vec.step_chunk(rng.uniform(-1, 1, (1, 7, task.act_dim)).astype(np.float32))
            total += chunk.num_steps
            finished += chunk.finished
        assert total == 30 and [r.length for r in finished] == [30] and not finished[0].success
        assert finished[0].ret == -30.0  # -1 per step until success
    finally:
        vec.close()


def _robosuite_rollout(name: str, controller: str, monkeypatch, steps: int = 40) -> tuple[list[np.ndarray], bool]:
    """Observations, rewards and MuJoCo states of two seeded episodes of random actions in robosuite env `name`,
    run with OGPO_ROBOSUITE_CONTROLLER=`controller`, and whether the fast substeps were installed."""
    from ogpo.envs import robosuite_control
    from ogpo.envs.robomimic import make_robosuite_env

    monkeypatch.setenv(robosuite_control.CONTROLLER_ENV_VAR, controller)
    env = make_robosuite_env(default_env_args(name))
    installed = robosuite_control.installed(env)
    actions = np.random.default_rng(0).uniform(-1, 1, (2, steps, env.action_dim))
    record = []
    for episode in range(2):
        env.rng.bit_generator.state = np.random.default_rng(episode).bit_generator.state
        record.extend(np.ravel(value) for value in env.reset().values())
        for action in actions[episode]:
            obs, reward, _, _ = env.step(action)
            record.extend([*(np.ravel(value) for value in obs.values()), np.array([reward])])
        record.extend([env.sim.data.qpos.copy(), env.sim.data.qvel.copy(), env.sim.data.ctrl.copy()])
    return record, installed


@pytest.mark.parametrize("name", ["can", "transport"])  # one robot, and two robots with an arm each
def test_fast_control_substeps_are_bit_identical_to_robosuites(name: str, monkeypatch) -> None:
    slow, slow_installed = _robosuite_rollout(name, "robosuite", monkeypatch)
    fast, fast_installed = _robosuite_rollout(name, "fast", monkeypatch)
    assert fast_installed and not slow_installed
    assert len(slow) == len(fast)
    assert all(np.array_equal(a, b) for a, b in zip(slow, fast))


def test_scripted_expert_is_unchanged_by_the_fast_control_substeps(monkeypatch) -> None:
    from ogpo.envs import robosuite_control
    from ogpo.envs.robosuite_experts import expert_demos

    demos = {}
    for controller in ("robosuite", "fast"):
        monkeypatch.setenv(robosuite_control.CONTROLLER_ENV_VAR, controller)
        demos[controller] = expert_demos("can", 1, seed=3)
    assert demos["fast"].success.all()
    for field in ("observations", "actions", "rewards", "episode_ends", "success", "sim_states"):
        assert np.array_equal(getattr(demos["robosuite"], field), getattr(demos["fast"], field)), field


def test_fast_control_substeps_decline_what_they_do_not_reproduce(monkeypatch) -> None:
    from ogpo.envs import robosuite_control
    from ogpo.envs.robomimic import make_robosuite_env

    args = default_env_args("lift")
    args["env_kwargs"]["lite_physics"] = False
    env = make_robosuite_env(args)
    assert "lite_physics" in robosuite_control.unsupported_reason(env)
    assert not robosuite_control.install(env)
    monkeypatch.setenv(robosuite_control.CONTROLLER_ENV_VAR, "quick")
    with pytest.raises(ValueError, match="OGPO_ROBOSUITE_CONTROLLER='quick'"):
        make_robosuite_env(default_env_args("lift"))
