"""Replay buffer (ogpo/buffers.py) checked against a plain-Python reference of H-step sequences.

Every stored observation encodes where it came from (row*1000 + logical time), so each sampled sequence can be
recomputed from the known stream: reward sum, bootstrap gamma^L*(1-terminal), length L, next obs and the
action chunk padded with its last valid action.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from ogpo import OGPOError
from ogpo.buffers import ReplayBuffer

GAMMA, H = 0.9, 4


@dataclass
class Step:
    obs: float
    action: tuple[float, float]
    reward: float
    terminated: bool
    truncated: bool
    next_obs: float
    success: bool


class Recorder:
    """Writes steps into a ReplayBuffer one env row at a time and keeps the full stream of every row."""

    def __init__(self, buffer: ReplayBuffer):
        self.buffer = buffer
        self.streams: list[list[Step]] = [[] for _ in range(buffer.num_rows)]
        self.episode_ids: list[list[int]] = [[] for _ in range(buffer.num_rows)]
        self.successful_episodes: set[tuple[int, int]] = set()
        self._episode = [0] * buffer.num_rows

    def code(self, row: int, time: int) -> float:
        return float(row * 1000 + time)

    def add(self, row: int, terminated=False, truncated=False, success=False):
        time = len(self.streams[row])
        done = terminated or truncated
        step = Step(obs=self.code(row, time), action=(float(time), -float(row) - 0.5 * time),
                    reward=-1.0 - 0.01 * time, terminated=terminated, truncated=truncated,
                    next_obs=self.code(row, time) + (500.0 if done else 1.0), success=success)
        self.streams[row].append(step)
        self.episode_ids[row].append(self._episode[row])
        self.buffer.add(torch.tensor([row]), torch.tensor([[step.obs]]), torch.tensor([step.action]),
                        torch.tensor([step.reward]), torch.tensor([terminated]), torch.tensor([truncated]),
                        torch.tensor([[step.next_obs]]), torch.tensor([success]))
        if done:
            if success:
                self.successful_episodes.add((row, self._episode[row]))
            self._episode[row] += 1

    def episode(self, row: int, length: int, end: str | None, success: bool = False):
        """`length` steps; end in {'terminated', 'truncated', None (still running)}."""
        for i in range(length):
            last = i == length - 1
            self.add(row, terminated=last and end == "terminated", truncated=last and end == "truncated",
                     success=success and last)

    def decode(self, obs: float) -> tuple[int, int]:
        code = int(round(obs))
        return code // 1000, code % 1000

    def stored_times(self, row: int) -> range:
        count = len(self.streams[row])
        return range(max(0, count - self.buffer.row_capacity), count)

    def successful_codes(self) -> set[float]:
        return {self.code(r, t) for r in range(self.buffer.num_rows) for t in self.stored_times(r)
                if (r, self.episode_ids[r][t]) in self.successful_episodes}

    def reference(self, row: int, start: int, horizon: int, gamma: float):
        stream = self.streams[row]
        length = 0
        for j in range(horizon):
            if start + j >= len(stream):  # not written yet
                break
            length += 1
            if stream[start + j].terminated or stream[start + j].truncated:
                break
        last = stream[start + length - 1]
        reward_sum = sum(gamma**j * stream[start + j].reward for j in range(length))
        bootstrap = 0.0 if last.terminated else gamma**length
        actions = [a for j in range(horizon) for a in stream[start + min(j, length - 1)].action]
        return dict(reward_sum=reward_sum, bootstrap=bootstrap, length=length, next_obs=last.next_obs, actions=actions)


def check_batch(rec: Recorder, batch, horizon=H, gamma=GAMMA) -> set[tuple[int, int]]:
    """Compare every sampled sequence with the reference; returns the (row, start) pairs seen."""
    seen = set()
    for i in range(len(batch.obs)):
        row, start = rec.decode(batch.obs[i, 0].item())
        assert start in rec.stored_times(row), f"sampled overwritten or unwritten step {(row, start)}"
        ref = rec.reference(row, start, horizon, gamma)
        where = f"sequence from row {row}, time {start}"
        assert batch.length[i].item() == ref["length"], where
        assert batch.reward_sum[i].item() == pytest.approx(ref["reward_sum"], abs=1e-5), where
        assert batch.bootstrap[i].item() == pytest.approx(ref["bootstrap"], abs=1e-6), where
        assert batch.next_obs[i, 0].item() == ref["next_obs"], where
        assert batch.actions[i].tolist() == ref["actions"], where
        seen.add((row, start))
    return seen


def sample_by_start(buffer: ReplayBuffer, rec: Recorder, n=2000, **kwargs):
    batch = buffer.sample(n, H, GAMMA, **kwargs)
    out = {}
    for i in range(n):
        key = rec.decode(batch.obs[i, 0].item())
        out.setdefault(key, {f: getattr(batch, f)[i] for f in ("reward_sum", "bootstrap", "length", "next_obs", "actions")})
    return batch, out


@pytest.fixture
def one_row():
    """One row: episode A terminates at time 5, B is truncated at 12, C terminates at 16, D runs on (17..19)."""
    torch.manual_seed(0)
    buffer = ReplayBuffer(num_rows=1, capacity=100, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 6, "terminated")
    rec.episode(0, 7, "truncated")
    rec.episode(0, 4, "terminated", success=True)
    rec.episode(0, 3, None)
    return buffer, rec


def test_sequences_match_reference(one_row):
    buffer, rec = one_row
    assert len(buffer) == 20
    batch = buffer.sample(3000, H, GAMMA)
    assert batch.obs.shape == (3000, 1) and batch.actions.shape == (3000, H * 2)
    seen = check_batch(rec, batch)
    assert seen == {(0, t) for t in range(20)}  # every stored start is reachable


def test_episode_ends_and_newest_step_cut_sequences(one_row):
    buffer, rec = one_row
    _, by_start = sample_by_start(buffer, rec, n=3000)
    g = GAMMA
    r = lambda t: -1.0 - 0.01 * t  # noqa: E731

    # Full chunk inside an episode: L = H, bootstrap gamma^H from the obs H steps later.
    s = by_start[(0, 7)]
    assert s["length"] == 4 and s["bootstrap"].item() == pytest.approx(g**4)
    assert s["next_obs"].item() == 11.0  # next_obs of time 10 = obs of time 11
    assert s["reward_sum"].item() == pytest.approx(sum(g**j * r(7 + j) for j in range(4)))

    # Termination inside the chunk (A ends at 5): L = 3, no bootstrap, actions padded with time 5's action.
    s = by_start[(0, 3)]
    assert s["length"] == 3 and s["bootstrap"].item() == 0.0
    assert s["reward_sum"].item() == pytest.approx(r(3) + g * r(4) + g**2 * r(5))
    assert s["actions"].tolist() == [3.0, -1.5, 4.0, -2.0, 5.0, -2.5, 5.0, -2.5]

    # A sequence starting on the terminal step has L = 1 and bootstrap 0.
    s = by_start[(0, 5)]
    assert s["length"] == 1 and s["bootstrap"].item() == 0.0 and s["next_obs"].item() == 505.0

    # Truncation inside the chunk (B truncated at 12): bootstraps gamma^3 from time 12's own next_obs.
    s = by_start[(0, 10)]
    assert s["length"] == 3 and s["bootstrap"].item() == pytest.approx(g**3)
    assert s["next_obs"].item() == 512.0
    assert s["actions"].tolist() == [10.0, -5.0, 11.0, -5.5, 12.0, -6.0, 12.0, -6.0]

    # The chunk never crosses into the next episode (C starts at 13).
    s = by_start[(0, 12)]
    assert s["length"] == 1 and s["bootstrap"].item() == pytest.approx(g)

    # Reaching the newest written step (19) cuts the sequence there, with a bootstrap (not an episode end).
    s = by_start[(0, 18)]
    assert s["length"] == 2 and s["bootstrap"].item() == pytest.approx(g**2) and s["next_obs"].item() == 20.0
    s = by_start[(0, 19)]
    assert s["length"] == 1 and s["bootstrap"].item() == pytest.approx(g)
    assert s["actions"].tolist() == [19.0, -9.5] * 4


def test_sequences_across_rows_do_not_mix():
    torch.manual_seed(1)
    buffer = ReplayBuffer(num_rows=3, capacity=90, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 5, "terminated")
    rec.episode(0, 4, None)
    rec.episode(1, 2, "truncated")
    rec.episode(1, 6, "terminated")
    rec.episode(2, 3, None)
    seen = check_batch(rec, buffer.sample(4000, H, GAMMA))
    assert seen == {(r, t) for r in range(3) for t in rec.stored_times(r)}


def test_sampling_is_uniform_over_stored_steps():
    torch.manual_seed(2)
    buffer = ReplayBuffer(num_rows=2, capacity=40, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 15, None)
    rec.episode(1, 5, "truncated")  # rows hold 15 and 5 steps: row 0 must get 3/4 of the starts
    obs = buffer.sample(20000, H, GAMMA).obs[:, 0]
    assert (obs < 1000).float().mean().item() == pytest.approx(0.75, abs=0.015)


def test_success_buffer_holds_only_successful_episodes():
    torch.manual_seed(3)
    buffer = ReplayBuffer(num_rows=2, capacity=200, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 3, "terminated", success=True)
    rec.episode(0, 4, "truncated", success=False)
    rec.episode(0, 2, "terminated", success=True)
    rec.episode(0, 3, None)  # running
    rec.episode(1, 5, "truncated", success=False)
    rec.episode(1, 3, "truncated", success=True)  # success reached, then truncated: still a success
    rec.episode(1, 4, "terminated", success=False)
    rec.add(1, success=True)  # success reported mid-episode does not mark anything until the episode ends
    successful = rec.successful_codes()
    assert len(successful) == 3 + 2 + 3 and buffer.num_successful == len(successful)
    batch = buffer.sample(3000, H, GAMMA, successful_only=True)
    sampled = set(batch.obs[:, 0].tolist())
    assert sampled <= successful
    assert sampled == successful  # all successful steps are reachable
    check_batch(rec, batch)  # and their sequences are the ordinary ones


def test_empty_buffers_raise():
    buffer = ReplayBuffer(num_rows=2, capacity=20, obs_dim=1, act_dim=2)
    with pytest.raises(OGPOError):
        buffer.sample(4, H, GAMMA)
    rec = Recorder(buffer)
    rec.episode(0, 3, "terminated", success=False)
    rec.episode(1, 2, "truncated", success=False)
    rec.episode(1, 2, None)
    assert buffer.num_successful == 0
    with pytest.raises(OGPOError, match="success buffer is empty"):
        buffer.sample(4, H, GAMMA, successful_only=True)


def test_ring_overwrite():
    torch.manual_seed(4)
    buffer = ReplayBuffer(num_rows=1, capacity=8, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 5, "terminated", success=True)  # times 0..4
    rec.episode(0, 6, "truncated", success=False)  # times 5..10 overwrite slots of times 0, 1, 2
    assert len(buffer) == 8
    assert list(rec.stored_times(0)) == list(range(3, 11))
    # Flags of overwritten slots are cleared; the two surviving steps of the successful episode keep theirs.
    assert buffer.success[0].tolist() == [False, False, False, True, True, False, False, False]
    assert buffer.num_successful == 2
    batch = buffer.sample(2000, H, GAMMA)
    assert set(batch.obs[:, 0].tolist()) == {float(t) for t in range(3, 11)}
    check_batch(rec, batch)  # e.g. time 9 stops at 10 and never reads the old time-3 data in slot 3
    succ = buffer.sample(500, H, GAMMA, successful_only=True)
    assert set(succ.obs[:, 0].tolist()) == {3.0, 4.0}
    check_batch(rec, succ)

    # Wrap twice more; an episode longer than the ring that succeeds flags only what is still stored.
    rec.episode(0, 12, "terminated", success=True)  # times 11..22
    assert list(rec.stored_times(0)) == list(range(15, 23))
    assert buffer.num_successful == 8
    assert set(buffer.sample(500, H, GAMMA, successful_only=True).obs[:, 0].tolist()) == {float(t) for t in range(15, 23)}
    rec.episode(0, 3, None)  # times 23..25 overwrite three flagged slots
    assert buffer.num_successful == 5
    batch = buffer.sample(2000, H, GAMMA)
    check_batch(rec, batch)
    succ = buffer.sample(500, H, GAMMA, successful_only=True)
    assert set(succ.obs[:, 0].tolist()) == {float(t) for t in range(18, 23)}
    check_batch(rec, succ)


def test_add_episodes_writes_demonstrations():
    buffer = ReplayBuffer(num_rows=2, capacity=40, obs_dim=1, act_dim=1)
    obs = torch.arange(7.0)[:, None]
    actions = 10 + torch.arange(7.0)[:, None]
    rewards = -torch.ones(7)
    buffer.add_episodes(1, obs, actions, rewards, episode_ends=torch.tensor([3, 7]), success=torch.tensor([True, False]),
                        terminated_at_end=torch.tensor([True, False]))
    assert buffer.count.tolist() == [0, 7]
    assert buffer.success[1, :7].tolist() == [True] * 3 + [False] * 4
    assert buffer.terminated[1, :7].tolist() == [False, False, True, False, False, False, False]
    assert buffer.done[1, :7].tolist() == [False, False, True, False, False, False, True]
    assert buffer.next_obs[1, :7, 0].tolist() == [1.0, 2.0, 2.0, 4.0, 5.0, 6.0, 6.0]
    with pytest.raises(OGPOError):
        buffer.add_episodes(0, torch.zeros(30, 1), torch.zeros(30, 1), torch.zeros(30), torch.tensor([30]),
                            torch.tensor([True]), torch.tensor([True]))


@pytest.mark.parametrize("wrapped", [False, True])
def test_state_dict_round_trip(wrapped):
    torch.manual_seed(5)
    buffer = ReplayBuffer(num_rows=2, capacity=24, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 4, "terminated", success=True)
    rec.episode(0, 3, None)
    rec.episode(1, 2, "truncated", success=True)
    rec.episode(1, 5 if not wrapped else 20, "terminated")
    assert (buffer.count > buffer.row_capacity).any() == wrapped
    state = buffer.state_dict()
    restored = ReplayBuffer(num_rows=2, capacity=24, obs_dim=1, act_dim=2)
    restored.load_state_dict(state)
    assert len(restored) == len(buffer) and restored.num_successful == buffer.num_successful
    for successful_only in (False, True):
        torch.manual_seed(6)
        a = buffer.sample(256, H, GAMMA, successful_only=successful_only)
        torch.manual_seed(6)
        b = restored.sample(256, H, GAMMA, successful_only=successful_only)
        for field in ("obs", "actions", "reward_sum", "bootstrap", "next_obs", "length"):
            assert torch.equal(getattr(a, field), getattr(b, field)), field
    # Writing continues identically after the restore (same slots, same episode bookkeeping).
    for buf in (buffer, restored):
        buf.add(torch.tensor([0]), torch.tensor([[7.0]]), torch.zeros(1, 2), torch.tensor([-1.0]),
                torch.tensor([True]), torch.tensor([False]), torch.tensor([[507.0]]), torch.tensor([True]))
    assert torch.equal(buffer.success, restored.success) and torch.equal(buffer.count, restored.count)
    with pytest.raises(OGPOError):
        ReplayBuffer(num_rows=3, capacity=24, obs_dim=1, act_dim=2).load_state_dict(state)


def test_loading_a_ring_into_another_capacity_is_rejected():
    """A checkpoint stores slot = time % C_old; a buffer of another capacity must refuse it, not misread it."""
    buffer = ReplayBuffer(num_rows=1, capacity=8, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 11, None)  # times 0..10, ring wrapped: stored 3..10
    restored = ReplayBuffer(num_rows=1, capacity=16, obs_dim=1, act_dim=2)
    with pytest.raises(OGPOError, match="rows of 8 steps.*rows of 16"):
        restored.load_state_dict(buffer.state_dict())


def test_sample_obs_draws_only_stored_steps_after_wrapping():
    buffer = ReplayBuffer(num_rows=2, capacity=16, obs_dim=1, act_dim=2)
    rec = Recorder(buffer)
    rec.episode(0, 11, "terminated")  # row 0 wraps its 8-slot ring: times 3..10 remain
    rec.episode(1, 5, None)
    torch.manual_seed(0)
    drawn = set(buffer.sample_obs(2000)[:, 0].tolist())
    assert drawn == {rec.code(0, t) for t in range(3, 11)} | {rec.code(1, t) for t in range(5)}


# ------------------------------------------------------------------------------ camera frames (image observations)

FRAME = (2, 4, 4, 3)  # [V cameras, Hi, Wi, RGB]


def frame_of_id(ids: torch.Tensor) -> torch.Tensor:
    """[k] integer ids -> [k, *FRAME] uint8 frames that encode them (low byte, high byte, then the camera index)."""
    frames = torch.zeros(len(ids), *FRAME, dtype=torch.uint8)
    frames[..., 0] = (ids % 256).to(torch.uint8)[:, None, None, None]
    frames[..., 1] = (ids // 256).to(torch.uint8)[:, None, None, None]
    frames[..., 2] = torch.arange(FRAME[0], dtype=torch.uint8)[None, :, None, None]
    return frames


def id_of_frame(frames: torch.Tensor) -> torch.Tensor:
    assert torch.equal(frames[..., 2], torch.arange(FRAME[0], dtype=torch.uint8)[None, :, None, None].expand_as(frames[..., 2]))
    return frames[:, 0, 0, 0, 0].long() + 256 * frames[:, 0, 0, 0, 1].long()


def fill_with_frames(buffer: ReplayBuffer, lengths: list[int], seed: int = 0, fault_every: int = 0) -> None:
    """Episodes of the given lengths in every row; each observation's id is its obs value and its frame's code.
    Even-numbered episodes succeed; every `fault_every`-th episode is cut by `close_episodes` instead."""
    gen = torch.Generator().manual_seed(seed)
    rows = torch.arange(buffer.num_rows)
    next_id = 1 + rows * 10_000
    for episode, length in enumerate(lengths):
        for t in range(length):
            ids, next_ids = next_id.clone(), next_id + 1
            ended = t == length - 1
            faulted = ended and fault_every and episode % fault_every == 0
            done = torch.full((len(rows),), bool(ended and not faulted))
            buffer.add(rows, ids[:, None].float(), torch.randn(len(rows), 1, generator=gen), torch.zeros(len(rows)),
                       done, torch.zeros(len(rows), dtype=torch.bool), next_ids[:, None].float(),
                       torch.full((len(rows),), episode % 2 == 0), frame_of_id(ids), frame_of_id(next_ids))
            next_id = next_ids
        if faulted:
            buffer.close_episodes(rows)
        next_id = next_id + 1  # the next episode's reset observation is a new id


@pytest.mark.parametrize("lengths", [[7, 30, 3, 25, 1, 40] * 4, [3] * 60], ids=["mixed", "short"])
def test_frames_are_stored_once_and_always_match_their_observations(lengths):
    buffer = ReplayBuffer(3, 3 * 64, 1, 1, frame_shape=FRAME)  # rings wrap: ~300 steps per row into 64 slots
    fill_with_frames(buffer, lengths, fault_every=3)
    for horizon in (1, 4):
        batch = buffer.sample(512, horizon, 0.9)
        assert batch.images.dtype == torch.uint8 and batch.images.shape == (512, *FRAME)
        assert torch.equal(id_of_frame(batch.images), batch.obs[:, 0].long())  # the frame of s_t
        assert torch.equal(id_of_frame(batch.next_images), batch.next_obs[:, 0].long())  # and of s_{t+L}
    obs, images = buffer.sample_states(256)
    assert torch.equal(id_of_frame(images), obs[:, 0].long())
    if lengths[0] == 3:  # 3-step episodes take 4 frames a step's 3: the frame ring wraps before the step ring
        assert len(buffer) < 3 * 64 and int(buffer.count.min()) > 64
    success = buffer.sample(256, 2, 0.9, successful_only=True)  # flags of steps that lost their frames are cleared
    assert torch.equal(id_of_frame(success.images), success.obs[:, 0].long())
    assert torch.equal(id_of_frame(success.next_images), success.next_obs[:, 0].long())


def test_a_stored_transition_costs_at_most_1_05x_its_frame_bytes():
    capacity, rows = 10_000, 4
    buffer = ReplayBuffer(rows, capacity, 9, 7, frame_shape=(1, 96, 96, 3))
    frame_bytes = 96 * 96 * 3
    stored_frame_bytes = buffer.frames.frames.numel() * buffer.frames.frames.element_size() / capacity
    assert stored_frame_bytes <= 1.05 * frame_bytes + frame_bytes * rows / capacity  # one frame of rounding per row
    assert buffer.frames.frames.dtype == torch.uint8 and buffer.obs.dtype == torch.float32  # no float image copy


def test_frames_survive_a_state_dict_round_trip():
    buffer = ReplayBuffer(2, 2 * 32, 1, 1, frame_shape=FRAME)
    fill_with_frames(buffer, [5, 9, 12, 4, 8])
    again = ReplayBuffer(2, 2 * 32, 1, 1, frame_shape=FRAME)
    again.load_state_dict(buffer.state_dict())
    torch.manual_seed(3)
    first = buffer.sample(128, 3, 0.9)
    torch.manual_seed(3)
    second = again.sample(128, 3, 0.9)
    assert torch.equal(first.images, second.images) and torch.equal(first.next_images, second.next_images)
    with pytest.raises(OGPOError, match="holds no camera frames"):
        again.load_state_dict(ReplayBuffer(2, 2 * 32, 1, 1).state_dict())
    with pytest.raises(OGPOError, match="pass images and next_images"):
        again.add(torch.tensor([0]), torch.zeros(1, 1), torch.zeros(1, 1), torch.zeros(1), torch.tensor([False]),
                  torch.tensor([False]), torch.zeros(1, 1), torch.tensor([False]))
