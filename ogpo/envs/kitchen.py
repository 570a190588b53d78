"""Franka Kitchen (D4RL's `kitchen-{complete,mixed,partial}`) on gymnasium-robotics' `FrankaKitchen-v1`.

A 9-DoF Franka arm (joint-velocity actions in [-1, 1]) must complete four subtasks in any order. The task set
differs by data regime, as in D4RL and in the Minari data sets recorded from it: `complete` and `partial` ask for
microwave, kettle, light switch and slide cabinet (D4RL's `KitchenMicrowaveKettleLightSliderV0`), `mixed` for
microwave, kettle, bottom burner and light switch (`KitchenMicrowaveKettleBottomBurnerLightV0`; Minari's
`D4RL/kitchen/mixed-v2` stores exactly those four under `desired_goal`).

The observation is the env's 59-D `observation` entry (robot joint positions and velocities, then object
positions and velocities, with the env's small uniform noise), the vector Minari stores as
`observations/observation`, cast to float32. The reward is the env's own: the number of subtasks completed on
that step (a subtask counts once, when its joint state first comes within 0.3 of its goal), so an episode's
return is the number of subtasks it completed, 0-4 (D4RL's normalised score x 4); this is also the reward the
Minari data sets record, since they were stepped through this env. Success is all four subtasks done, where the
env terminates. The step limit is D4RL's 280 (the env's registered default too).

Demonstrations: Minari `D4RL/kitchen/{complete,mixed,partial}-v2`, one task per data set, or, without the
download, the local scripted IK expert (`ogpo.envs.kitchen_expert`): `ogpo demos --task kitchen-mixed --out DIR`
writes DIR/D4RL/kitchen/mixed-v2 in the same Minari layout, with the same three regimes (complete: every
episode does the four subtasks; partial: some stop after 1-3; mixed: never the mixed task's four).

Measured here (2 shared cores, one process, uniform random actions, through the wrapper): ~470 env steps/s.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from ogpo.envs.kitchen_expert import kitchen_demos
from ogpo.envs.registry import Task, register, render_kwargs, with_ogpo_recipe

OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS = 59, 9, 280

MICROWAVE_KETTLE_LIGHT_SLIDER = ("microwave", "kettle", "light switch", "slide cabinet")
MICROWAVE_KETTLE_BOTTOM_BURNER_LIGHT = ("microwave", "kettle", "bottom burner", "light switch")


@dataclass(frozen=True)
class _Spec:
    subtasks: tuple[str, ...]
    dataset: str
    """The Minari data set of this regime."""
    description: str


_TASKS: dict[str, _Spec] = {
    "kitchen-complete": _Spec(
        MICROWAVE_KETTLE_LIGHT_SLIDER, "D4RL/kitchen/complete-v2",
        "demonstrations that complete all four subtasks in order",
    ),
    "kitchen-mixed": _Spec(
        MICROWAVE_KETTLE_BOTTOM_BURNER_LIGHT, "D4RL/kitchen/mixed-v2",
        "undirected demonstrations, none completing all four subtasks",
    ),
    "kitchen-partial": _Spec(
        MICROWAVE_KETTLE_LIGHT_SLIDER, "D4RL/kitchen/partial-v2",
        "undirected demonstrations, some completing all four subtasks",
    ),
}


class _KitchenConvention(gymnasium.Wrapper):
    """The flat 59-D float32 observation, the env's completed-subtask reward, success = all subtasks done."""

    def __init__(self, env: gymnasium.Env, subtasks: tuple[str, ...]):
        super().__init__(env)
        self.subtasks = subtasks
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs["observation"], dtype=np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float64))
        info["success"] = set(info["episode_task_completions"]) >= set(self.subtasks)
        obs = np.asarray(obs["observation"], dtype=np.float32)
        return obs, float(reward), bool(terminated), bool(truncated), info


def _make_env(subtasks: tuple[str, ...], render: bool = False) -> gymnasium.Env:
    from ogpo.envs.adroit import import_gymnasium_robotics

    import_gymnasium_robotics()
    # The passive checker only warns that the env reuses its observation arrays; the wrapper returns fresh ones.
    env = gymnasium.make(
        "FrankaKitchen-v1", tasks_to_complete=list(subtasks), max_episode_steps=MAX_EPISODE_STEPS,
        disable_env_checker=True, **(render_kwargs() if render else {}),
    )
    return _KitchenConvention(env, subtasks)


# scripts/ogpo/kitchen.sh: no BC clipping for every method (the BC start trains its full length); OGPO runs
# conservative advantages and no critic updates on the success buffer. Without clipping, BC evaluations only log
# progress: on CPU every 2000 steps (a 50-episode check costs ~14k env steps), not the cpu preset's 250.
_DEFAULTS = {"paper": {"pretrain.clip_threshold": 0.0}, "cpu": {"pretrain.clip_threshold": 0.0, "pretrain.eval_every": 2000}}

for _name, _spec in _TASKS.items():
    register(Task(
        name=_name,
        suite="kitchen",
        obs_dim=OBS_DIM,
        act_dim=ACT_DIM,
        max_episode_steps=MAX_EPISODE_STEPS,
        make_env=functools.partial(_make_env, _spec.subtasks),
        make_render_env=functools.partial(_make_env, _spec.subtasks, render=True),
        reward=(
            f"number of subtasks ({', '.join(_spec.subtasks)}) newly completed at the step (return = subtasks "
            f"done, 0-4); success = all four, which ends the episode"
        ),
        demo_source=f"Minari {_spec.dataset} ({_spec.description}), or the local scripted IK expert in that layout",
        datasets=(_spec.dataset,),
        expert=functools.partial(kitchen_demos, _name, _spec.subtasks, _spec.dataset),
        demo_file=_spec.dataset,
        defaults=_DEFAULTS,
        algo_defaults=with_ogpo_recipe({}, {"actor.advantage": "conservative", "actor.critic_on_success": False}),
    ))
