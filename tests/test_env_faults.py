"""Simulator faults end only their episode: an env that raises mid-episode, one that returns NaN, a reset that
fails, and an env worker process killed mid-chunk. Each is a failed, truncated episode, the env (or worker) is
rebuilt, training and evaluation go on, and too many faults stop the run with a clear error."""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace

import numpy as np
import pytest
import torch

import ogpo
from ogpo import OGPOError
from ogpo.buffers import ReplayBuffer
from ogpo.envs.registry import Task, episode_seed, get_task
from ogpo.envs.toy import PointMazeEnv
from ogpo.envs.vector import VecEnv
from ogpo.train.evaluate import evaluate

FAULTS_VAR = "OGPO_TEST_ENV_FAULTS"
"""`kind@seed@step,...`: the episode reset with `seed` faults at `step` (kind raise, nan or exit); `reset@seed@0`
makes the first reset with that seed fail. Read from the environment so that worker processes see it too."""
BUILT: list[int] = []  # pids of the processes that built a FaultyPointMaze, one entry per build


class PhysicsError(RuntimeError):
    """Stands in for dm_control's / MuJoCo's instability error."""


class FaultyPointMaze(PointMazeEnv):
    def __init__(self):
        BUILT.append(os.getpid())
        self.faults = [f.split("@") for f in os.environ.get(FAULTS_VAR, "").split(",") if f]
        self.seed, self.steps = None, 0

    def reset(self, *, seed=None, options=None):
        for kind, fault_seed, _ in self.faults:
            if kind == "reset" and int(fault_seed) == seed and seed not in FAILED_RESETS:
                FAILED_RESETS.add(seed)
                raise PhysicsError("unstable initial state")
        self.seed, self.steps = seed, 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        for kind, fault_seed, step in self.faults:
            if kind != "reset" and int(fault_seed) == self.seed and int(step) == self.steps:
                if kind == "raise":
                    raise PhysicsError("Physics state is invalid. Warning(s) raised: mjWARN_BADQACC")
                if kind == "exit":
                    os._exit(1)  # the worker process dies mid-chunk
                self.steps += 1
                obs, reward, terminated, truncated, info = super().step(action)
                return obs * np.nan, reward, terminated, truncated, info
        self.steps += 1
        return super().step(action)


FAILED_RESETS: set[int] = set()


def faulty_task() -> Task:
    return replace(get_task("toy-pointmaze"), name="test_env_faults:faulty_task", make_env=FaultyPointMaze)


def faults(monkeypatch, *specs: tuple[str, int, int, int]) -> None:
    """(kind, env, episode, step) for a VecEnv of seed 0."""
    monkeypatch.setenv(FAULTS_VAR, ",".join(f"{k}@{episode_seed(0, e, n)}@{s}" for k, e, n, s in specs))


def roll(vec: VecEnv, episodes: int, horizon: int = 8) -> tuple[list, list]:
    """Run `episodes` episodes per env to the end with random chunks; returns (records, chunks)."""
    rng = np.random.default_rng(0)
    vec.start(episodes)
    records, chunks = [], []
    while not vec.all_idle:
        chunk = vec.step_chunk(rng.uniform(-1, 1, (vec.num_envs, horizon, 2)).astype(np.float32))
        records += chunk.finished
        chunks.append(chunk)
    return records, chunks


def test_an_env_that_raises_or_returns_nan_ends_only_that_episode(monkeypatch):
    faults(monkeypatch, ("raise", 0, 0, 3), ("nan", 1, 1, 10))
    BUILT.clear()
    vec = VecEnv(faulty_task(), 2, seed=0, workers=0)
    records, chunks = roll(vec, 3)
    by_env = {(r.env_index, r.episode_index): r for r in records}
    assert len(records) == 6 and vec.faults == 2
    raised, nan = by_env[0, 0], by_env[1, 1]
    assert raised.fault.startswith("PhysicsError") and raised.length == 3 and not raised.success
    assert nan.fault == "non-finite observation or reward" and nan.length == 10 and not nan.success
    assert all(r.fault is None for k, r in by_env.items() if k not in ((0, 0), (1, 1)))
    assert len(BUILT) == 4  # two envs, then one rebuild per fault
    stepped = np.concatenate([c.next_obs[c.stepped] for c in chunks])
    assert np.isfinite(stepped).all()  # the faulty step is never returned
    # The last good step before a fault is the episode's truncated end.
    fault_chunk = next(c for c in chunks if 0 in c.faulted)
    assert fault_chunk.truncated[2, 0] and not fault_chunk.terminated[2, 0] and not fault_chunk.stepped[3:, 0].any()
    assert sum(c.truncated.sum() + c.terminated.sum() for c in chunks) == len(records)
    vec.close()


