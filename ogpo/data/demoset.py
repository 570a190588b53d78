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
    images: dict[str, np.ndarray] | None = None
    """Camera name -> [N, H, W, 3] uint8 frames of every step (image observations), where the source has them."""

    def __post_init__(self) -> None:
        self.observations = np.asarray(self.observations, dtype=np.float32)
        self.actions = np.asarray(self.actions, dtype=np.float32)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        self.episode_ends = np.asarray(self.episode_ends, dtype=np.int64)
        self.success = np.asarray(self.success, dtype=bool)
        n, where = len(self.observations), self.source or "demonstrations"
        if self.observations.ndim != 2 or self.actions.ndim != 2:
            raise OGPOError(f"{where}: observations and actions must be 2-D [steps, dim], got "
                            f"{self.observations.shape} and {self.actions.shape}")
        if len(self.actions) != n or len(self.rewards) != n:
            raise OGPOError(f"{where}: {n} observations but {len(self.actions)} actions and {len(self.rewards)} "
                            f"rewards; every step needs one of each (the file is damaged or was written by a "
                            f"different convention; re-record or re-export it)")
        lengths = np.diff(np.concatenate([[0], self.episode_ends]))
        if len(self.episode_ends) == 0 or self.episode_ends[-1] != n or np.any(lengths <= 0):
            empty = np.flatnonzero(lengths <= 0)[:5].tolist()
            raise OGPOError(f"{where}: episode ends {self.episode_ends[-3:].tolist()} do not partition {n} steps into "
                            f"non-empty episodes" + (f" (episodes {empty} have no steps)" if empty else "")
                            + "; drop empty episodes before training")
        if len(self.success) != len(self.episode_ends):
            raise OGPOError(f"{where}: {len(self.success)} success flags for {len(self.episode_ends)} episodes")
        for camera, frames in (self.images or {}).items():
            if frames.dtype != np.uint8 or frames.ndim != 4 or len(frames) != n or frames.shape[-1] != 3:
                raise OGPOError(f"{where}: images {camera!r} must be [{n}, H, W, 3] uint8 (one RGB frame per step), "
                                f"got {frames.shape} {frames.dtype}; convert them with np.uint8 in 0-255")
        for name in ("observations", "actions", "rewards"):
            bad = ~np.isfinite(getattr(self, name)).reshape(n, -1).all(1)
            if bad.any():
                step = int(np.flatnonzero(bad)[0])
                episodes = np.unique(self.episode_of_step()[bad])
                raise OGPOError(f"{where}: {name} contain NaN or inf in episode(s) {episodes[:5].tolist()} (first at "
                                f"step {step}); drop those episodes (DemoSet.select_episodes) or re-record them")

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

    def episode_of_step(self) -> np.ndarray:
        """[N] index of the episode each step belongs to."""
        return np.repeat(np.arange(self.num_episodes), np.diff(np.concatenate([[0], self.episode_ends])))

    ACTION_TOLERANCE = 1e-3
    """Actions may overshoot the task's bounds by this much (float rounding of stored data) before it is an error."""

    def check_action_bounds(self, low, high, task_name: str) -> None:
        """Raise where actions leave the task's bounds [low, high] (scalars or per dimension): the policy's [-1, 1]
        box would clip them silently, so the cloned behaviour would not be the recorded one."""
        low, high = np.broadcast_to(low, (self.act_dim,)), np.broadcast_to(high, (self.act_dim,))
        outside = ((self.actions < low - self.ACTION_TOLERANCE) | (self.actions > high + self.ACTION_TOLERANCE)).any(1)
        if outside.any():
            episodes = np.unique(self.episode_of_step()[outside])
            step = int(np.flatnonzero(outside)[0])
            raise OGPOError(
                f"{self.source or 'demonstrations'}: actions leave the bounds of task {task_name!r} [{low.min():g}, "
                f"{high.max():g}] in episode(s) {episodes[:5].tolist()} ({int(outside.sum())} steps; first at step "
                f"{step}: {np.round(self.actions[step].astype(np.float64), 4).tolist()}). Check that the data set's action scaling "
                f"matches the task's controller, or clip the actions to the bounds before training")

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
        last_step = self.episode_ends[self.episode_of_step()] - 1  # [N]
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
            None if self.sim_states is None else self.sim_states[steps], self.model_xml,
            None if self.images is None else {camera: frames[steps] for camera, frames in self.images.items()},
        )
