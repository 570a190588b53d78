"""OGBench manipulation tasks in their single-task form (`<env>-singletask-task1-v0`).

Each task wraps OGBench's own single-task env and keeps its semantics: the reward and success flag of a step
describe the state the step was taken *from* (OGBench's `success_timing='pre'`, which its single-task data-set
relabelling also uses), and the episode terminates on that step. Only the reward is rewritten (and observations
cast to float32), to -1 per step until success and 0 on the success step, so every task shares one convention
whatever OGBench's per-object reward counts.

Demonstrations come from OGBench's scripted Markov oracles (`ogbench.manipspace.oracles`). They were written for
OGBench's `data_collection` mode, where the env names the object to move and where to; in single-task mode we
supply that from the task's goal ourselves (a "pilot" per suite), then add Gaussian action noise as OGBench's
noisy data sets do.

Oracle success rates and episode lengths are listed under `DEFAULT_NOISE_STD`.
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol

import gymnasium
import numpy as np

from ogpo.data.demoset import DemoSet
from ogpo.envs.experts import rollout_demos
from ogpo.envs.registry import Task, register, render_kwargs

DEFAULT_NOISE_STD = 0.1
"""Std of the Gaussian noise added to every oracle action before clipping to [-1, 1].

The closed-loop oracles correct for it, so demonstrations are noisy but still succeed: with `expert(50, seed=0)`
every task succeeded in 50/50 episodes, mean (min-max) length cube-single 45.2 (36-57) steps, cube-double 43.4
(35-55), scene 61.3 (48-91), puzzle-3x3 27.4 (22-32), at about 3 ms per step on one CPU core. cube-single still
succeeds 50/50 at std 0.5 (mean length 66), so 0.1 leaves a wide margin.
"""

# Distances OGBench's cube env and CubeMarkovOracle use: a cube counts as at its goal within 4 cm, and the oracle
# releases it once within 2 cm.
_CUBE_SUCCESS_DIST = 0.04
_CUBE_PLACED_DIST = 0.02


class _Pilot(Protocol):
    """Drives an OGBench oracle towards the single task's goal."""

    def reset(self, obs: np.ndarray, info: dict, seed: int) -> None: ...

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray: ...


@contextlib.contextmanager
def _seeded_global_numpy(seed: int) -> Iterator[None]:
    # OGBench's oracles draw from the global NumPy RNG; seed it for the call so episodes replay exactly, and
    # restore it so the caller's random stream is untouched.
    state = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(state)


@contextlib.contextmanager
def _quiet_ogbench() -> Iterator[None]:
    # Warnings OGBench triggers that say nothing about the user's setup: mujoco's viewer (imported by ogbench)
    # complains about GLFW on headless machines although nothing is rendered, and OGBench's envs build their
    # action space from float64 bounds on every reset. The wrapper declares the float32 spaces we return.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
        warnings.filterwarnings("ignore", message=".*precision lowered by casting to float32")
        yield


class _SingleOraclePilot:
    """A pilot that steers one oracle: subclasses build `_oracle`, read the task goal in `_load_goal` and name
    the oracle's current target in `_steer`."""

    def reset(self, obs: np.ndarray, info: dict, seed: int) -> None:
        self._load_goal()
        self._target = None
        with _seeded_global_numpy(seed):
            self._oracle.reset(obs, self._steer(info))

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        return self._oracle.select_action(obs, self._steer(info))


class _CubePilot(_SingleOraclePilot):
    """Moves the cubes one at a time with `CubeMarkovOracle`, lowest goal first so stacks build bottom-up."""

    def __init__(self, env: gymnasium.Env):
        from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle

        self._env = env
        self._oracle = CubeMarkovOracle(env=env, min_norm=0.4)
        self._goals = np.zeros((0, 3))
        self._target: int | None = None

    def _load_goal(self) -> None:
        self._goals = np.asarray(self._env.unwrapped.cur_task_info["goal_xyzs"], dtype=np.float64)

    def _steer(self, info: dict) -> dict:
        """Pick the cube to move (the current one until it is placed and released), then fill in its target."""
        positions = np.stack([info[f"privileged/block_{i}_pos"] for i in range(len(self._goals))])
        dist = np.linalg.norm(positions - self._goals, axis=1)
        released = info["proprio/gripper_contact"][0] < 0.1
        if self._target is None or (dist[self._target] <= _CUBE_PLACED_DIST and released):
            away = [i for i in range(len(self._goals)) if dist[i] > _CUBE_SUCCESS_DIST]
            if away:
                self._target = min(away, key=lambda i: (self._goals[i, 2], i))
            elif self._target is None:
                self._target = 0  # every cube already at its goal: nothing to move, any target will do
        # Single-task success ignores the cube's yaw; OGBench shows every goal cube unrotated, so aim for yaw 0.
        return {
            **info,
            "privileged/target_block": self._target,
            "privileged/target_block_pos": self._goals[self._target].copy(),
            "privileged/target_block_yaw": np.zeros(1),
        }


