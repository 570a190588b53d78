"""VecEnv with envs in this process and in worker processes: same results, exact step counts, clear failures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.envs.registry import get_task
from ogpo.envs.vector import VecEnv, default_env_workers


def _failing_env():
    raise RuntimeError("simulator licence missing")


def _roll(vec: VecEnv, chunks: int, horizon: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    out = []
    vec.start(3)
    for _ in range(chunks):
        actions = rng.uniform(-1, 1, (vec.num_envs, horizon, vec.task.act_dim)).astype(np.float32)
        out.append(vec.step_chunk(actions))
    return out


def test_worker_processes_give_the_same_steps_as_one_process() -> None:
    task = get_task("toy-pointmaze")
    local = VecEnv(task, 5, seed=3, workers=0)
    workers = VecEnv(task, 5, seed=3, workers=2)
    assert workers.num_workers == 2
    try:
        for a, b in zip(_roll(local, 40, 8, 0), _roll(workers, 40, 8, 0)):
            for field in ("obs", "actions", "rewards", "terminated", "truncated", "next_obs", "stepped", "success"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
            assert a.finished == b.finished
        np.testing.assert_array_equal(local.episodes_started, workers.episodes_started)
    finally:
        local.close()
        workers.close()


def test_chunks_stop_at_the_episode_limit_and_count_every_step() -> None:
    task = get_task("toy-pointmaze")  # 100-step episodes: chunks of 8 overrun the limit on the 13th chunk
    vec = VecEnv(task, 3, seed=0, workers=0)
    steps = _roll(vec, 60, 8, 1)
    finished = [r for s in steps for r in s.finished]
    total = sum(s.num_steps for s in steps)
    running_lengths = vec._elapsed[vec.running].sum()
    assert total == sum(r.length for r in finished) + running_lengths
    assert all(r.length <= task.max_episode_steps for r in finished)
    assert sum(s.truncated.sum() + s.terminated.sum() for s in steps) == len(finished)
    assert (vec.episodes_started <= 3).all()


def test_auto_workers_only_for_tasks_that_gain() -> None:
    assert default_env_workers(get_task("toy-pointmaze"), 8) == 0
    assert default_env_workers(get_task("lift"), 1) == 0
    assert 1 <= default_env_workers(get_task("lift"), 8) <= 8


def test_a_worker_that_cannot_build_its_env_reports_why() -> None:
    task = replace(get_task("toy-pointmaze"), make_env=_failing_env)
    with pytest.raises(OGPOError, match="simulator licence missing"):
        VecEnv(task, 2, seed=0, workers=1)
