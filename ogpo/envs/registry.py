"""The task registry: every suite registers its tasks here, and the pipeline only ever sees `Task`.

A task's environment is a gymnasium env that follows one convention: `step` returns
`(obs, reward, terminated, truncated, info)` with `info["success"]` a bool, the reward already in the task's
convention (e.g. -1 per step until success) and `terminated` set when the episode ends early (e.g. at
success). The episode limit is enforced by `VecEnv`, so wrappers need not truncate. A task may also report a
graded `info["score"]` (Push-T: the block's coverage of the goal); evaluation logs its per-episode best as
`eval/score`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet


@dataclass(frozen=True)
class FrameSpec:
    """The camera frames an image task observes: each of `cameras` at `size` x `size` RGB, the last `stack` states'
    frames of each (oldest first), as V = len(cameras) * stack uint8 views [V, size, size, 3]."""

    cameras: tuple[str, ...]
    size: int
    stack: int = 1

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self.cameras) * self.stack, self.size, self.size, 3)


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
    make_render_env: Callable[[], "object"] | None = None
    """Builds the same env with offscreen rendering, `render()` returning an RGB frame [H, W, 3] uint8 (videos);
    None: the task cannot render."""
    demo_file: str = "demos.npz"
    """File name local expert demonstrations are written to; its suffix picks the format (`write_demos`)."""
    action_low: float | tuple[float, ...] = -1.0
    action_high: float | tuple[float, ...] = 1.0
    """Action bounds in env units: one value for every dimension, or one per dimension."""
    datasets: tuple[str, ...] = ()
    """Public data sets this task trains on, as paths relative to a data-set root (first = default), e.g.
    `D4RL/kitchen/complete-v2` (Minari) or `lift/ph/low_dim_v15.hdf5` (robomimic); `--demos ROOT` looks there."""
    env_workers: bool = False
    """Step several envs in worker processes (worth it for slow simulators such as robosuite)."""
    with_env_meta: Callable[["Task", dict], "Task"] | None = None
    """`with_env_meta(task, meta)` rebuilds the task from environment metadata a data file stores (robomimic
    `env_args`); use `Task.in_env` rather than calling it."""

    from_dataset: Callable[[DemoSet], DemoSet] | None = None
    """Maps episodes as a data set stores them to this task's observations and rewards (`read_demos` applies it),
    e.g. Push-T keypoints computed from diffusion_policy's `data/state`; None: files hold the task's own."""

    env_meta: dict | None = None
    """The data file's environment metadata this task was rebuilt from (None: the registered defaults)."""

    frames: "FrameSpec | None" = None
    """Image tasks: the camera frames observed with every step, which its envs return from `observation_frames()`;
    None: the state vector is the observation."""
    actor_state: tuple[int, ...] | None = None
    """Image tasks: the state entries the actor sees beside its frames (proprioception); the others (object poses)
    are privileged, read only by a critic with `critic.obs full_state`. None: the actor sees the whole state."""

    def in_env(self, env_meta: dict | None) -> "Task":
        """This task in the environment a data file was recorded in (itself without metadata or a hook)."""
        if not env_meta or self.with_env_meta is None:
            return self
        return replace(self.with_env_meta(self, env_meta), env_meta=env_meta)
    def with_frame_stack(self, stack: int) -> "Task":
        """This image task observing the frames of its last `stack` states (`policy.frame_stack`)."""
        if self.frames is None:
            if stack > 1:
                raise OGPOError(f"policy.frame_stack is {stack}, but task {self.name!r} observes no camera frames; "
                                "frame stacking is for image tasks (e.g. lift-image, pusht-image)")
            return self
        if stack < 1:
            raise OGPOError(f"policy.frame_stack must be at least 1, got {stack}")
        return replace(self, frames=replace(self.frames, stack=stack))

    @property
    def frame_shape(self) -> tuple[int, int, int, int] | None:
        """[V, H, W, 3] of the uint8 frames observed with each state (image tasks), else None."""
        return None if self.frames is None else self.frames.shape

    defaults: dict = field(default_factory=dict)
    """Per-task overrides of the run config, applied on top of the chosen preset."""
    algo_defaults: dict = field(default_factory=dict)
    """{algo: {preset: overrides}}: a method's settings for this task (its launch script's), applied after its switches."""


