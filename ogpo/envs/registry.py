"""The task registry: every suite registers its tasks here, and the pipeline only ever sees `Task`.

A task's environment is a gymnasium env that follows one convention: `step` returns
`(obs, reward, terminated, truncated, info)` with `info["success"]` a bool, the reward already in the task's
convention (e.g. -1 per step until success) and `terminated` set when the episode ends early (e.g. at
success). The episode limit is enforced by `VecEnv`, so wrappers need not truncate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet


@dataclass(frozen=True)
class Task:
    name: str
    """Registry name, e.g. `cube-single`."""
    suite: str
    """Which benchmark suite the task comes from."""
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    make_env: Callable[[], "object"]
    """Builds one gymnasium env following the module docstring's convention."""
    reward: str
    """One-line description of the reward convention."""
    demo_source: str
    """Where demonstrations come from (scripted expert, public data set)."""
    expert: Callable[[int, int], DemoSet] | None = None
    """`expert(num_episodes, seed)` rolls a local scripted expert and returns its demonstrations."""
    demo_file: str = "demos.npz"
    """File name local expert demonstrations are written to; its suffix picks the format (`write_demos`)."""
    action_low: float = -1.0
    action_high: float = 1.0
    datasets: tuple[str, ...] = ()
    """Public data sets this task trains on, as paths relative to a data-set root (first = default), e.g.
    `D4RL/kitchen/complete-v2` (Minari) or `lift/ph/low_dim_v15.hdf5` (robomimic); `--demos ROOT` looks there."""
    env_workers: bool = False
    """Step several envs in worker processes (worth it for slow simulators such as robosuite)."""
    with_env_meta: Callable[["Task", dict], "Task"] | None = None
    """`with_env_meta(task, meta)` rebuilds the task from environment metadata a data file stores (robomimic
    `env_args`); use `Task.in_env` rather than calling it."""

    env_meta: dict | None = None
    """The data file's environment metadata this task was rebuilt from (None: the registered defaults)."""

    def in_env(self, env_meta: dict | None) -> "Task":
        """This task in the environment a data file was recorded in (itself without metadata or a hook)."""
        if not env_meta or self.with_env_meta is None:
            return self
        return replace(self.with_env_meta(self, env_meta), env_meta=env_meta)
    defaults: dict = field(default_factory=dict)
    """Per-task overrides of the run config, applied on top of the chosen preset."""


_REGISTRY: dict[str, Task] = {}


def register(task: Task) -> Task:
    if task.name in _REGISTRY:
        raise ValueError(f"task {task.name!r} registered twice")
    _REGISTRY[task.name] = task
    return task


def _load_suites() -> None:
    # Importing a suite module registers its tasks; imported lazily so the registry never imports a simulator
    # that the chosen task does not need.
    from ogpo.envs import adroit, kitchen, ogbench, pusht, robomimic, toy  # noqa: F401


def get_task(name: str) -> Task:
    _load_suites()
    if name not in _REGISTRY:
        raise OGPOError(f"unknown task {name!r}; registered tasks: {', '.join(sorted(_REGISTRY))} (see `ogpo tasks`)")
    return _REGISTRY[name]


def task_from_metadata(meta: dict) -> Task:
    """The task a checkpoint's `task` metadata describes, in the environment it recorded."""
    return get_task(meta["name"]).in_env(meta.get("env_meta"))


def all_tasks() -> list[Task]:
    _load_suites()
    return [_REGISTRY[k] for k in sorted(_REGISTRY)]


def episode_seed(run_seed: int, env_index: int, episode_index: int) -> int:
    """Deterministic per-episode reset seed, so any episode can be replayed and a resumed run reset identically."""
    return int(np.random.SeedSequence([run_seed, env_index, episode_index]).generate_state(1)[0])