class _PuzzlePilot(_SingleOraclePilot):
    """Solves the lights-out puzzle and presses its buttons one at a time with `ButtonMarkovOracle`.

    Pressing a button toggles it and its four neighbours, so the presses needed are a linear system over GF(2);
    it is re-solved from the current lights after every press, which also recovers from accidental presses.
    """

    _ABOVE_Z = 0.16  # ButtonMarkovOracle's "arm is clear of the buttons" height

    def __init__(self, env: gymnasium.Env):
        from ogbench.manipspace.oracles.markov.button_markov import ButtonMarkovOracle

        self._env = env
        self._oracle = ButtonMarkovOracle(env=env, min_norm=0.4, gripper_always_closed=True)
        rows, cols = env.unwrapped._num_rows, env.unwrapped._num_cols
        num_buttons = rows * cols
        toggles = np.zeros((num_buttons, num_buttons), dtype=np.int64)  # toggles[b] = lights button b flips
        for b in range(num_buttons):
            r, c = divmod(b, cols)
            for dr, dc in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
                if 0 <= r + dr < rows and 0 <= c + dc < cols:
                    toggles[b, (r + dr) * cols + c + dc] = 1
        # Brute force over every press set, fewest presses first, so the plan is the shortest: 512 sets for 3x3
        # (boards from 4x5 up would want Gaussian elimination over GF(2) instead).
        press_sets = (np.arange(2**num_buttons)[:, None] >> np.arange(num_buttons)) & 1
        self._press_sets = press_sets[np.argsort(press_sets.sum(axis=1), kind="stable")]
        self._flips = (self._press_sets @ toggles) % 2
        self._goal = np.zeros(num_buttons, dtype=np.int64)
        self._target: int | None = None
        self._target_state = 0

    def _load_goal(self) -> None:
        self._goal = np.asarray(self._env.unwrapped.cur_task_info["goal_button_states"], dtype=np.int64)

    def _steer(self, info: dict) -> dict:
        """Pick the button to press (the current one until pressed and the arm is clear), then fill in its target."""
        states = np.asarray(info["button_states"], dtype=np.int64)
        pressed = self._target is not None and states[self._target] == self._target_state
        if self._target is None or (pressed and info["proprio/effector_pos"][2] > self._ABOVE_Z):
            plan = self._press_sets[np.all(self._flips == (states != self._goal), axis=1).argmax()]
            if plan.any():
                self._target = int(plan.argmax())
                self._target_state = (states[self._target] + 1) % 2  # buttons have two states
            elif self._target is None:
                # Already solved: an already-achieved target makes the oracle just hold the arm clear.
                self._target, self._target_state = 0, states[0]
        # The button's top, as OGBench's data-collection mode reports it for its target button.
        top = self._env.unwrapped._data.site_xpos[self._env.unwrapped._button_site_ids[self._target]].copy()
        return {
            **info,
            "privileged/target_button": self._target,
            "privileged/target_button_state": self._target_state,
            "privileged/target_button_top_pos": top,
        }


class _ScenePilot:
    """Works through the scene's unmet goals one at a time, each with its OGBench oracle.

    Order: press a lock button if a drawer/window that must move is locked, then drawer, window, cube, and last
    the buttons' goal states. A subtask is re-chosen when its oracle reports done (OGBench's own switching rule),
    so one that timed out unfinished is simply retried. Goals that need the drawer opened temporarily (putting
    the cube inside it) are beyond this greedy order; the registered task does not need that.
    """

    def __init__(self, env: gymnasium.Env):
        from ogbench.manipspace.oracles.markov.button_markov import ButtonMarkovOracle
        from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
        from ogbench.manipspace.oracles.markov.drawer_markov import DrawerMarkovOracle
        from ogbench.manipspace.oracles.markov.window_markov import WindowMarkovOracle

        self._env = env
        self._oracles = {
            "cube": CubeMarkovOracle(env=env, min_norm=0.4),
            "button": ButtonMarkovOracle(env=env, min_norm=0.4),
            "drawer": DrawerMarkovOracle(env=env, min_norm=0.4),
            "window": WindowMarkovOracle(env=env, min_norm=0.4),
        }
        self._goal: dict = {}
        self._subtask = "cube"
        self._button, self._button_state = 0, 0
        self._seed, self._switches = 0, 0

    def reset(self, obs: np.ndarray, info: dict, seed: int) -> None:
        self._goal = self._env.unwrapped.cur_task_info["goal"]
        self._seed, self._switches = seed, 0
        self._choose(obs, info)

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        if self._oracles[self._subtask].done:
            self._choose(obs, info)
        return self._oracles[self._subtask].select_action(obs, self._steer(info))

    def _choose(self, obs: np.ndarray, info: dict) -> None:
        buttons = np.asarray(info["button_states"])
        drawer_ok = abs(info["privileged/drawer_pos"][0] - self._goal["drawer_pos"]) <= 0.04
        window_ok = abs(info["privileged/window_pos"][0] - self._goal["window_pos"]) <= 0.04
        cube_ok = np.linalg.norm(info["privileged/block_0_pos"] - self._goal["block_xyzs"][0]) <= _CUBE_SUCCESS_DIST
        wrong_buttons = np.flatnonzero(buttons != self._goal["button_states"])
        # Button 0 unlocks the drawer and button 1 the window when in state 1.
        if not drawer_ok and buttons[0] == 0:
            self._subtask, self._button, self._button_state = "button", 0, 1
        elif not window_ok and buttons[1] == 0:
            self._subtask, self._button, self._button_state = "button", 1, 1
        elif not drawer_ok:
            self._subtask = "drawer"
        elif not window_ok:
            self._subtask = "window"
        elif not cube_ok:
            self._subtask = "cube"
        elif len(wrong_buttons):
            self._subtask, self._button = "button", int(wrong_buttons[0])
            self._button_state = int(self._goal["button_states"][self._button])
        # With every goal met the current subtask is kept; restarting its oracle only makes the arm back off.
        self._switches += 1
        with _seeded_global_numpy(self._seed + self._switches):
            self._oracles[self._subtask].reset(obs, self._steer(info))

    def _steer(self, info: dict) -> dict:
        # The target fields OGBench's data-collection mode would report; in task mode the target sites already
        # mark the goal drawer and window positions.
        env = self._env.unwrapped
        return {
            **info,
            "privileged/target_block": 0,
            "privileged/target_block_pos": np.asarray(self._goal["block_xyzs"][0], dtype=np.float64),
            "privileged/target_block_yaw": np.zeros(1),
            "privileged/target_button": self._button,
            "privileged/target_button_state": self._button_state,
            "privileged/target_button_top_pos": env._data.site_xpos[env._button_site_ids[self._button]].copy(),
            "privileged/target_drawer_handle_pos": env._data.site_xpos[env._drawer_target_site_id].copy(),
            "privileged/target_window_handle_pos": env._data.site_xpos[env._window_target_site_id].copy(),
        }


