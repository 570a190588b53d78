"""Several environments of one task stepped in lockstep in one process, executing action chunks open-loop.

Env steps are counted exactly: an env whose episode ends inside a chunk drops the rest of that chunk, is reset
(if its episode budget allows) and waits for the next chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ogpo.envs.registry import Task, episode_seed


@dataclass
class EpisodeRecord:
    env_index: int
    episode_index: int
    success: bool
    ret: float
    length: int


@dataclass
class ChunkSteps:
    """Per-step arrays of one executed chunk, `[H, n, ...]`; `stepped[j, i]` says env i really took step j."""

    obs: np.ndarray  # [H, n, O]
    actions: np.ndarray  # [H, n, A]
    rewards: np.ndarray  # [H, n]
    terminated: np.ndarray  # [H, n]
    truncated: np.ndarray  # [H, n]
    next_obs: np.ndarray  # [H, n, O]
    stepped: np.ndarray  # [H, n] bool
    success: np.ndarray  # [H, n] bool, the episode has reached success at or before this step
    finished: list[EpisodeRecord]

    @property
    def num_steps(self) -> int:
        return int(self.stepped.sum())


class VecEnv:
    def __init__(self, task: Task, num_envs: int, seed: int):
        self.task, self.num_envs, self.seed = task, num_envs, seed
        self.envs = [task.make_env() for _ in range(num_envs)]
        self.obs = np.zeros((num_envs, task.obs_dim), dtype=np.float32)
        self.running = np.zeros(num_envs, dtype=bool)
        self.episodes_started = np.zeros(num_envs, dtype=np.int64)
        self.budget = np.zeros(num_envs, dtype=np.float64)  # episodes each env may still start
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._return = np.zeros(num_envs, dtype=np.float64)
        self._success = np.zeros(num_envs, dtype=bool)

    def start(self, episodes_per_env: float | np.ndarray = np.inf) -> np.ndarray:
        """Give every env an episode budget and reset the idle ones; returns current observations [n, O]."""
        self.budget = np.broadcast_to(np.asarray(episodes_per_env, dtype=np.float64), (self.num_envs,)).copy()
        for i in range(self.num_envs):
            if not self.running[i]:
                self._reset(i)
        return self.obs

    def rewind(self) -> None:
        """Replay the same reset seeds from each env's first episode on (evaluations reuse their initial states)."""
        self.episodes_started[:] = 0

    def drain(self) -> None:
        """Let running episodes finish but start no new ones (used before checkpoints)."""
        self.budget[:] = 0

    @property
    def all_idle(self) -> bool:
        return not self.running.any()

    def _reset(self, i: int) -> None:
        if self.budget[i] < 1:
            self.running[i] = False
            return
        self.budget[i] -= 1
        obs, _ = self.envs[i].reset(seed=episode_seed(self.seed, i, int(self.episodes_started[i])))
        self.episodes_started[i] += 1
        self.obs[i] = obs
        self.running[i] = True
        self._elapsed[i], self._return[i], self._success[i] = 0, 0.0, False

    def step_chunk(self, actions: np.ndarray) -> ChunkSteps:
        """Execute `actions: [n, H, A]` (env units) open-loop in every running env."""
        n, horizon, _ = actions.shape
        obs_dim = self.task.obs_dim
        out = ChunkSteps(
            obs=np.zeros((horizon, n, obs_dim), np.float32), actions=np.zeros((horizon, n, actions.shape[2]), np.float32),
            rewards=np.zeros((horizon, n), np.float32), terminated=np.zeros((horizon, n), bool),
            truncated=np.zeros((horizon, n), bool), next_obs=np.zeros((horizon, n, obs_dim), np.float32),
            stepped=np.zeros((horizon, n), bool), success=np.zeros((horizon, n), bool), finished=[],
        )
        for i in range(n):
            if not self.running[i]:
                continue
            for j in range(horizon):
                next_obs, reward, terminated, truncated, info = self.envs[i].step(actions[i, j])
                self._elapsed[i] += 1
                self._return[i] += float(reward)
                self._success[i] |= bool(info.get("success", False))
                truncated = bool(truncated) or self._elapsed[i] >= self.task.max_episode_steps
                out.obs[j, i], out.actions[j, i], out.rewards[j, i] = self.obs[i], actions[i, j], reward
                out.terminated[j, i], out.truncated[j, i] = bool(terminated), truncated and not terminated
                out.next_obs[j, i], out.stepped[j, i], out.success[j, i] = next_obs, True, self._success[i]
                self.obs[i] = next_obs
                if terminated or truncated:
                    out.finished.append(EpisodeRecord(
                        i, int(self.episodes_started[i]) - 1, bool(self._success[i]), float(self._return[i]),
                        int(self._elapsed[i]),
                    ))
                    self.running[i] = False
                    self._reset(i)
                    break
        return out

    def state_dict(self) -> dict:
        return {"episodes_started": self.episodes_started.tolist()}

    def load_state_dict(self, state: dict) -> None:
        self.episodes_started = np.asarray(state["episodes_started"], dtype=np.int64)

    def close(self) -> None:
        for env in self.envs:
            env.close()
