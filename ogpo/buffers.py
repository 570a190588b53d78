"""Replay buffer of per-env-step transitions, sampled as H-step sequences, with a success buffer inside it.

Storage is one ring per environment, `[E, C, ...]`, so each env's steps are contiguous in time and an H-step
sequence is a slice. Every step has a logical time (its index in that env's stream); slot = time % C.
An H-step sequence from time t keeps its first L <= H steps: it stops after a step that ended the episode
and before any step not yet written. The TD target then bootstraps from the next observation of its last
valid step with gamma^L, and not at all if that step terminated the episode.

The success buffer is the set of stored steps whose episode reached success: flags are set on all of an
episode's steps when it ends successfully and cleared when a slot is overwritten.

Camera frames (image observations, `frame_shape`) are kept as uint8 in a `FrameRing` beside the step rings, once
each: a step's next frame is the frame written after its own, and an episode's end appends the final
observation's frame. An episode of T steps takes T + 1 frames and no next-observation copy exists. The frame
ring holds `FRAME_SLACK` x the step capacity, which covers episodes of 20 or more steps on average; where shorter
episodes make it wrap first, the oldest steps leave the buffer with their frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError


def with_success_bonus(rewards: np.ndarray, success: np.ndarray, terminated: np.ndarray, bonus: float) -> np.ndarray:
    """Rewards with `bonus` added on the steps where success ends the episode (`train.success_bonus`)."""
    return (rewards + bonus * (success & terminated)).astype(rewards.dtype) if bonus else rewards


@dataclass
class SequenceBatch:
    obs: Tensor  # [B, O]
    actions: Tensor  # [B, H*A], chunk; steps past the sequence's end repeat its last valid action
    reward_sum: Tensor  # [B], sum_{j<L} gamma^j r_{t+j}
    bootstrap: Tensor  # [B], gamma^L * (1 - terminal)
    next_obs: Tensor  # [B, O], s_{t+L}
    length: Tensor  # [B], L
    images: Tensor | None = None  # [B, V, Hi, Wi, 3] uint8 frames of s_t (buffers with frames)
    next_images: Tensor | None = None  # [B, V, Hi, Wi, 3] uint8 frames of s_{t+L}


FRAME_SLACK = 1.05
"""Frame-ring capacity per step of replay capacity: one frame per step plus the final frame of episodes of >= 20 steps."""


class FrameRing:
    """Each row's uint8 frames [V, Hi, Wi, 3] as one stream in write order, addressed by absolute frame number."""

    def __init__(self, num_rows: int, capacity: int, frame_shape: tuple[int, ...], device: torch.device):
        self.capacity = capacity
        self.frames = torch.zeros(num_rows, capacity, *frame_shape, dtype=torch.uint8, device=device)
        self.count = torch.zeros(num_rows, dtype=torch.long, device=device)  # frames ever written per row

    def append(self, rows: Tensor, frames: Tensor) -> Tensor:
        """Write one frame for each of `rows` [k] (distinct); returns their absolute frame numbers [k]."""
        position = self.count[rows].clone()
        self.frames[rows, position % self.capacity] = frames
        self.count[rows] += 1
        return position

    def get(self, rows: Tensor, positions: Tensor) -> Tensor:
        return self.frames[rows, positions % self.capacity]

    def oldest(self) -> Tensor:
        """[E] the oldest frame number each row still holds."""
        return (self.count - self.capacity).clamp(min=0)