def both_presets(values: dict) -> dict:
    """The same settings under both presets: a launch script's recipe, as opposed to what CPU cost scales."""
    return {"paper": dict(values), "cpu": dict(values)}


OGPO_PLUS = ("ogpo+", "ogpo+ca")
"""The methods the authors' `scripts/ogpo/<task>.sh` run (`algo=ogpo` with `use_bc_regularization=true`)."""


def with_ogpo_recipe(algo_defaults: dict, values: dict) -> dict:
    """`algo_defaults` plus a task script's OGPO settings (`values`, both presets) for OGPO+ and OGPO+CA."""
    return {**algo_defaults, **{algo: both_presets(values) for algo in OGPO_PLUS}}


RENDER_SIZE = 256
"""Width and height (pixels) of the frames render envs return."""


def render_kwargs() -> dict:
    """What gymnasium's MuJoCo envs (OGBench, gymnasium-robotics) take to render RGB frames offscreen."""
    return {"render_mode": "rgb_array", "width": RENDER_SIZE, "height": RENDER_SIZE}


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
    """A task by name: a registered one (`ogpo tasks` lists them), or a spec that resolves the same way wherever
    it is read again (checkpoints, sweeps' workers), because the resolved task keeps the spec as its name.

    Arguments: `name` a registered name such as "cube-single"; `gym:<id>`, any registered gymnasium env with
    flat Box spaces, an episode limit (`max_episode_steps`, or a `TimeLimit` its entry point adds) and a success
    key in its step info (`gym:package.module:Env-v0` imports the package first, as gymnasium.make does); or
    `package.module:factory`, a function returning a `Task`.

    Returns the `Task`: `obs_dim`, `act_dim`, `max_episode_steps`, `make_env()`, the action bounds, the scripted
    `expert` if any, and the rest of its fields (`ogpo/envs/registry.py`). An unknown name or a spec that does
    not resolve raises OGPOError saying why.

    Example:

        task = ogpo.get_task("toy-pointmaze")
        env = task.make_env()
        obs, _ = env.reset(seed=0)
    """
    _load_suites()
    if name not in _REGISTRY and ":" in name:
        _REGISTRY[name] = _task_from_spec(name)
    if name not in _REGISTRY:
        raise OGPOError(f"unknown task {name!r}; registered tasks: {', '.join(sorted(_REGISTRY))} (see `ogpo tasks`), "
                        f"or a spec: gym:<gymnasium id> or package.module:factory")
    return _REGISTRY[name]


SUCCESS_KEYS = ("success", "is_success")
"""info keys a gymnasium env may report success under (`gym:` tasks)."""


def success_key(env_id: str, info: dict) -> str:
    """The first of SUCCESS_KEYS in a gymnasium env's step `info`; an OGPOError naming the keys it has if none."""
    key = next((k for k in SUCCESS_KEYS if k in info), None)
    if key is None:
        raise OGPOError(f"gymnasium env {env_id!r} reports no success signal: its step info has "
                        f"{', '.join(sorted(info)) or 'no keys'}, none of {', '.join(SUCCESS_KEYS)}; return "
                        f"info['success'] from the env (or a wrapper), or register a Task with package.module:factory")
    return key


def episode_limit(env) -> int | None:
    """A made gymnasium env's episode limit: its spec's `max_episode_steps`, or that of a `TimeLimit` wrapper its
    entry point adds; None if it has neither."""
    import gymnasium

    if env.spec is not None and env.spec.max_episode_steps:
        return int(env.spec.max_episode_steps)
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, gymnasium.wrappers.TimeLimit):
            return int(env._max_episode_steps)
        env = env.env
    return None