@dataclass(frozen=True)
class _Spec:
    env_id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    pilot: Callable[[gymnasium.Env], _Pilot]
    """Builds the pilot that steers this suite's oracles."""
    goal: str
    """What success means, for the task's one-line reward description."""


# One line per task: env id, observation size, action size, episode limit (OGBench's), pilot, what success means.
# Sizes and limits were checked by building each env; every task's oracle was verified (see DEFAULT_NOISE_STD).
_TASKS: dict[str, _Spec] = {
    "cube-single": _Spec("cube-single-singletask-task1-v0", 28, 5, 200, _CubePilot, "the cube is at its goal (4 cm)"),
    "cube-double": _Spec("cube-double-singletask-task1-v0", 37, 5, 500, _CubePilot, "both cubes are at their goals"),
    "scene": _Spec("scene-singletask-task1-v0", 40, 5, 750, _ScenePilot, "drawer and window are open, rest as is"),
    "puzzle-3x3": _Spec("puzzle-3x3-singletask-task1-v0", 55, 5, 500, _PuzzlePilot, "the lights show the goal pattern"),
}


class _SingleTaskConvention(gymnasium.Wrapper):
    """Float32 observations, a bool `info["success"]` and the -1/0 reward; OGBench's termination is kept."""

    def __init__(self, env: gymnasium.Env, spec: _Spec):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        with _quiet_ogbench():
            obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs, dtype=np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        success = bool(info["success"])
        info["success"] = success
        return np.asarray(obs, dtype=np.float32), 0.0 if success else -1.0, bool(terminated), bool(truncated), info


def _make_env(spec: _Spec, render: bool = False) -> gymnasium.Env:
    with _quiet_ogbench():
        import ogbench  # noqa: F401  (registers the OGBench env ids with gymnasium)

        # The passive checker only re-reports OGBench's float64 observation space, which the wrapper replaces.
        env = gymnasium.make(spec.env_id, disable_env_checker=True, **(render_kwargs() if render else {}))
    return _SingleTaskConvention(env, spec)


def oracle_demos(name: str, num_episodes: int, seed: int, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """Roll OGBench's oracle on task `name` for `num_episodes` episodes with Gaussian action noise.

    Recording conventions (seeds, noise, what each step records): `ogpo.envs.experts.rollout_demos`; an episode
    stops at success or the task's step limit.
    """
    spec = _TASKS[name]
    env = _make_env(spec)
    pilot = spec.pilot(env)
    return rollout_demos(
        env, pilot.reset, pilot.act, num_episodes, seed, noise_std, spec.max_episode_steps, (-1.0, 1.0),
        f"{name} OGBench oracle demonstrations ({num_episodes} episodes, seed {seed}, noise std {noise_std})",
    )

for _name, _spec in _TASKS.items():
    register(Task(
        name=_name,
        suite="ogbench",
        obs_dim=_spec.obs_dim,
        act_dim=_spec.act_dim,
        max_episode_steps=_spec.max_episode_steps,
        make_env=functools.partial(_make_env, _spec),
        make_render_env=functools.partial(_make_env, _spec, render=True),
        reward=f"-1 per step until {_spec.goal}, 0 on the success step, which ends the episode",
        demo_source=(
            f"OGBench oracle (ogbench.manipspace.oracles), steered to the task goal, action noise std "
            f"{DEFAULT_NOISE_STD}"
        ),
        expert=functools.partial(oracle_demos, _name),
    ))
