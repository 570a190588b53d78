"""The scripted robosuite experts for lift, can and square, and the demonstrations they record."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import episode_seed, get_task
from ogpo.envs.robomimic import default_env_args
from ogpo.envs.robosuite_experts import DEFAULT_NOISE_STD, expert_demos

pytestmark = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None, reason="robosuite is not installed")

SEED = 0


@pytest.fixture(scope="module")
def demos() -> dict[str, DemoSet]:
    # Two episodes per task cost about a second each for can and square, a quarter of that for lift.
    return {name: expert_demos(name, 2, SEED) for name in ("lift", "can", "square")}


@pytest.mark.parametrize("name", ["lift", "can", "square"])
def test_expert_succeeds(demos: dict[str, DemoSet], name: str) -> None:
    demo = demos[name]
    lengths = np.diff(np.concatenate([[0], demo.episode_ends]))
    assert demo.success.all(), f"{name}: episode lengths {lengths}, success {demo.success}"
    assert (lengths < get_task(name).max_episode_steps).all()


@pytest.mark.parametrize("name", ["lift", "can", "square"])
def test_demoset_matches_the_task_and_its_reward_convention(demos: dict[str, DemoSet], name: str) -> None:
    demo, task = demos[name], get_task(name)
    assert (demo.obs_dim, demo.act_dim) == (task.obs_dim, task.act_dim)
    assert demo.actions.dtype == np.float32 and np.abs(demo.actions).max() <= 1.0
    assert demo.sim_states is not None and demo.sim_states.shape[0] == len(demo.observations)
    import robosuite

    assert demo.env_meta == {**default_env_args(name), "env_version": robosuite.__version__}
    assert demo.model_xml is not None and demo.model_xml.startswith("<mujoco")
    assert f"seed {SEED}" in demo.source and f"noise std {DEFAULT_NOISE_STD}" in demo.source
    for start, end, success in zip(demo.episode_starts, demo.episode_ends, demo.success):
        rewards = demo.rewards[start:end]
        # -1 on every step until success, 0 on the success step, which is the episode's last.
        assert success and rewards[-1] == 0.0 and (rewards[:-1] == -1.0).all()


def test_recorded_actions_replay_open_loop_in_a_fresh_env(demos: dict[str, DemoSet]) -> None:
    demo = demos["lift"]
    env = get_task("lift").make_env()
    try:
        for episode, (start, end) in enumerate(zip(demo.episode_starts, demo.episode_ends)):
            obs, _ = env.reset(seed=episode_seed(SEED, 0, episode))
            for step in range(start, end):
                np.testing.assert_array_equal(
                    obs, demo.observations[step],
                    err_msg=f"episode {episode}, step {step - start}: a fresh env does not reproduce the demo "
                            f"(lift's cube size is drawn when the env is built; is robosuite seeded then?)",
                )
                np.testing.assert_array_equal(env.sim_state(), demo.sim_states[step])
                obs, reward, terminated, _, _ = env.step(demo.actions[step])
                assert reward == demo.rewards[step]
            assert terminated
    finally:
        env.close()


def test_unknown_task_is_refused() -> None:
    with pytest.raises(OGPOError, match="no scripted robosuite expert"):
        expert_demos("tool_hang", 1, 0)