class GymTaskEnv:
    """A gymnasium env in the task convention: float32 observations, `info["success"]` a bool read from the
    first of SUCCESS_KEYS the env reports (an error naming them when it reports neither)."""

    def __init__(self, env_id: str, render_mode: str | None = None):
        import gymnasium

        self.env = gymnasium.make(env_id, **({"render_mode": render_mode} if render_mode else {}))
        self.env_id = env_id
        self.observation_space, self.action_space = self.env.observation_space, self.env.action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs, np.float32), {**info, "success": False}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        key = success_key(self.env_id, info)
        return np.asarray(obs, np.float32), float(reward), bool(terminated), bool(truncated), {**info, "success": bool(info[key])}

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def _gym_task(spec: str) -> Task:
    import gymnasium

    env_id = spec.removeprefix("gym:")
    try:
        env = gymnasium.make(env_id)
    except (gymnasium.error.Error, ModuleNotFoundError, ImportError) as err:
        raise OGPOError(f"task {spec!r}: gymnasium cannot make {env_id!r} ({err}); register the env, or name its "
                        f"module as gym:package.module:{env_id.split(':')[-1]}") from err
    try:
        spaces = {"observation": env.observation_space, "action": env.action_space}
        for what, space in spaces.items():
            if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
                raise OGPOError(f"task {spec!r}: the {what} space is {space}, not a flat Box; ogpo's GCPs take flat "
                                f"vectors (wrap it with gymnasium.wrappers.FlattenObservation, or write a Task)")
        low, high = env.action_space.low, env.action_space.high
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise OGPOError(f"task {spec!r}: the action space must be bounded (it is {env.action_space})")
        limit = episode_limit(env)
        if limit is None:
            raise OGPOError(f"task {spec!r}: {env_id!r} has no episode limit (no max_episode_steps, no TimeLimit); "
                            f"register it with gymnasium.register(..., max_episode_steps=N), or write a Task")
        # One step from a reset finds the success key now, not at the first env step of a run.
        env.reset(seed=0)
        success_key(env_id, env.step(((low + high) / 2).astype(env.action_space.dtype))[4])
    finally:
        env.close()
    return Task(name=spec, suite="gymnasium", obs_dim=int(env.observation_space.shape[0]),
                act_dim=int(env.action_space.shape[0]), max_episode_steps=int(limit),
                make_env=functools.partial(GymTaskEnv, env_id),
                make_render_env=functools.partial(GymTaskEnv, env_id, "rgb_array"), reward="the env's own reward",
                demo_source="your demonstrations (--demos FILE in any supported format)",
                action_low=tuple(float(v) for v in low), action_high=tuple(float(v) for v in high))


def _task_from_spec(spec: str) -> Task:
    if spec.startswith("gym:"):
        return _gym_task(spec)
    from ogpo.config import import_object

    factory = import_object(spec, "task", "the module must be importable (on PYTHONPATH) and define a function "
                                        "returning a Task")
    task = factory()
    if not isinstance(task, Task):
        raise OGPOError(f"task {spec!r}: {spec.replace(':', '.')}() returned {type(task).__name__}, not an "
                        f"ogpo.envs.registry.Task")
    return replace(task, name=spec)


def task_from_metadata(meta: dict) -> Task:
    """The task a checkpoint's `task` metadata describes, in the environment it recorded."""
    return get_task(meta["name"]).in_env(meta.get("env_meta")).with_frame_stack(meta.get("frame_stack", 1))


def all_tasks() -> list[Task]:
    _load_suites()
    return [_REGISTRY[k] for k in sorted(_REGISTRY)]


def episode_seed(run_seed: int, env_index: int, episode_index: int) -> int:
    """Deterministic per-episode reset seed, so any episode can be replayed and a resumed run reset identically."""
    return int(np.random.SeedSequence([run_seed, env_index, episode_index]).generate_state(1)[0])