def test_a_reset_that_fails_is_retried_on_a_rebuilt_env(monkeypatch):
    FAILED_RESETS.clear()
    faults(monkeypatch, ("reset", 1, 0, 0))
    vec = VecEnv(faulty_task(), 2, seed=0, workers=0)
    records, _ = roll(vec, 1)
    assert len(records) == 2 and all(r.fault is None for r in records) and vec.faults == 1
    vec.close()


def test_a_worker_killed_mid_chunk_is_restarted_and_ends_the_episodes_it_held(monkeypatch):
    faults(monkeypatch, ("exit", 0, 1, 5))
    vec = VecEnv(faulty_task(), 3, seed=0, workers=2)  # worker 0 holds envs 0 and 1, worker 1 holds env 2
    first_pid = vec._groups[0].process.pid
    records, _ = roll(vec, 2)
    assert vec._groups[0].process.pid != first_pid and vec._groups[0].process.is_alive()
    died = [r for r in records if r.fault is not None]
    assert {r.env_index for r in died} <= {0, 1} and 0 in {r.env_index for r in died}
    assert all("env worker process" in r.fault and not r.success for r in died)
    assert len(records) == 6 and vec.faults == len(died)  # every env still ran its 2 episodes
    vec.close()


def slow_pointmaze(slow: str) -> PointMazeEnv:
    """A toy env that takes a second to build (`slow` "start") or to reset ("command")."""
    if slow == "start":
        time.sleep(1.0)
    env = PointMazeEnv()
    if slow == "command":
        reset = env.reset
        env.reset = lambda **kwargs: (time.sleep(1.0), reset(**kwargs))[1]
    return env


@pytest.mark.parametrize("slow", ["start", "command"])
def test_a_worker_whose_learner_is_gone_exits_without_a_traceback(slow):
    """A learner stopped (SIGTERM between two runs of a sweep) while its worker builds the envs, or killed while the
    worker runs a command, leaves a closed pipe: the worker returns (exit code 0) instead of raising on it."""
    import multiprocessing
    from functools import partial

    from ogpo.envs.vector import _worker_main

    context = multiprocessing.get_context("spawn")
    learner, worker = context.Pipe()
    process = context.Process(target=_worker_main, args=(worker, partial(slow_pointmaze, slow), 1), daemon=True)
    process.start()
    worker.close()
    if slow == "command":
        assert learner.recv() == ("ready", None)
        learner.send({0: ("reset", 0, False)})
    learner.close()  # the learner is gone before the worker's next reply
    process.join(timeout=120)
    assert process.exitcode == 0


def test_too_many_faults_in_the_window_stop_with_a_clear_error(monkeypatch):
    faults(monkeypatch, *[("raise", e, n, 1) for e in range(2) for n in range(5)])
    vec = VecEnv(faulty_task(), 2, seed=0, workers=0, fault_limit=3, fault_window=10)
    with pytest.raises(OGPOError, match=r"4 simulator faults in the last \d+ episodes .*env_fault_limit=3"):
        roll(vec, 5)
    vec.close()


def test_a_fault_before_the_chunks_first_step_closes_the_stored_episode():
    replay = ReplayBuffer(1, 32, obs_dim=1, act_dim=1)
    row, no = torch.tensor([0]), torch.tensor([False])
    for t in range(3):
        replay.add(row, torch.full((1, 1), float(t)), torch.zeros(1, 1), torch.ones(1), no, no,
                   torch.full((1, 1), t + 1.0), no)
    replay.close_episodes(row)
    replay.close_episodes(row)  # nothing left open: a no-op
    assert replay.done[0, :3].tolist() == [False, False, True] and not replay.terminated[0, :3].any()
    replay.add(row, torch.full((1, 1), 10.0), torch.zeros(1, 1), torch.ones(1), no, no, torch.full((1, 1), 11.0), no)
    torch.manual_seed(0)
    batch = replay.sample(64, horizon=4, gamma=0.5)
    from_step_1 = batch.obs[:, 0] == 1.0
    assert from_step_1.any()
    assert (batch.length[from_step_1] == 2).all() and torch.allclose(batch.bootstrap[from_step_1], torch.tensor(0.25))
    assert (batch.next_obs[from_step_1, 0] == 3.0).all()  # bootstraps from its own episode, not the next one