class ReplayBuffer:
    def __init__(self, num_rows: int, capacity: int, obs_dim: int, act_dim: int, device: torch.device | str = "cpu",
                 frame_shape: tuple[int, ...] | None = None):
        """`frame_shape` [V, Hi, Wi, 3]: also store V uint8 camera frames per step (image observations)."""
        self.num_rows, self.row_capacity = num_rows, max(1, math.ceil(capacity / num_rows))
        self.obs_dim, self.act_dim, self.device = obs_dim, act_dim, torch.device(device)
        shape = (num_rows, self.row_capacity)
        self.obs = torch.zeros(*shape, obs_dim, device=self.device)
        self.next_obs = torch.zeros(*shape, obs_dim, device=self.device)
        self.actions = torch.zeros(*shape, act_dim, device=self.device)
        self.rewards = torch.zeros(shape, device=self.device)
        self.terminated = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self.done = torch.zeros(shape, dtype=torch.bool, device=self.device)  # terminated or truncated
        self.success = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self.count = torch.zeros(num_rows, dtype=torch.long, device=self.device)  # steps ever written per row
        self.episode_start = torch.zeros(num_rows, dtype=torch.long, device=self.device)
        self.frames = None
        if frame_shape is not None:
            self.frames = FrameRing(num_rows, math.ceil(self.row_capacity * FRAME_SLACK), tuple(frame_shape), self.device)
            self.frame_of = torch.zeros(shape, dtype=torch.long, device=self.device)  # each step's frame number
            self.live_from = torch.zeros(num_rows, dtype=torch.long, device=self.device)  # oldest step with its frame
            self.pending_frame = torch.zeros(num_rows, *frame_shape, dtype=torch.uint8, device=self.device)

    def __len__(self) -> int:
        return int((self.count - self.first_stored()).sum())

    @property
    def num_successful(self) -> int:
        return int(self.success.sum())

    def add(self, rows: Tensor, obs: Tensor, actions: Tensor, rewards: Tensor, terminated: Tensor,
            truncated: Tensor, next_obs: Tensor, success: Tensor, images: Tensor | None = None,
            next_images: Tensor | None = None) -> None:
        """Append one step for each of `rows` [k] (distinct); episodes that end here are finalised.

        `success` [k] says whether the episode has reached success by this step. With frames, `images` and
        `next_images` [k, V, Hi, Wi, 3] are the frames of obs and next_obs; only an episode's last next frame is kept.
        """
        slot = self.count[rows] % self.row_capacity
        done = terminated | truncated
        if self.frames is not None:
            self._add_frames(rows, slot, done, images, next_images)
        self.obs[rows, slot], self.next_obs[rows, slot], self.actions[rows, slot] = obs, next_obs, actions
        self.rewards[rows, slot], self.terminated[rows, slot], self.done[rows, slot] = rewards, terminated, done
        self.success[rows, slot] = False
        self.count[rows] += 1
        if self.frames is not None:
            self._drop_steps_without_frames(rows)
        for row in rows[done & success].tolist():
            self._mark_successful(row)
        ended = rows[done]
        self.episode_start[ended] = self.count[ended]

    def close_episodes(self, rows: Tensor) -> None:
        """End each row's current episode at its last stored step, as truncated (a simulator fault ended it
        after that step; the faulty step itself is never stored). Rows whose episode has no stored step yet
        are left as they are."""
        open_rows = rows[self.count[rows] > self.episode_start[rows]]
        self.done[open_rows, (self.count[open_rows] - 1) % self.row_capacity] = True
        self.episode_start[open_rows] = self.count[open_rows]
        if self.frames is not None and len(open_rows):  # the last stored step's next frame ends the episode
            self.frames.append(open_rows, self.pending_frame[open_rows])
            self._drop_steps_without_frames(open_rows)

    def _add_frames(self, rows: Tensor, slot: Tensor, done: Tensor, images: Tensor | None,
                    next_images: Tensor | None) -> None:
        if images is None or next_images is None:
            raise OGPOError("this replay buffer stores camera frames: pass images and next_images to add()")
        self.frame_of[rows, slot] = self.frames.append(rows, images)
        self.pending_frame[rows] = next_images
        if bool(done.any()):
            self.frames.append(rows[done], next_images[done])

    def _drop_steps_without_frames(self, rows: Tensor) -> None:
        """Advance `live_from` past steps whose slot or frame has been overwritten (at most 2 per append)."""
        self.live_from[rows] = torch.maximum(self.live_from[rows], self.count[rows] - self.row_capacity)
        for _ in range(2):
            time = self.live_from[rows]
            slot = time % self.row_capacity
            dead = (time < self.count[rows]) & (self.frame_of[rows, slot] < self.frames.oldest()[rows])
            self.success[rows[dead], slot[dead]] = False
            self.live_from[rows[dead]] += 1

    def first_stored(self) -> Tensor:
        """[E] each row's oldest logical time still in the buffer (with its frames, where frames are stored)."""
        first = (self.count - self.row_capacity).clamp(min=0)
        return first if self.frames is None else torch.maximum(first, self.live_from)

    def _mark_successful(self, row: int) -> None:
        end = int(self.count[row])
        start = max(int(self.episode_start[row]), int(self.first_stored()[row]))
        self.success[row, torch.arange(start, end, device=self.device) % self.row_capacity] = True

    def add_episodes(self, row: int, obs: Tensor, actions: Tensor, rewards: Tensor, episode_ends: Tensor,
                     success: Tensor, terminated_at_end: Tensor) -> None:
        """Write whole episodes (e.g. demonstrations) into one row: obs/actions/rewards [N, ...], ends [E]."""
        if len(obs) > self.row_capacity:
            raise OGPOError(f"{len(obs)} demonstration steps do not fit a replay row of {self.row_capacity}; "
                            f"raise train.buffer_capacity")
        starts = torch.cat([episode_ends.new_zeros(1), episode_ends[:-1]])
        for start, end, succ, term in zip(starts.tolist(), episode_ends.tolist(), success.tolist(), terminated_at_end.tolist()):
            for t in range(start, end):
                last = t == end - 1
                self.add(torch.tensor([row], device=self.device), obs[t:t + 1], actions[t:t + 1], rewards[t:t + 1],
                         torch.tensor([last and term], device=self.device), torch.tensor([last and not term], device=self.device),
                         obs[t + 1:t + 2] if not last else obs[t:t + 1], torch.tensor([succ], device=self.device))

    def _sample_starts(self, batch_size: int, successful_only: bool) -> tuple[Tensor, Tensor]:
        """Rows [B] and logical start times [B] drawn uniformly from stored (or successful) steps."""
        if successful_only:
            row, slot = self.success.nonzero(as_tuple=True)
            if len(row) == 0:
                raise OGPOError("the success buffer is empty: no stored episode has succeeded yet")
            pick = torch.randint(len(row), (batch_size,), device=self.device)
            row, slot = row[pick], slot[pick]
            # Map the slot back to its logical time: the newest time <= count - 1 with that slot.
            newest = self.count[row] - 1
            time = newest - (newest - slot) % self.row_capacity
            return row, time
        stored = self.count - self.first_stored()
        if int(stored.sum()) == 0:
            raise OGPOError("the replay buffer is empty; collect environment steps before updating")
        flat = torch.randint(int(stored.sum()), (batch_size,), device=self.device)
        cumulative = stored.cumsum(0)
        row = torch.searchsorted(cumulative, flat, right=True)
        offset = flat - (cumulative[row] - stored[row])
        time = self.count[row] - stored[row] + offset
        return row, time

    def sample_obs(self, batch_size: int) -> Tensor:
        """Observations [B, O] of uniformly drawn stored steps (the actor's replay states)."""
        return self.sample_states(batch_size)[0]

    def sample_states(self, batch_size: int) -> tuple[Tensor, Tensor | None]:
        """Observations [B, O] and (with frames) their frames [B, V, Hi, Wi, 3] of uniformly drawn stored steps."""
        row, start = self._sample_starts(batch_size, successful_only=False)
        slot = start % self.row_capacity
        return self.obs[row, slot], None if self.frames is None else self.frames.get(row, self.frame_of[row, slot])

    def sample(self, batch_size: int, horizon: int, gamma: float, successful_only: bool = False) -> SequenceBatch:
        row, start = self._sample_starts(batch_size, successful_only)
        steps = torch.arange(horizon, device=self.device)
        time = start[:, None] + steps  # [B, H]
        slot = time % self.row_capacity
        rows = row[:, None].expand_as(time)
        written = time < self.count[row][:, None]
        done = self.done[rows, slot] & written
        ended_before = (done.cumsum(1) - done.long()) > 0  # an earlier step of the sequence ended the episode
        valid = written & ~ended_before  # [B, H]; step 0 is always valid
        length = valid.sum(1)
        last_slot = (start + length - 1) % self.row_capacity
        discounts = gamma ** steps.to(self.rewards.dtype)
        reward_sum = (self.rewards[rows, slot] * valid * discounts).sum(1)
        bootstrap = gamma ** length.to(self.rewards.dtype) * (~self.terminated[row, last_slot]).to(self.rewards.dtype)
        action_slot = (start[:, None] + torch.minimum(steps, length[:, None] - 1)) % self.row_capacity
        actions = self.actions[rows, action_slot].reshape(batch_size, horizon * self.act_dim)
        batch = SequenceBatch(self.obs[row, start % self.row_capacity], actions, reward_sum, bootstrap,
                              self.next_obs[row, last_slot], length)
        if self.frames is not None:
            batch.images = self.frames.get(row, self.frame_of[row, start % self.row_capacity])
            batch.next_images = self.frames.get(row, self.frame_of[row, last_slot] + 1)
        return batch

    _STATE = ("obs", "next_obs", "actions", "rewards", "terminated", "done", "success", "count", "episode_start")

    def state_dict(self) -> dict[str, Tensor]:
        used = int(self.count.max().clamp(max=self.row_capacity)) if self.num_rows else 0
        state = {k: (getattr(self, k)[:, :used] if getattr(self, k).dim() > 1 else getattr(self, k)).contiguous()
                 for k in self._STATE}
        state["row_capacity"] = torch.tensor(self.row_capacity)
        if self.frames is not None:
            held = int(self.frames.count.max().clamp(max=self.frames.capacity)) if self.num_rows else 0
            state.update(frames=self.frames.frames[:, :held].contiguous(), frame_count=self.frames.count,
                         frame_of=self.frame_of[:, :used].contiguous(), live_from=self.live_from,
                         pending_frame=self.pending_frame)
        return state

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        # Slots are time % row_capacity, so a saved ring is only meaningful in a buffer of the same geometry.
        saved = (int(state["count"].numel()), int(state["row_capacity"]))
        if saved != (self.num_rows, self.row_capacity):
            raise OGPOError(f"replay buffer checkpoint has {saved[0]} rows of {saved[1]} steps, this buffer has "
                            f"{self.num_rows} rows of {self.row_capacity}; resume with the run's own config "
                            "(train.num_envs and train.buffer_capacity)")
        for k in self._STATE:
            value, target = state[k].to(self.device), getattr(self, k)
            if target.dim() > 1:
                target[:, :value.shape[1]] = value
            else:
                target.copy_(value)
        if self.frames is not None:
            if "frames" not in state:
                raise OGPOError("the replay buffer checkpoint holds no camera frames, but this run observes images; "
                                "resume it with the config it was saved under")
            self.frames.frames[:, :state["frames"].shape[1]] = state["frames"].to(self.device)
            self.frames.count.copy_(state["frame_count"])
            self.frame_of[:, :state["frame_of"].shape[1]] = state["frame_of"].to(self.device)
            self.live_from.copy_(state["live_from"])
            self.pending_frame.copy_(state["pending_frame"])
