"""The in-memory demonstration set every reader returns and every trainer consumes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ogpo import OGPOError


@dataclass
class DemoSet:
    """Flat per-step arrays over all episodes, in the environment's raw (unnormalised) units.

    observations: [N, obs_dim]; actions: [N, act_dim]; rewards: [N];
    episode_ends: [E] exclusive end index of each episode (so episode e is ends[e-1]:ends[e]);
    success: [E] whether each episode reached the task's success signal.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    episode_ends: np.ndarray
    success: np.ndarray
    source: str = ""
    env_meta: dict | None = None
    """Environment metadata the file carries (robomimic `env_args`), used to rebuild the exact environment."""
    sim_states: np.ndarray | None = None
    """[N, S] simulator states of every step where the source has them (robomimic `states`), for replay."""
    model_xml: str | None = None
    """MJCF XML of the simulator model the episodes ran in (robomimic's per-demo `model_file`), for replay."""

    def __post_init__(self) -> None:
        self.observations = np.asarray(self.observations, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        self.episode_ends = np.asarray(self.episode_ends, dtype=np.int64)
        self.success = np.asarray(self.success, dtype=bool)
        n = len(self.observations)
        if self.observations.ndim != 2 or self.actions.ndim != 2:
            raise OGPOError(
                f"{self.source or 'demonstrations'}: observations and actions must be 2-D [steps, dim], got "
                f"{self.observations.shape} and {self.actions.shape}"
            )
        if len(self.actions) != n or len(self.rewards) != n:
            raise OGPOError(
                f"{self.source or 'demonstrations'}: {n} observations but {len(self.actions)} actions and "
                f"{len(self.rewards)} rewards; every step needs one of each"
            )
        if len(self.episode_ends) == 0 or self.episode_ends[-1] != n or np.any(np.diff(self.episode_ends) <= 0):
            raise OGPOError(
                f"{self.source or 'demonstrations'}: episode ends {self.episode_ends[-3:]} do not partition "
                f"{n} steps into non-empty episodes"
            )
        if len(self.success) != len(self.episode_ends):
            raise OGPOError(f"{self.source}: {len(self.success)} success flags for {len(self.episode_ends)} episodes")
        if not (np.isfinite(self.observations).all() and np.isfinite(self.actions).all()):
            raise OGPOError(f"{self.source or 'demonstrations'}: observations or actions contain NaN or inf")

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]])

    def check_matches(self, obs_dim: int, act_dim: int, task_name: str) -> None:
        """Raise a clear error when the file was recorded for a different task."""
        if self.obs_dim != obs_dim or self.act_dim != act_dim:
            raise OGPOError(
                f"{self.source or 'demonstrations'} do not match task '{task_name}': the file has observation "
                f"size {self.obs_dim} and action size {self.act_dim}, the task expects observation size {obs_dim} "
                f"and action size {act_dim}. Generate demonstrations for this task with `ogpo demos --task "
                f"{task_name}` or pass the file recorded for it."
            )

    def action_chunks(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (obs_t, a_t..a_{t+H-1}) for every step; chunks running past an episode end repeat its last action.

        Returns observations [N, obs_dim] and chunks [N, H, act_dim].
        """
        index = np.arange(len(self.observations))[:, None] + np.arange(horizon)[None, :]  # [N, H]
        episode_of_step = np.repeat(np.arange(self.num_episodes), np.diff(np.concatenate([[0], self.episode_ends])))
        last_step = self.episode_ends[episode_of_step] - 1  # [N]
        index = np.minimum(index, last_step[:, None])
        return self.observations, self.actions[index]

    def select_episodes(self, keep: np.ndarray) -> "DemoSet":
        """A new DemoSet with only the episodes where keep[e] is true."""
        keep = np.asarray(keep, dtype=bool)
        starts, ends = self.episode_starts, self.episode_ends
        steps = np.concatenate([np.arange(s, e) for s, e, k in zip(starts, ends, keep) if k])
        lengths = (ends - starts)[keep]
        return DemoSet(
            self.observations[steps], self.actions[steps], self.rewards[steps], np.cumsum(lengths),
            self.success[keep], self.source, self.env_meta,
            None if self.sim_states is None else self.sim_states[steps],
        )
