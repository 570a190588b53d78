"""Small helpers shared by the training entry points."""

from __future__ import annotations

import random

import numpy as np
import torch

from ogpo.envs.registry import Task


def seed_everything(seed: int, threads: int = 0) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if threads > 0:
        torch.set_num_threads(threads)


def task_metadata(task: Task) -> dict:
    """What a checkpoint records about its environment so loading can rebuild and check it."""
    return {"name": task.name, "suite": task.suite, "obs_dim": task.obs_dim, "act_dim": task.act_dim,
            "max_episode_steps": task.max_episode_steps, "reward": task.reward,
            "action_low": task.action_low, "action_high": task.action_high, "env_meta": task.env_meta}
