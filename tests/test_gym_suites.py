"""The gymnasium suites: Franka Kitchen and Adroit (gymnasium-robotics) and Push-T (gym-pusht)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ogpo.envs.registry import Task, all_tasks, get_task
from ogpo.envs.vector import VecEnv

REPO_ROOT = Path(__file__).resolve().parents[1]
SUITES = ("kitchen", "adroit", "pusht")
TASKS = [t.name for t in all_tasks() if t.suite in SUITES]

# (obs_dim, act_dim, episode limit, action bounds), checked against REFERENCE.md and the envs' own specs.
EXPECTED = {
    "kitchen-complete": (59, 9, 280, (-1.0, 1.0)),
    "kitchen-mixed": (59, 9, 280, (-1.0, 1.0)),
    "kitchen-partial": (59, 9, 280, (-1.0, 1.0)),
    "door": (39, 28, 200, (-1.0, 1.0)),
    "hammer": (46, 26, 200, (-1.0, 1.0)),
    "pen": (45, 24, 100, (-1.0, 1.0)),
    "relocate": (39, 30, 200, (-1.0, 1.0)),
    "pusht": (5, 2, 300, (0.0, 512.0)),
    "pusht-keypoints": (20, 2, 300, (0.0, 512.0)),
    "pusht-image": (5, 2, 300, (0.0, 512.0)),
}


@pytest.fixture(scope="module")
def envs():
    # One env per task, shared by the tests: Kitchen takes about half a second to build.
    built = {name: get_task(name).make_env() for name in TASKS}
    yield built
    for env in built.values():
        env.close()


def _random_actions(task: Task, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return rng.uniform(task.action_low, task.action_high, size=(*shape, task.act_dim)).astype(np.float32)


def test_every_task_is_registered_with_its_dimensions_and_data_sets() -> None:
    assert sorted(TASKS) == sorted(EXPECTED)
    for name, (obs_dim, act_dim, limit, bounds) in EXPECTED.items():
        task = get_task(name)
        assert (task.obs_dim, task.act_dim, task.max_episode_steps) == (obs_dim, act_dim, limit), name
        assert (task.action_low, task.action_high) == bounds, name
        assert task.datasets and task.reward and task.demo_source, name
    assert get_task("kitchen-mixed").datasets == ("D4RL/kitchen/mixed-v2",)
    assert get_task("door").datasets == ("D4RL/door/human-v2", "D4RL/door/cloned-v2", "D4RL/door/expert-v2")
    assert get_task("pusht").datasets[0] == "pusht/pusht_cchi_v7_replay.zarr"


def test_importing_the_suites_does_not_load_a_simulator() -> None:
    code = (
        "import sys, ogpo.envs.kitchen, ogpo.envs.adroit, ogpo.envs.pusht; "
        "loaded = [m for m in ('mujoco', 'gymnasium_robotics', 'gym_pusht', 'pygame', 'pymunk') if m in sys.modules]; "
        "assert not loaded, loaded"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, check=True)


def test_building_an_env_prints_nothing() -> None:
    # gymnasium-robotics prints a notice on import and pygame a greeting; neither may reach the user.
    code = (
        "from ogpo.envs.registry import get_task\n"
        "for name in ('door', 'kitchen-complete', 'pusht'):\n"
        "    env = get_task(name).make_env(); env.reset(seed=0); env.step(env.action_space.sample())\n"
    )
    out = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code], cwd=REPO_ROOT, check=True,
                         capture_output=True, text=True)
    assert out.stdout == "" and out.stderr == ""


@pytest.mark.parametrize("name", TASKS)
def test_spaces_dtypes_and_seeded_resets(envs, name: str) -> None:
    task, env = get_task(name), envs[name]
    assert env.observation_space.shape == (task.obs_dim,) and env.action_space.shape == (task.act_dim,)
    assert (env.action_space.low.min(), env.action_space.high.max()) == (task.action_low, task.action_high)
    first, _ = env.reset(seed=11)
    assert first.dtype == np.float32 and first.shape == (task.obs_dim,)
    obs, reward, terminated, truncated, info = env.step(_random_actions(task, np.random.default_rng(0), ()))
    assert obs.dtype == np.float32 and obs.shape == (task.obs_dim,)
    assert isinstance(reward, float) and isinstance(info["success"], bool)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    again, _ = env.reset(seed=11)
    np.testing.assert_array_equal(first, again)
    other, _ = env.reset(seed=12)
    assert not np.array_equal(first, other)


@pytest.mark.parametrize("name", TASKS)
def test_vecenv_counts_chunked_steps_exactly(name: str) -> None:
    # Chunks of 3 do not divide any of the limits (280, 200, 100, 300), so the last chunk is cut short.
    task = get_task(name)
    vec = VecEnv(task, num_envs=2, seed=0)
    vec.start(1)
    rng = np.random.default_rng(0)
    total, finished = 0, []
    while not vec.all_idle:
        out = vec.step_chunk(_random_actions(task, rng, (2, 3)))
        total += out.num_steps
        finished += out.finished
    vec.close()
    assert sorted(r.env_index for r in finished) == [0, 1]
    assert total == sum(r.length for r in finished)
    for record in finished:  # random actions never reach these goals, and no task ends early without success
        assert (record.length, record.success) == (task.max_episode_steps, False)
        if task.suite == "kitchen":
            assert record.ret in (0.0, 1.0, 2.0, 3.0)
        if task.name == "pusht":
            assert 0.0 <= record.ret < task.max_episode_steps
        if task.name == "pusht-keypoints":  # sparse: -1 on every step that does not reach the goal
            assert record.ret == -task.max_episode_steps


@pytest.mark.parametrize("name", ["kitchen-complete", "kitchen-mixed"])
def test_kitchen_rewards_each_subtask_once_and_succeeds_when_all_are_done(envs, name: str) -> None:
    import mujoco
    from gymnasium_robotics.envs.franka_kitchen import kitchen_env

    env = envs[name]
    env.reset(seed=0)
    sim = env.unwrapped
    subtasks = env.subtasks
    assert set(subtasks) == (
        {"microwave", "kettle", "light switch", "slide cabinet"} if name == "kitchen-complete"
        else {"microwave", "kettle", "bottom burner", "light switch"}
    )
    zero = np.zeros(9, dtype=np.float32)
    for k, subtask in enumerate(subtasks):
        # Put the subtask's joints at their goal, as if the arm had done it.
        sim.data.qpos[kitchen_env.OBS_ELEMENT_INDICES[subtask]] = kitchen_env.OBS_ELEMENT_GOALS[subtask]
        mujoco.mj_forward(sim.model, sim.data)
        _, reward, terminated, _, info = env.step(zero)
        last = k == len(subtasks) - 1
        assert (reward, info["success"], terminated) == (1.0, last, last), subtask
        if not last:  # a completed subtask is not paid again
            _, reward, terminated, _, info = env.step(zero)
            assert (reward, info["success"], terminated) == (0.0, False, False), subtask


def test_adroit_door_reward_is_d4rl_s_and_success_is_the_env_s(envs) -> None:
    env = envs["door"]
    env.reset(seed=0)
    sim = env.unwrapped
    _, reward, terminated, _, info = env.step(np.zeros(28, dtype=np.float32))
    palm, handle = sim.data.site_xpos[sim.grasp_site_id], sim.data.site_xpos[sim.handle_site_id]
    hinge = sim.data.qpos[sim.door_hinge_addrs]
    # D4RL/DAPG's door reward with the door still shut (no bonuses): every term is a penalty.
    d4rl = -0.1 * np.linalg.norm(palm - handle) - 0.1 * (hinge - 1.57) ** 2 - 1e-5 * np.sum(sim.data.qvel**2)
    assert reward == pytest.approx(float(d4rl), abs=1e-9) and reward < 0
    assert (info["success"], terminated) == (False, False)
    # Swing the door open: the env's own success flag, and still no termination (D4RL runs all 200 steps).
    qpos, qvel = sim.data.qpos.copy(), sim.data.qvel.copy()
    qpos[sim.door_hinge_addrs] = 1.5
    sim.set_state(qpos, qvel * 0)
    _, reward, terminated, _, info = env.step(np.zeros(28, dtype=np.float32))
    assert (info["success"], terminated) == (True, False) and reward > 10


def test_adroit_hammer_and_relocate_rewards_are_d4rl_s(envs) -> None:
    # The sign fix: D4RL/DAPG penalise the palm's distance to the object, -0.1 * |palm - object|.
    hammer = envs["hammer"]
    hammer.reset(seed=0)
    sim = hammer.unwrapped
    _, reward, *_ = hammer.step(np.zeros(26, dtype=np.float32))
    data = sim.data
    palm, tool = data.site_xpos[sim.S_grasp_site_id], data.xpos[sim.obj_body_id]
    head, nail = data.site_xpos[sim.tool_site_id], data.site_xpos[sim.target_obj_site_id]
    goal = data.site_xpos[sim.goal_site_id]
    d4rl = (-0.1 * np.linalg.norm(palm - tool) - np.linalg.norm(head - nail) - 10 * np.linalg.norm(nail - goal)
            - 1e-2 * np.linalg.norm(data.qvel))  # the hammer still lies on the table: no bonus
    assert reward == pytest.approx(float(d4rl), abs=1e-9)

    relocate = envs["relocate"]
    relocate.reset(seed=0)
    sim = relocate.unwrapped
    _, reward, *_ = relocate.step(np.zeros(30, dtype=np.float32))
    palm, ball = sim.data.site_xpos[sim.S_grasp_site_id], sim.data.xpos[sim.obj_body_id]
    assert ball[2] < 0.04  # on the table, far from the target: only the hand-to-ball term
    assert reward == pytest.approx(float(-0.1 * np.linalg.norm(palm - ball)), abs=1e-9) and reward < 0


def test_pusht_block_at_the_goal_is_success_and_ends_the_episode(envs) -> None:
    env = envs["pusht"]
    obs, _ = env.reset(seed=0)
    sim = env.unwrapped
    _, reward, terminated, _, info = env.step(obs[:2])  # hold the agent where it is
    assert 0.0 <= reward < 1.0 and (info["success"], terminated) == (False, False)
    # Put the block on the goal pose (angle first: pymunk rotates about the centre of gravity) and step once.
    goal_x, goal_y, goal_angle = sim.goal_pose
    sim.block.angle = goal_angle
    sim.block.position = (goal_x, goal_y)
    sim.block.velocity, sim.block.angular_velocity = (0, 0), 0
    sim.agent.position = (60.0, 60.0)
    obs, reward, terminated, _, info = env.step(np.array([60.0, 60.0], dtype=np.float32))
    np.testing.assert_allclose(obs[2:], [goal_x, goal_y, goal_angle], atol=1e-3)
    assert (reward, info["success"], terminated) == (1.0, True, True)


@pytest.fixture(scope="module")
def pusht_demos():
    return get_task("pusht").expert(3, 0)  # about half a second per episode


def test_pusht_expert_succeeds_and_records_the_task_convention(envs, pusht_demos) -> None:
    from ogpo.envs.pusht import GOAL_POSE

    task = get_task("pusht")
    envs["pusht"].reset(seed=0)
    np.testing.assert_array_equal(envs["pusht"].unwrapped.goal_pose, GOAL_POSE)  # the planner's goal is the env's
    assert pusht_demos.num_episodes == 3 and pusht_demos.success.all()
    pusht_demos.check_matches(task.obs_dim, task.act_dim, task.name)
    assert pusht_demos.actions.min() >= 0.0 and pusht_demos.actions.max() <= 512.0
    lengths = np.diff(np.concatenate([[0], pusht_demos.episode_ends]))
    assert np.all(lengths < task.max_episode_steps)
    last = pusht_demos.episode_ends - 1
    np.testing.assert_array_equal(pusht_demos.rewards[last], 1.0)  # success: coverage > 0.95 pays 1
    assert np.all((pusht_demos.rewards >= 0.0) & (pusht_demos.rewards <= 1.0))


def test_pusht_expert_episodes_replay_exactly(pusht_demos) -> None:
    again = get_task("pusht").expert(1, 0)
    steps = again.episode_ends[-1]
    np.testing.assert_array_equal(again.episode_ends, pusht_demos.episode_ends[:1])
    np.testing.assert_array_equal(again.observations, pusht_demos.observations[:steps])
    np.testing.assert_array_equal(again.actions, pusht_demos.actions[:steps])


# ------------------------------------------------------------------------------------ Push-T keypoints (the authors')


def test_pusht_keypoints_follow_the_block_pose_in_diffusion_policys_layout() -> None:
    import shapely.geometry as sg

    from ogpo.envs.pusht import _T_OUTLINE, block_keypoints_local, keypoint_observation

    local = block_keypoints_local()
    assert local.shape == (9, 2)
    tee = sg.Polygon(_T_OUTLINE)  # every keypoint is a T pixel shifted by less than one pixel per axis
    assert all(tee.distance(sg.Point(p)) < 1.5 for p in local)
    assert np.linalg.norm(local[:, None] - local[None], axis=-1)[~np.eye(9, dtype=bool)].min() > 15  # spread out
    state = np.array([[100.0, 50.0, 300.0, 200.0, np.pi / 2]])
    obs = keypoint_observation(state)[0]  # [20]: 9 (x, y) block keypoints, then the agent
    rotated = np.stack([-local[:, 1], local[:, 0]], 1) + [300.0, 200.0]  # a quarter turn: (x, y) -> (-y, x)
    np.testing.assert_allclose(obs[:18].reshape(9, 2), rotated, atol=1e-4)
    np.testing.assert_array_equal(obs[18:], [100.0, 50.0])


def test_pusht_keypoints_env_pays_the_sparse_reward(envs) -> None:
    from ogpo.envs.pusht import keypoint_observation

    env = envs["pusht-keypoints"]
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs, keypoint_observation(info["state"]), atol=1e-4)
    _, reward, terminated, _, info = env.step(obs[18:])
    assert (reward, info["success"], terminated) == (-1.0, False, False)
    sim = env.unwrapped
    goal_x, goal_y, goal_angle = sim.goal_pose
    sim.block.angle, sim.block.position = goal_angle, (goal_x, goal_y)
    sim.block.velocity, sim.block.angular_velocity = (0, 0), 0
    sim.agent.position = (60.0, 60.0)
    _, reward, terminated, _, info = env.step(np.array([60.0, 60.0], dtype=np.float32))
    assert (reward, info["success"], terminated) == (0.0, True, True)


def test_pusht_evaluation_scores_each_episodes_best_coverage() -> None:
    from ogpo.envs.vector import VecEnv

    vec = VecEnv(get_task("pusht-keypoints"), num_envs=2, seed=0)
    vec.start(1)
    best, finished = np.zeros(2), []
    while not vec.all_idle:  # hold the agent still: the block never moves, so its coverage stays the reset's
        out = vec.step_chunk(np.repeat(vec.obs[:, None, 18:20], 4, axis=1))
        finished += out.finished
    vec.close()
    for record in finished:
        assert record.score is not None and 0.0 <= record.score < 0.95 and not record.success
    env = get_task("pusht-keypoints").make_env()
    for record in finished:  # the same reset, stepped in place, covers the goal by exactly that much
        obs, _ = env.reset(seed=record_seed(record))
        _, _, _, _, info = env.step(obs[18:20])
        assert record.score == pytest.approx(info["coverage"], abs=1e-6)


def record_seed(record) -> int:
    from ogpo.envs.registry import episode_seed

    return episode_seed(0, record.env_index, record.episode_index)


def test_public_pusht_zarr_reads_as_keypoints_with_sparse_rewards(tmp_path: Path) -> None:
    import zarr

    from ogpo import OGPOError
    from ogpo.data import read_demos
    from ogpo.data.demoset import DemoSet
    from ogpo.envs.pusht import keypoints_from_dataset, keypoint_observation

    rng = np.random.default_rng(3)
    state = np.concatenate([rng.uniform(50, 450, (7, 4)), rng.uniform(0, 2 * np.pi, (7, 1))], 1).astype(np.float32)
    path = tmp_path / "pusht" / "pusht_cchi_v7_replay.zarr"  # the public layout, as diffusion_policy ships it
    root = zarr.open_group(path, mode="w", zarr_format=2)
    for name, value in {"data/state": state, "data/action": rng.uniform(0, 512, (7, 2)).astype(np.float32),
                        "data/keypoint": rng.uniform(0, 512, (7, 9, 2)).astype(np.float32),
                        "data/n_contacts": np.zeros((7, 1), np.float32),
                        "meta/episode_ends": np.array([3, 7])}.items():
        root.create_array(name, data=value)
    demos = read_demos(tmp_path, get_task("pusht-keypoints"))  # found under the data-set root by its path
    np.testing.assert_allclose(demos.observations, keypoint_observation(state), atol=1e-4)
    np.testing.assert_array_equal(demos.sim_states, state)
    np.testing.assert_array_equal(demos.rewards, [-1, -1, 0, -1, -1, -1, 0])  # 0 where each episode succeeds
    assert read_demos(path, get_task("pusht")).obs_dim == 5  # the state task reads the same file as it is
    agent_only = DemoSet(state[:, :2], state[:, :2], np.zeros(7), [3, 7], [True, True], source="lerobot/pusht")
    with pytest.raises(OGPOError, match="lerobot/pusht stores only the agent position"):
        keypoints_from_dataset(agent_only)


def test_pusht_keypoint_expert_writes_the_zarr_layout_and_reads_back_the_same(tmp_path: Path, pusht_demos) -> None:
    from ogpo.pipeline import generate_demos
    from ogpo.data import read_demos

    demos = generate_demos("pusht-keypoints", 1, 0, tmp_path)
    assert (tmp_path / "demos.zarr" / ".zgroup").is_file() and demos.success.all()
    steps = pusht_demos.episode_ends[0]  # the same planner rollout as the state task's first episode
    np.testing.assert_array_equal(demos.sim_states, pusht_demos.observations[:steps])
    np.testing.assert_array_equal(demos.actions, pusht_demos.actions[:steps])
    assert demos.rewards[-1] == 0.0 and np.all(demos.rewards[:-1] == -1.0)
    back = read_demos(tmp_path / "demos.zarr", get_task("pusht-keypoints"))
    for name in ("observations", "actions", "rewards", "episode_ends", "success", "sim_states"):
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name), err_msg=name)
