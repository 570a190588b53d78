"""Robomimic's tasks on robosuite 1.5 with low-dim observations: `lift`, `can`, `square`, `tool_hang`, `transport`.

The environment is the one robomimic's data sets were recorded in: the Panda arm(s) under an OSC_POSE delta
controller at 20 Hz, with the observation robomimic builds for low-dim policies, i.e. the concatenation (in this
order) of `robot0_eef_pos` (3), `robot0_eef_quat` (4), `robot0_gripper_qpos` (2), for `transport` the same three
for `robot1`, and `object` (robosuite's `object-state`). The reward is -1 per step until the task's success check
holds and 0 on that step, which ends the episode; the task defaults add the authors' +5 on it
(`train.success_bonus`). Episode limits are the authors' (300/300/400/1000/800; robomimic's tool_hang: 700).

A robomimic hdf5 file stores the environment it was recorded in as `env_args` (JSON: `env_name`, `type`,
`env_kwargs`). `Task.with_env_meta(env_args)` rebuilds the task from it, converting robosuite-1.4 controller
configs with robosuite's own `refactor_composite_controller_config`, so fine-tuning runs in the exact recorded
environment. Without a file the task uses `default_env_args`, robomimic's recording settings.

Robosuite runs at 120-170 steps/s per core for the single-arm tasks here (50 for `transport`), slow enough that
several envs are stepped in worker processes (`Task.env_workers`).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
from dataclasses import dataclass, replace
from typing import Any, Iterator

import gymnasium
import numpy as np

from ogpo import OGPOError
from ogpo.envs import robosuite_control
from ogpo.envs.frames import image_env
from ogpo.envs.registry import RENDER_SIZE, FrameSpec, Task, both_presets, get_task, register, with_ogpo_recipe

# The controller of robomimic's data sets, in robosuite 1.4's per-arm format (as their `env_args` store it).
ROBOMIMIC_OSC_POSE = {
    "type": "OSC_POSE", "input_max": 1, "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150, "damping": 1, "impedance_mode": "fixed", "kp_limits": [0, 300], "damping_limits": [0, 10],
    "position_limits": None, "orientation_limits": None, "uncouple_pos_ori": True, "control_delta": True,
    "interpolation": None, "ramp_ratio": 0.2,
}

ROBOT_KEYS = (("eef_pos", 3), ("eef_quat", 4), ("gripper_qpos", 2))
"""Per-robot low-dim keys robomimic puts first in every observation, in this order (`robot<i>_<key>`)."""


@dataclass(frozen=True)
class _Spec:
    env_name: str
    """robosuite environment class name (robomimic's `env_name`)."""
    num_robots: int
    object_dim: int
    max_episode_steps: int
    goal: str
    """What success means, for the task's reward description."""
    dataset: str
    """The robomimic low-dim file the authors train on, relative to a robomimic `datasets/` root."""
    extra_kwargs: tuple[tuple[str, Any], ...] = ()
    video_camera: str = "agentview"
    """The camera videos are rendered from (the authors' image tasks: agentview; tool_hang sideview)."""


_TASKS: dict[str, _Spec] = {
    "lift": _Spec("Lift", 1, 10, 300, "the cube is lifted", "lift/ph/low_dim_v15.hdf5"),
    "can": _Spec("PickPlaceCan", 1, 14, 300, "the can is in its bin", "can/ph/low_dim_v15.hdf5"),
    # The authors fine-tune square from the multi-human (MH) set and give tool_hang 1000 steps (robomimic: 700).
    "square": _Spec("NutAssemblySquare", 1, 14, 400, "the square nut is on its peg", "square/mh/low_dim_v15.hdf5"),
    "tool_hang": _Spec("ToolHang", 1, 44, 1000, "the tool hangs on the frame", "tool_hang/ph/low_dim_v15.hdf5",
                       video_camera="sideview"),
    "transport": _Spec("TwoArmTransport", 2, 41, 800, "the hammer is in the target bin",
                       "transport/ph/low_dim_v15.hdf5", (("env_configuration", "single-arm-opposed"),)),
}


def obs_keys(num_robots: int) -> list[tuple[str, int]]:
    """robomimic's low-dim observation keys and sizes, in concatenation order (`object` last, size from the env)."""
    return [(f"robot{r}_{key}", dim) for r in range(num_robots) for key, dim in ROBOT_KEYS]


def default_env_args(name: str) -> dict:
    """The `env_args` robomimic records for task `name` (robosuite type 1, low-dim, no rendering)."""
    spec = _TASKS[name]
    return {
        "env_name": spec.env_name,
        "type": 1,
        "env_kwargs": {
            "robots": ["Panda"] * spec.num_robots, "controller_configs": copy.deepcopy(ROBOMIMIC_OSC_POSE),
            "control_freq": 20, "reward_shaping": False, "use_object_obs": True, "use_camera_obs": False,
            "has_renderer": False, "has_offscreen_renderer": False, "ignore_done": True, **dict(spec.extra_kwargs),
        },
    }


@contextlib.contextmanager
def _quiet_robosuite() -> Iterator[None]:
    # robosuite logs macro-file, robosuite_models and mink warnings on import and an INFO line per controller
    # load; none of them concerns low-dim Panda tasks. A filter, because importing robosuite resets the level.
    logger = logging.getLogger("robosuite_logs")
    only_errors = logging.Filter()
    only_errors.filter = lambda record: record.levelno >= logging.ERROR
    logger.addFilter(only_errors)
    try:
        yield
    finally:
        logger.removeFilter(only_errors)


def make_robosuite_env(env_args: dict, render: bool = False):
    """The raw robosuite env for robomimic `env_args`, controller converted to robosuite 1.5, rendering off (or
    offscreen only, for videos)."""
    with _quiet_robosuite():
        try:
            import robosuite
        except ModuleNotFoundError as err:
            raise OGPOError("the robomimic tasks need robosuite: `pip install --no-deps robosuite==1.5.2` (its "
                            "other dependencies come with ogpo; see the README's install section)") from err
        from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

        kwargs = copy.deepcopy(env_args["env_kwargs"])
        robots = kwargs.pop("robots")
        robots = [robots] if isinstance(robots, str) else list(robots)
        controller = kwargs.pop("controller_configs")
        kwargs["controller_configs"] = refactor_composite_controller_config(controller, robots[0], ["right"])
        # Camera observations are never used by low-dim policies (videos render on demand); `ignore_done` because the
        # episode limit is the task's, enforced by VecEnv. `hard_reset=False` keeps the compiled model between
        # episodes: a fresh model costs ~0.25 s per reset here, more than a whole successful Lift episode. The
        # model is then built once, so what robosuite randomises at build time (Lift's cube size, 2.0-2.2 cm) is
        # drawn from a fixed build seed: every env instance is the same and any episode replays exactly.
        kwargs.update(has_renderer=False, has_offscreen_renderer=render, use_camera_obs=False, use_object_obs=True,
                      ignore_done=True, hard_reset=False, seed=0)
        for unused in ("camera_depths", "camera_heights", "camera_widths", "camera_names", "render_camera"):
            kwargs.pop(unused, None)
        env = robosuite.make(env_args["env_name"], robots=robots, **kwargs)
    robosuite_control.install(env)
    return env


class SimulationUnstable(RuntimeError):
    """MuJoCo found a non-finite or huge position, velocity or acceleration and reset the simulation to its initial
    state. It only warns and robosuite goes on, so without this the episode would continue from the reset state;
    raising makes it a simulator fault that ends the episode (`ogpo/envs/vector.py`), as dm_control's PhysicsError."""


_INSTABILITY_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")


class RobomimicEnv(gymnasium.Env):
    """A robosuite env in the task convention: flat float32 low-dim observation, -1/0 reward, end at success."""

    def __init__(self, env_args: dict, spec: _Spec, render: bool = False):
        self.env_args, self.spec_ = env_args, spec
        self.sim_env = make_robosuite_env(env_args, render)
        self.keys = [key for key, _ in obs_keys(spec.num_robots)] + ["object-state"]
        obs_dim = sum(dim for _, dim in obs_keys(spec.num_robots)) + spec.object_dim
        low, high = self.sim_env.action_spec
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    def _flatten(self, obs: dict) -> np.ndarray:
        return np.concatenate([obs[key] for key in self.keys]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            # robosuite's placement samplers and robot init noise share the env's Generator object, so
            # reseeding it in place reseeds all of them.
            self.sim_env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        obs = self.sim_env.reset()
        return self._flatten(obs), {"success": False}

    def _instabilities(self) -> list[int]:
        import mujoco

        warnings_ = self.sim_env.sim.data._data.warning
        return [int(warnings_[getattr(mujoco.mjtWarning, name)].number) for name in _INSTABILITY_WARNINGS]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        before = self._instabilities()
        obs, _, _, _ = self.sim_env.step(np.asarray(action, dtype=np.float64))
        after = self._instabilities()
        if after != before:
            raised = [name for name, b, a in zip(_INSTABILITY_WARNINGS, before, after) if a > b]
            raise SimulationUnstable(f"MuJoCo reset the unstable simulation ({', '.join(raised)})")
        success = bool(self.sim_env._check_success())
        return self._flatten(obs), 0.0 if success else -1.0, success, False, {"success": success}

    def render(self) -> np.ndarray:
        """The video camera's RGB frame [H, W, 3] uint8 (MuJoCo renders bottom-up)."""
        frame = self.sim_env.sim.render(RENDER_SIZE, RENDER_SIZE, camera_name=self.spec_.video_camera)
        return np.ascontiguousarray(frame[::-1])

    # ---- camera frames of image demonstrations (robosuite_experts.expert_image_demos) ----------------------------
    def camera_image(self, camera: str, size: int) -> np.ndarray:
        """[size, size, 3] uint8 RGB frame of robosuite camera `camera` in the current state, as robosuite's
        `<camera>_image` observation renders it, flipped upright as robomimic's image data sets store it (MuJoCo
        renders bottom-up; robomimic reverses the rows). Needs the render env (`render=True`)."""
        cameras = self.sim_env.sim.model.camera_names
        if camera not in cameras:
            raise OGPOError(f"robosuite {self.spec_.env_name} has no camera {camera!r}; its cameras are "
                            f"{', '.join(cameras)}")
        frame = self.sim_env.sim.render(size, size, camera_name=camera)
        return np.ascontiguousarray(frame[::-1])

    def sim_state(self) -> np.ndarray:
        """MuJoCo's flattened state, what robomimic files store as `states`."""
        return np.asarray(self.sim_env.sim.get_state().flatten(), dtype=np.float64)

    def close(self) -> None:
        self.sim_env.close()


def _task_from_env_meta(task: Task, env_args: dict) -> Task:
    spec = _TASKS[task.name]
    if env_args.get("env_name") != spec.env_name or env_args.get("type", 1) != 1:
        raise OGPOError(
            f"the demonstration file was recorded in {env_args.get('env_name')!r} (env type {env_args.get('type')}), "
            f"but task {task.name!r} is robosuite {spec.env_name!r}; pass `--train.task` for that file's task"
        )
    return replace(task, make_env=functools.partial(RobomimicEnv, env_args, spec),
                   make_render_env=functools.partial(RobomimicEnv, env_args, spec, render=True))


# The baselines' launch scripts (OGPO_public scripts/<method>/{square,toolhang,transport}.sh) where they differ from
# the method's defaults; lift and can have no scripts and take square's. CPU runs keep EXPO at one full update per
# env step (the method registry's `by_preset`, ogpo/algos/registry.py) and the cpu preset's network sizes.
_SQUARE_LIKE = {"qc": both_presets({"qc.best_of_n": 8, "qc.clone": "success"}), "expo": {"paper": {"train.utd": 20.0}},
                "dsrl": both_presets({"dsrl.noise_action_scale": 1.0, "critic.tau": 0.05, "train.utd": 1.0})}
# OGPO's own scripts (scripts/ogpo/{square,toolhang,transport}.sh): conservative advantages on all three, critic
# updates on the success buffer except on tool_hang. Lift and can have no script: they run OGPO+ as the paper defines
# it (vanilla advantages, success-buffer critic updates), the recipe of docs/results/robomimic.
_ALGO_DEFAULTS = {
    "lift": _SQUARE_LIKE, "can": _SQUARE_LIKE,
    "square": with_ogpo_recipe(_SQUARE_LIKE, {"actor.advantage": "conservative", "actor.critic_on_success": True}),
    "tool_hang": with_ogpo_recipe(
        {"qc": {"paper": {"critic.tau": 0.05, "critic.num_layers": 5}, "cpu": {"critic.tau": 0.05}},
         "expo": {"paper": {"train.warmup_env_steps": 40_000}},
         "dsrl": {"paper": {"critic.tau": 0.05, "train.utd": 0.5, "train.warmup_env_steps": 40_000},
                  "cpu": {"critic.tau": 0.05}}},
        {"actor.advantage": "conservative", "actor.critic_on_success": False}),
    "transport": with_ogpo_recipe({"dsrl": {"paper": {"train.utd": 2.5}}},
                                  {"actor.advantage": "conservative", "actor.critic_on_success": True}),
}

# Every method's settings on a task whose scripts share them: the chunk and discount of tool_hang's and transport's
# 800-1000-step episodes, and (paper preset) their deeper 5x512 networks, BC length and 40k-step warm-up.
_SUCCESS_BONUS = {"train.success_bonus": 5.0}  # the authors' robomimic wrapper: `reward - 1`, then `+ 5.0` on success
_LONG_HORIZON = {"policy.horizon": 8, "critic.discount": 0.999}
_DEEP = {"policy.num_layers": 5, "critic.num_layers": 5, "train.warmup_env_steps": 40_000}
# Failed episodes run to the 300-800 step limit, so each clip-BC check costs up to 25 x 800 env steps. Lift's BC
# success jumps by 0.4 within 100 steps, hence its frequent checks; the other tasks need thousands of BC steps
# (can: about 5k), where a check every 100 steps cost more simulation than the whole fine-tuning budget. An
# overshoot past the ceiling still rolls back and halves the interval (train/pretrain.py). A 25-episode check is
# +-0.2, and the start is the check that happened to read low among many near the jump (lift: a check of 0.40 read
# 0.62 on 50 fresh episodes), so the start is confirmed on 50 fresh episodes before it is handed over.
_CPU_BC_CHECKS = {"pretrain.eval_every": 500, "pretrain.eval_episodes": 25, "pretrain.confirm_episodes": 50}
# Square's BC from scripted demonstrations plateaus near 0.25 at 100 demos and lr 1e-4 however long it trains
# (60k steps); 300 demos at lr 3e-4 climb steadily to 0.40 by 30k and 0.48 by 60k (docs/results/robomimic/README.md),
# so the cpu preset's 20k steps never clipped. The climb is gradual, so a check every 2500 steps lands in the band.
_SQUARE_CPU_BC = {"pretrain.num_demos": 300, "pretrain.lr": 3e-4, "pretrain.max_steps": 80_000,
                  "pretrain.eval_every": 2500}
_TASK_DEFAULTS = {
    "lift": {"cpu": {"pretrain.eval_every": 100}}, "can": {}, "square": {"cpu": _SQUARE_CPU_BC},
    "tool_hang": {"paper": {**_LONG_HORIZON, **_DEEP}, "cpu": _LONG_HORIZON},
    "transport": {"paper": {**_LONG_HORIZON, **_DEEP, "pretrain.max_steps": 1_000_000, "train.env_steps": 3_000_000},
                  "cpu": _LONG_HORIZON},
}


def _scripted_demos(name: str, num_episodes: int, seed: int):
    from ogpo.envs.robosuite_experts import expert_demos

    return expert_demos(name, num_episodes, seed)


for _name, _spec in _TASKS.items():
    _obs_dim = sum(dim for _, dim in obs_keys(_spec.num_robots)) + _spec.object_dim
    register(Task(
        name=_name,
        suite="robomimic",
        obs_dim=_obs_dim,
        act_dim=7 * _spec.num_robots,
        max_episode_steps=_spec.max_episode_steps,
        make_env=functools.partial(RobomimicEnv, default_env_args(_name), _spec),
        make_render_env=functools.partial(RobomimicEnv, default_env_args(_name), _spec, render=True),
        reward=f"-1 per step until {_spec.goal}, 0 on the success step (+ train.success_bonus, 5 by default), which ends "
               "the episode",
        demo_source=(
            f"robomimic hdf5 (`{_spec.dataset}`, {'multi-human' if '/mh/' in _spec.dataset else 'proficient-human'})"
            + (", or the local scripted expert" if _name in ("lift", "can", "square") else "")
        ),
        expert=functools.partial(_scripted_demos, _name) if _name in ("lift", "can", "square") else None,
        datasets=tuple(path.replace("_v15", version) for path in dict.fromkeys((_spec.dataset, _spec.dataset.replace("/mh/", "/ph/")))
                       for version in ("_v15", "_v141", "")),
        env_workers=True,
        with_env_meta=_task_from_env_meta,
        demo_file="demos.hdf5",
        algo_defaults=_ALGO_DEFAULTS[_name],
        defaults={"paper": {**_SUCCESS_BONUS, **_TASK_DEFAULTS[_name].get("paper", {})},
                  "cpu": {**_CPU_BC_CHECKS, **_SUCCESS_BONUS, **_TASK_DEFAULTS[_name].get("cpu", {})}},
    ))


# --- Image tasks (the authors' RobomimicImageWrapper): camera frames + proprioception for the actor -------------
# Cameras and sizes of the authors' image scripts: agentview 96x96; tool_hang sideview 240x240; transport both
# shoulder cameras. The state vector stays the full low-dim observation, which only a critic.obs full_state critic
# reads; the actor sees the frames and the robots' proprioception (eef position, quaternion, gripper).
_IMAGE_FRAMES = {"lift": FrameSpec(("agentview",), 96), "can": FrameSpec(("agentview",), 96),
                 "square": FrameSpec(("agentview",), 96), "tool_hang": FrameSpec(("sideview",), 240),
                 "transport": FrameSpec(("shouldercamera0", "shouldercamera1"), 96)}


def _camera_frames(frames: FrameSpec, env: RobomimicEnv) -> np.ndarray:
    return np.stack([env.camera_image(camera, frames.size) for camera in frames.cameras])


def _make_image_env(env_args: dict, spec: _Spec, frames: FrameSpec) -> gymnasium.Env:
    return image_env(RobomimicEnv(env_args, spec, render=True), functools.partial(_camera_frames, frames))


def _image_task_from_env_meta(task: Task, env_args: dict) -> Task:
    base = _task_from_env_meta(get_task(task.name.removesuffix("-image")), env_args)
    spec = _TASKS[base.name]
    make_env = functools.partial(_make_image_env, env_args, spec, task.frames)
    return replace(task, make_env=make_env, make_render_env=make_env)


def _scripted_image_demos(name: str, frames: FrameSpec, num_episodes: int, seed: int):
    from ogpo.envs.robosuite_experts import expert_image_demos

    return expert_image_demos(name, num_episodes, seed, cameras=frames.cameras, size=frames.size)


for _name, _frames in _IMAGE_FRAMES.items():
    _state_task, _spec = get_task(_name), _TASKS[_name]
    register(replace(
        _state_task,
        name=f"{_name}-image",
        make_env=functools.partial(_make_image_env, default_env_args(_name), _spec, _frames),
        make_render_env=functools.partial(_make_image_env, default_env_args(_name), _spec, _frames),  # videos too
        frames=_frames,
        actor_state=tuple(range(sum(dim for _, dim in obs_keys(_spec.num_robots)))),
        expert=functools.partial(_scripted_image_demos, _name, _frames) if _state_task.expert is not None else None,
        with_env_meta=_image_task_from_env_meta,
        datasets=tuple(_spec.dataset.replace("low_dim", "image").replace("_v15", version)
                       for version in ("_v15", "_v141", "")),
        demo_source=f"robomimic image hdf5 (`{_spec.dataset.replace('low_dim', 'image')}`, obs/<camera>_image)"
                    + (", or the local scripted expert with rendered frames" if _state_task.expert is not None else ""),
    ))