def test_training_and_evaluation_go_on_through_faults(monkeypatch, tmp_path):
    spec = "test_env_faults:faulty_task"
    overrides = {"pretrain.max_steps": 50, "pretrain.eval_every": 50, "pretrain.eval_episodes": 4,
                 "pretrain.num_demos": 10, "train.eval_envs": 4, "train.eval_episodes": 8}
    bc = ogpo.pretrain(spec, tmp_path / "bc", overrides=overrides, progress=False)
    # Training envs (seed 0): env 0 faults in its first and third episode; evaluation envs (seed 1): env 2's first.
    monkeypatch.setenv(FAULTS_VAR, ",".join([f"raise@{episode_seed(0, 0, 0)}@4", f"nan@{episode_seed(0, 0, 2)}@0",
                                             f"raise@{episode_seed(1, 2, 0)}@2"]))
    result = ogpo.finetune(bc["run_dir"], tmp_path / "run", progress=False,
                           overrides={**overrides, "train.env_steps": 600, "train.warmup_env_steps": 200,
                                      "train.eval_every": 600, "train.num_envs": 2, "train.log_every": 200})
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    faults_logged = [r["train/env_faults"] for r in rows if "train/env_faults" in r]
    assert result["env_steps"] >= 600 and faults_logged[-1] == 2
    evals = [r for r in rows if "eval/success_rate" in r and r["phase"] == "online"]
    assert all(r["eval/episodes"] == 8 and r["eval/env_faults"] == 1 for r in evals)


def test_an_evaluation_episode_a_fault_ends_at_a_chunks_first_step_gives_no_q_vs_mc_pairs(monkeypatch):
    """The Q-vs-Monte-Carlo probe scores a chunk before it runs; a fault at that chunk's first step ends the episode
    with no step after the decision. A cut episode's returns are not the policy's: its decisions are dropped, the
    other episodes' kept."""
    from ogpo.config import build_config
    from ogpo.normalization import Normalizer
    from ogpo.policies import make_policy
    from ogpo.train.value_probe import ValueProbe

    task = faulty_task()
    cfg = build_config("cpu", task="toy-pointmaze", overrides={"policy.hidden_dim": 16, "policy.num_layers": 1})
    policy = make_policy(task.obs_dim, task.act_dim, cfg.policy)
    norm = Normalizer(np.zeros(task.obs_dim, np.float32), np.ones(task.obs_dim, np.float32), -np.ones(2, np.float32),
                      np.ones(2, np.float32))
    monkeypatch.setenv(FAULTS_VAR, f"raise@{episode_seed(0, 1, 0)}@{2 * policy.horizon}")  # env 1's third chunk
    probe = ValueProbe(lambda obs, chunks, frames: torch.zeros(len(obs)), gamma=0.9)
    result = evaluate(task, policy, norm, 3, 3, seed=0, probe=probe)
    assert result["eval/env_faults"] == 1 and result["eval/episodes"] == 3
    assert len(probe.pairs) == 2 * -(-task.max_episode_steps // policy.horizon)  # the two whole episodes' chunks


def test_a_mujoco_instability_in_robosuite_is_a_fault_not_a_silent_reset(tmp_path, monkeypatch):
    # MuJoCo answers a huge velocity by resetting the simulation with a warning, and robosuite goes on; the env
    # turns that into a fault, so the episode ends instead of continuing from the reset state.
    from ogpo.envs.robomimic import SimulationUnstable

    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to ./MUJOCO_LOG.TXT
    vec = VecEnv(get_task("lift"), 1, seed=0, workers=0)
    vec.start(2)
    zero = np.zeros((1, 4, 7), np.float32)
    vec.step_chunk(zero)
    env = vec._groups[0].envs[0]
    env.sim_env.sim.data._data.qvel[:] = 1e12
    chunk = vec.step_chunk(zero)
    (record,) = chunk.finished
    assert chunk.faulted == [0] and record.fault.startswith(SimulationUnstable.__name__) and "BADQVEL" in record.fault
    assert record.length == 4 and vec.running[0] and vec._groups[0].envs[0] is not env  # rebuilt, next episode on
    vec.close()
