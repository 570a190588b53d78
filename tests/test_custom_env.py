"""Your own environment: `--task gym:<id>` for a registered gymnasium env with flat Box spaces, and
`--task package.module:factory` for a function returning a Task, through BC, fine-tuning and evaluation."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

import ogpo
from ogpo import OGPOError
from ogpo.cli import main
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import GymTaskEnv, Task, get_task

SMALL = {"policy.hidden_dim": 32, "policy.num_layers": 2, "critic.hidden_dim": 32, "critic.num_layers": 2,
         "pretrain.max_steps": 300, "pretrain.eval_every": 300, "pretrain.eval_episodes": 4,
         "pretrain.clip_threshold": 0.0, "train.env_steps": 400, "train.warmup_env_steps": 100,
         "train.num_envs": 4, "train.eval_every": 400, "train.eval_episodes": 4, "train.eval_envs": 4,
         "train.checkpoint_every": 400, "actor.num_states": 8, "actor.group_size": 4, "critic.batch_size": 32,
         "actor.bc_batch_size": 16}


class Reach(gymnasium.Env):
    """A point that must reach a goal disc: obs (x, y, goal x, goal y), actions are velocities in [-1, 1]^2 with
    per-dimension bounds, -1 per step, success (`is_success`, as gymnasium-robotics names it) ends the episode."""

    def __init__(self, success_key: str = "is_success"):
        self.observation_space = gymnasium.spaces.Box(-2.0, 2.0, (4,), np.float32)
        self.action_space = gymnasium.spaces.Box(np.array([-1.0, -0.5], np.float32), np.array([1.0, 0.5], np.float32))
        self.success_key = success_key

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, 2)
        self.goal = self.np_random.uniform(-1, 1, 2)
        return self._obs(), {}

    def _obs(self):
        return np.concatenate([self.pos, self.goal]).astype(np.float32)

    def step(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.asarray(action), -2, 2)
        done = bool(np.linalg.norm(self.pos - self.goal) < 0.15)
        info = {self.success_key: done} if self.success_key else {}
        return self._obs(), 0.0 if done else -1.0, done, False, info


gymnasium.register("OgpoTestReach-v0", entry_point=Reach, max_episode_steps=60)
gymnasium.register("OgpoTestSilent-v0", entry_point=lambda: Reach(success_key=""), max_episode_steps=60)
gymnasium.register("OgpoTestDict-v0", entry_point=lambda: gymnasium.wrappers.TimeLimit(DictObs(), 10))
gymnasium.register("OgpoTestNoLimit-v0", entry_point=Reach)
gymnasium.register("OgpoTestOwnLimit-v0", entry_point=lambda: gymnasium.wrappers.TimeLimit(Reach(), 25))


class DictObs(Reach):
    def __init__(self):
        super().__init__()
        self.observation_space = gymnasium.spaces.Dict({"state": gymnasium.spaces.Box(-2, 2, (4,))})


def reach_demos(episodes: int = 30, seed: int = 0) -> DemoSet:
    """A noisy straight-line expert, in env units (the second action dimension is bounded by 0.5)."""
    env, rng = Reach(), np.random.default_rng(seed)
    obs_l, act_l, rew_l, ends, success = [], [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed * 1000 + episode)
        done = False
        for _ in range(60):
            direction = obs[2:] - obs[:2]
            action = np.clip(direction / max(np.linalg.norm(direction), 1e-6) + rng.normal(0, 0.3, 2), [-1, -0.5],
                             [1, 0.5])
            obs_l.append(obs)
            act_l.append(action)
            obs, reward, done, _, _ = env.step(action)
            rew_l.append(reward)
            if done:
                break
        ends.append(len(obs_l))
        success.append(done)
    return DemoSet(np.array(obs_l), np.array(act_l), np.array(rew_l), np.array(ends), np.array(success), "reach expert")


def make_reach_task() -> Task:
    """The factory a user writes for `--task test_custom_env:make_reach_task`."""
    return Task(name="reach", suite="mine", obs_dim=4, act_dim=2, max_episode_steps=60,
                make_env=lambda: get_task("gym:OgpoTestReach-v0").make_env(), reward="-1 per step",
                demo_source="reach_demos()", expert=lambda n, seed: reach_demos(n, seed),
                action_low=(-1.0, -0.5), action_high=(1.0, 0.5))


@pytest.mark.parametrize("spec", ["gym:OgpoTestReach-v0", "test_custom_env:make_reach_task"])
def test_own_env_through_bc_finetune_and_eval(spec, tmp_path):
    task = get_task(spec)
    assert (task.name, task.obs_dim, task.act_dim, task.max_episode_steps) == (spec, 4, 2, 60)
    assert tuple(task.action_high) == (1.0, 0.5)
    bc = ogpo.pretrain(spec, tmp_path / "bc", demos=reach_demos(), overrides=SMALL, progress=False)
    ft = ogpo.finetune(tmp_path / "bc", tmp_path / "ft", overrides=SMALL, progress=False)
    assert ft["env_steps"] >= 400 and bc["bc_success"] is not None
    chunk = ogpo.load_policy(tmp_path / "ft").act(np.zeros(4, np.float32))
    assert chunk.shape == (4, 2) and np.abs(chunk[:, 1]).max() <= 0.5 + 1e-6  # per-dimension bounds


def test_own_env_errors_name_the_fix():
    with pytest.raises(OGPOError, match="not a flat Box"):
        get_task("gym:OgpoTestDict-v0")
    with pytest.raises(OGPOError, match="gymnasium cannot make 'NoSuchEnv-v0'"):
        get_task("gym:NoSuchEnv-v0")
    with pytest.raises(OGPOError, match="cannot import 'nothing' from module 'test_custom_env'"):
        get_task("test_custom_env:nothing")
    with pytest.raises(OGPOError, match="returned DemoSet, not an ogpo.envs.registry.Task"):
        get_task("test_custom_env:reach_demos")
    # An env without a success key is refused when the task resolves (`ogpo config`, before any run) ...
    with pytest.raises(OGPOError, match="'OgpoTestSilent-v0' reports no success signal.*none of success, is_success"):
        get_task("gym:OgpoTestSilent-v0")
    # ... and one that stops reporting it later, at that step.
    env = GymTaskEnv("OgpoTestSilent-v0")
    env.reset(seed=0)
    with pytest.raises(OGPOError, match="reports no success signal.*none of success, is_success"):
        env.step(np.zeros(2, np.float32))


def test_gym_task_needs_an_episode_limit_and_takes_the_one_it_has():
    with pytest.raises(OGPOError, match=r"'OgpoTestNoLimit-v0' has no episode limit .*max_episode_steps=N") as err:
        get_task("gym:OgpoTestNoLimit-v0")
    assert "\n" not in str(err.value)  # one line
    assert get_task("gym:OgpoTestOwnLimit-v0").max_episode_steps == 25  # a TimeLimit the entry point adds


@pytest.mark.parametrize("argv, message", [
    (["--task", "gym:OgpoTestSilent-v0"], "'OgpoTestSilent-v0' reports no success signal: its step info has no keys"),
    (["--task", "gym:OgpoTestNoLimit-v0"], "'OgpoTestNoLimit-v0' has no episode limit"),
    (["--policy.network", "test_custom_env:residual_velocty"],
     "policy.network 'test_custom_env:residual_velocty': cannot import 'residual_velocty' from module 'test_custom_env'"),
    (["--policy.network", "test_custom_env"], "policy.network 'test_custom_env' is not of the form package.module:name"),
    (["--policy.network", "test_custom_env:SMALL"], "policy.network 'test_custom_env:SMALL' names a dict, not a function"),
])
def test_config_refuses_a_bad_env_or_network_before_anything_runs(argv, message, capsys):
    assert main(["config", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1  # one line: `ogpo: error: ...`


def test_config_resolves_a_network_and_a_gym_task(capsys):
    assert main(["config", "--task", "gym:OgpoTestReach-v0", "--policy.network", "test_custom_env:residual_velocity"]) == 0
    out = capsys.readouterr().out
    assert 'task = "gym:OgpoTestReach-v0"' in out and 'network = "test_custom_env:residual_velocity"' in out


class ResidualVelocity(torch.nn.Module):
    """A network a user might write: residual blocks with LayerNorm over concat(x, t, obs)."""

    def __init__(self, obs_dim: int, chunk_dim: int, width: int = 48):
        super().__init__()
        self.inp = torch.nn.Linear(chunk_dim + 1 + obs_dim, width)
        self.blocks = torch.nn.ModuleList(torch.nn.Sequential(torch.nn.LayerNorm(width), torch.nn.Linear(width, width),
                                                              torch.nn.GELU()) for _ in range(2))
        self.out = torch.nn.Linear(width, chunk_dim)

    def forward(self, x, t, obs):  # x [N, D], t [N], obs [N, O]
        h = self.inp(torch.cat([x, t[:, None], obs], -1))
        for block in self.blocks:
            h = h + block(h)
        return self.out(h)


def residual_velocity(obs_dim, chunk_dim, cfg):
    """The factory `--policy.network test_custom_env:residual_velocity` names."""
    return ResidualVelocity(obs_dim, chunk_dim)


@pytest.mark.parametrize("kind", ["flow", "diffusion"])
def test_own_network_is_fine_tuned_and_reloaded(kind, tmp_path):
    overrides = {**SMALL, "policy.network": "test_custom_env:residual_velocity", "policy.kind": kind}
    ogpo.pretrain("gym:OgpoTestReach-v0", tmp_path / "bc", demos=reach_demos(), overrides=overrides, progress=False)
    bc_policy = ogpo.load_policy(tmp_path / "bc")
    ft = ogpo.finetune(tmp_path / "bc", tmp_path / "ft", overrides=SMALL, progress=False)
    assert ft["env_steps"] >= 400
    from ogpo.train.checkpoint import load_checkpoint

    meta, states = load_checkpoint(tmp_path / "ft", groups=("policy",))
    assert meta["config"]["policy"]["network"] == "test_custom_env:residual_velocity"
    name = "velocity" if kind == "flow" else "epsilon"
    assert f"{name}.net.blocks.0.1.weight" in states["policy"]  # the user's module, trained and saved
    bc_weights = load_checkpoint(tmp_path / "bc", groups=("policy",))[1]["policy"]
    assert not torch.equal(bc_weights[f"{name}.net.out.weight"], states["policy"][f"{name}.net.out.weight"])
    assert ogpo.load_policy(tmp_path / "ft").act(np.zeros(4, np.float32)).shape == (4, 2)
    assert bc_policy.act(np.zeros((3, 4), np.float32)).shape == (3, 4, 2)
