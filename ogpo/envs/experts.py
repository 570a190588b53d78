"""Rolling a scripted expert into demonstrations: the one loop every suite's expert (OGBench oracles, robosuite
experts, the Push-T planner) goes through, so all local demonstrations follow the same conventions.

Episode e is reset with `episode_seed(seed, 0, e)` and draws its Gaussian action noise from the same seed, so it
does not depend on how many episodes are requested. Each step records the observation (and, where given, the
simulator state) it was taken from, the executed action (noisy, clipped to the action box, cast to float32
before stepping so the record is bit-for-bit what ran) and the task reward; an episode stops when the env
ends it or at the step limit.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from tqdm import tqdm

from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import episode_seed


def rollout_demos(
    env,
    reset: Callable[[np.ndarray, dict, int], None],
    act: Callable[[np.ndarray, dict], np.ndarray],
    num_episodes: int,
    seed: int,
    noise_std: float,
    max_steps: int,
    action_box: tuple[float, float],
    source: str,
    sim_state: Callable[[], np.ndarray] | None = None,
    env_meta: dict | None = None,
) -> DemoSet:
    """`reset(obs, info, episode_seed)` starts the expert on a fresh episode, `act(obs, info)` returns its
    noiseless action; `env` is closed at the end."""
    observations, actions, rewards, states, episode_ends, successes = [], [], [], [], [], []
    try:
        for episode in tqdm(range(num_episodes), desc=source.split(" (")[0], disable=num_episodes <= 20):
            reset_seed = episode_seed(seed, 0, episode)
            noise = np.random.default_rng(reset_seed)
            obs, info = env.reset(seed=reset_seed)
            reset(obs, info, reset_seed)
            success = False
            for _ in range(max_steps):
                if sim_state is not None:
                    states.append(sim_state())
                action = act(obs, info)
                action = np.clip(action + noise.normal(0.0, noise_std, action.shape), *action_box).astype(np.float32)
                next_obs, reward, terminated, truncated, info = env.step(action)
                observations.append(obs)
                actions.append(action)
                rewards.append(reward)
                success |= bool(info["success"])
                obs = next_obs
                if terminated or truncated:
                    break
            episode_ends.append(len(observations))
            successes.append(success)
    finally:
        env.close()
    return DemoSet(
        np.stack(observations), np.stack(actions), np.asarray(rewards), np.asarray(episode_ends),
        np.asarray(successes), source=source, env_meta=env_meta,
        sim_states=np.stack(states) if sim_state is not None else None,
    )
