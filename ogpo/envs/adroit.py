"""The Adroit hand tasks of D4RL (`door`, `hammer`, `pen`, `relocate`) on gymnasium-robotics' `AdroitHand*-v1`.

The 24-DoF Shadow hand (plus arm DoFs for door, hammer and relocate) with the env's own dense reward, its own
per-step success flag (`info["success"]`: door open past 1.35 rad, nail within 1 cm of the board, pen within
7.5 cm of and aligned (cos > 0.95) with the target, ball within 10 cm of the target) and its own termination,
which is none: every episode runs to the task's step limit, as in D4RL and DAPG, whose dense rewards keep
paying while the goal is held. Limits are D4RL's: 200 steps, pen 100 (gymnasium-robotics registers pen with 200,
but D4RL's `pen-*-v0/v1` and the Minari pen data sets use 100-step episodes).

One correction: gymnasium-robotics 1.2.1-1.4.2 flipped the sign of the hand-to-object term of the dense reward
of door, hammer and relocate (`+0.1 * |palm - object|`, rewarding the hand for staying away; Gymnasium-Robotics
PR #220, fixed as `AdroitHand*-v2` in gymnasium-robotics >= 1.4.3, and the reason it prints a notice on import).
The wrapper restores D4RL/DAPG's `-0.1 * |palm - object|` by subtracting `0.2 * |palm - object|` from the env's
reward, so the reward is D4RL's and v2's. Pen's reward never had the bug and is passed through unchanged.

Demonstrations: the Minari data sets `D4RL/<task>/{human,cloned,expert}-v2` (observations stored flat, as the
env returns them). No scripted expert exists for these tasks.

Measured here (2 shared cores, one process, uniform random actions, env steps/s through the wrapper): door
~4100, hammer ~2700, pen ~3800, relocate ~3800.
"""

from __future__ import annotations

import contextlib
import functools
import io
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from ogpo.envs.registry import Task, register, render_kwargs, with_ogpo_recipe


def import_gymnasium_robotics() -> None:
    """Import gymnasium-robotics (registering its env ids) without its import-time notice on stderr.

    gymnasium-robotics 1.4.2 prints Farama's notice about the Adroit dense-reward sign change on every import; the
    Adroit wrapper here corrects that reward, and the Kitchen env is unaffected, so the notice says nothing useful.
    """
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics  # noqa: F401


@dataclass(frozen=True)
class _Spec:
    env_id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    goal: str
    """What the env's success flag means, for the task's reward description."""
    palm_to: str | None
    """Body/site the hand-to-object term measures the palm against (`site:`/`body:` name), None if unaffected."""


_TASKS: dict[str, _Spec] = {
    "door": _Spec("AdroitHandDoor-v1", 39, 28, 200, "the door is open past 1.35 rad", "site:S_handle"),
    "hammer": _Spec("AdroitHandHammer-v1", 46, 26, 200, "the nail is within 1 cm of the board", "body:Object"),
    "pen": _Spec("AdroitHandPen-v1", 45, 24, 100, "the pen is at and aligned with the target", None),
    "relocate": _Spec("AdroitHandRelocate-v1", 39, 30, 200, "the ball is within 10 cm of the target", "body:Object"),
}


class _AdroitConvention(gymnasium.Wrapper):
    """Float32 observations, a bool `info["success"]`, D4RL's dense reward; the env's (absent) termination kept."""

    def __init__(self, env: gymnasium.Env, spec: _Spec):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32)
        self._palm_site = self._object = None
        if spec.palm_to is not None:
            import mujoco

            model = env.unwrapped.model
            self._palm_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "S_grasp")
            kind, name = spec.palm_to.split(":")
            obj_type = mujoco.mjtObj.mjOBJ_SITE if kind == "site" else mujoco.mjtObj.mjOBJ_BODY
            self._object = (kind, mujoco.mj_name2id(model, obj_type, name))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs, dtype=np.float32), info

    def palm_distance(self) -> float:
        """|palm - object| as the env's dense reward measures it (0 for pen, whose reward has no such term)."""
        if self._object is None:
            return 0.0
        data = self.env.unwrapped.data
        kind, index = self._object
        target = data.site_xpos[index] if kind == "site" else data.xpos[index]
        return float(np.linalg.norm(data.site_xpos[self._palm_site] - target))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        reward = float(reward) - 0.2 * self.palm_distance()  # env's +0.1*d becomes D4RL's -0.1*d
        info["success"] = bool(info["success"])
        return np.asarray(obs, dtype=np.float32), reward, bool(terminated), bool(truncated), info


def _make_env(spec: _Spec, render: bool = False) -> gymnasium.Env:
    import_gymnasium_robotics()
    # The passive checker only re-reports the float64 observation space, which the wrapper replaces.
    env = gymnasium.make(spec.env_id, max_episode_steps=spec.max_episode_steps, disable_env_checker=True,
                         **(render_kwargs() if render else {}))
    return _AdroitConvention(env, spec)


# scripts/ogpo/adroit.sh: 3 flow steps, discount 0.95, actor EMA 0.05 for every method, no critic updates on the
# success buffer for OGPO; with the paper preset its 50k BC steps and 500k online steps. The script also sets
# `utd_q=4` and `adv_strategy=conservative` but does not pass them to its main.py, so its runs used one critic update
# per env step and vanilla advantages, as here (README "Per-task recipes").
_RECIPE = {"policy.denoising_steps": 3, "critic.discount": 0.95, "actor.tau": 0.05}
_DEFAULTS = {"paper": {**_RECIPE, "pretrain.max_steps": 50_000, "train.env_steps": 500_000}, "cpu": dict(_RECIPE)}

for _name, _spec in _TASKS.items():
    register(Task(
        name=_name,
        suite="adroit",
        obs_dim=_spec.obs_dim,
        act_dim=_spec.act_dim,
        max_episode_steps=_spec.max_episode_steps,
        make_env=functools.partial(_make_env, _spec),
        make_render_env=functools.partial(_make_env, _spec, render=True),
        reward=(
            f"D4RL's dense {_name} reward (gymnasium-robotics AdroitHand*-v1"
            f"{' with the v2 sign fix of the hand-to-object term' if _spec.palm_to else ''}); success = "
            f"{_spec.goal} (per step), no early termination: every episode runs {_spec.max_episode_steps} steps"
        ),
        demo_source=f"Minari D4RL/{_name}/{{human,cloned,expert}}-v2 (D4RL's Adroit demonstrations)",
        datasets=tuple(f"D4RL/{_name}/{regime}-v2" for regime in ("human", "cloned", "expert")),
        defaults=_DEFAULTS,
        algo_defaults=with_ogpo_recipe({}, {"actor.critic_on_success": False}),
    ))
