"""Cal-QL on the shared core: a calibrated-conservative critic recipe under OGPO's policy extraction.

Cal-QL (Nakamoto et al., "Cal-QL: Calibrated Offline RL Pre-Training for Efficient Online Fine-Tuning",
NeurIPS 2023, arXiv 2303.05479; reference code github.com/nakamotoo/Cal-QL, `JaxCQL/conservative_sac.py`) is
CQL whose regulariser cannot push the Q-values of the learnt policy's actions below the value of the
behaviour (data) policy, estimated by the Monte-Carlo return-to-go of the data trajectory:

    L(Q) = TD(Q) + alpha * E_{s ~ D} [ T * log sum_j exp(Qcal(s, a_j) / T) - Q(s, a_data) ]

where the a_j are n uniform-random chunks, n chunks from pi(.|s) and n from pi(.|s') (all scored at s, as in
the reference code), the data chunk itself, and Qcal(s, a) = max(Q(s, a), V_mc(s)) for the policy chunks
(the calibration; random and data chunks are not bounded). pi is the EMA (acting) policy, sampled by SDE
chains without gradient; the regulariser's gradient flows into the critic only. This is the reference code's
`cql_importance_sample=False` form (its Kitchen setting): a GCP has no tractable marginal density to importance
weight the policy samples with. There is no Lagrange multiplier (`cql_lagrange=False`, the default there).

Here the actor is the clip-BC GCP and its extraction is OGPO's (vanilla advantages), so OGPO+CA differs from
this method in the critic recipe and the advantage only. The recipe:

- offline: `calql.critic_pretrain_steps` updates of the objective above on the demonstrations alone
  (`train/critic_pretrain.py`), before the first evaluation; the actor is not changed offline;
- online: the same regularised objective, with `calql.mixing_ratio` (Cal-QL: 0.5) of every critic batch
  drawn from the demonstrations kept in the replay buffer (`train.demos_in_buffer`) and the rest from online
  data (split with the success buffer as in OGPO+ when `actor.critic_on_success`).

Chunked critic: Q(s_t, a_{t:t+H}) is trained towards sum_{j<L} gamma^j r_{t+j} + gamma^L Q(s_{t+L}, .), i.e.
per-step discounting, so its calibration bound is the per-step-discounted return-to-go from t (`mc_returns`).
Online steps get their bound when their episode ends; steps of episodes still running are not bounded yet
(plain CQL on those few samples), since their return is not known.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.algos.base import check_finite, concat_batches
from ogpo.algos.ogpo import OGPO
from ogpo.buffers import ReplayBuffer, SequenceBatch
from ogpo.critics import critic_loss, ema_update, td_target


def mc_returns(rewards: np.ndarray, episode_ends: np.ndarray, terminal: np.ndarray, gamma: float) -> np.ndarray:
    """Per-step discounted return-to-go [N] of flat per-step rewards [N] split into episodes by exclusive ends [E].

    G_t = sum_{k=t}^{T-1} gamma^(k-t) r_k + gamma^(T-t) * tail, with tail = 0 when the episode terminated
    (terminal[e]) and tail = r_{T-1} / (1 - gamma) when it was truncated: the last reward is taken to go on
    forever (tail 0 if gamma >= 1), so a failed sparse -1 episode gets -1/(1-gamma) at every step and a
    truncated end is not mistaken for an absorbing state. This is Cal-QL's `calc_return_to_go` (its
    r_neg/(1-gamma) rule for all-negative sparse trajectories, its infinite-horizon rule for Kitchen) in one
    formula.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    ends, terminal = np.asarray(episode_ends, dtype=np.int64), np.asarray(terminal, dtype=bool)
    if len(ends) != len(terminal) or (len(ends) and ends[-1] != len(rewards)):
        raise OGPOError(f"{len(ends)} episode ends and {len(terminal)} terminal flags for {len(rewards)} rewards")
    out = np.empty_like(rewards)
    start = 0
    for end, term in zip(ends.tolist(), terminal.tolist()):
        running = 0.0 if term or gamma >= 1 else rewards[end - 1] / (1.0 - gamma)  # the tail, V(s_T)
        for t in range(end - 1, start - 1, -1):
            running = rewards[t] + gamma * running
            out[t] = running
        start = end
    return out.astype(np.float32)


def calql_penalty(q_data: Tensor, q_random: Tensor, q_policy: Tensor, lower_bound: Tensor | None, alpha: float,
                  temperature: float = 1.0) -> Tensor:
    """Cal-QL regulariser, summed over heads like `critic_loss`.

    q_data [M, B] = Q_m(s, a_data); q_random [M, B, n] on uniform chunks; q_policy [M, B, k] on policy chunks;
    lower_bound [B] = V_mc(s) (-inf where unknown), or None for plain CQL. Returns
    alpha * sum_m mean_b [ T * logsumexp_j(cat(q_random, q_data, max(q_policy, V_mc)) / T) - q_data ].
    """
    if lower_bound is not None:
        q_policy = torch.maximum(q_policy, lower_bound[None, :, None])
    cat = torch.cat([q_random, q_data[..., None], q_policy], dim=-1)
    ood = temperature * torch.logsumexp(cat / temperature, dim=-1)  # [M, B]
    return alpha * (ood - q_data).mean(-1).sum()


class CalibratedReplayBuffer(ReplayBuffer):
    """A ReplayBuffer that also stores every step's Monte-Carlo return-to-go once its episode has ended, and can
    sample from a subset of its rows (Cal-QL mixes demonstration and online rows in fixed proportions)."""

    _STATE = ReplayBuffer._STATE + ("mc_return", "mc_known")

    def __init__(self, num_rows: int, capacity: int, obs_dim: int, act_dim: int, gamma: float,
                 device: torch.device | str = "cpu"):
        super().__init__(num_rows, capacity, obs_dim, act_dim, device)
        self.gamma = gamma
        shape = (self.num_rows, self.row_capacity)
        self.mc_return = torch.zeros(shape, device=self.device)
        self.mc_known = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self._rows: Tensor | None = None  # row filter of the sample in progress
        self.last_starts: tuple[Tensor, Tensor] | None = None

    def add(self, rows: Tensor, obs: Tensor, actions: Tensor, rewards: Tensor, terminated: Tensor,
            truncated: Tensor, next_obs: Tensor, success: Tensor) -> None:
        begin = self.episode_start[rows].clone()  # the base class moves it past episodes that end here
        self.mc_known[rows, self.count[rows] % self.row_capacity] = False
        super().add(rows, obs, actions, rewards, terminated, truncated, next_obs, success)
        done = (terminated | truncated).to(self.device)
        for row, first in zip(rows[done].tolist(), begin[done].tolist()):
            end = int(self.count[row])
            slots = torch.arange(max(first, end - self.row_capacity), end, device=self.device) % self.row_capacity
            g = mc_returns(self.rewards[row, slots].cpu().numpy(), np.array([len(slots)]),
                           np.array([bool(self.terminated[row, slots[-1]])]), self.gamma)
            self.mc_return[row, slots] = torch.as_tensor(g, device=self.device)
            self.mc_known[row, slots] = True

    def _sample_starts(self, batch_size: int, successful_only: bool) -> tuple[Tensor, Tensor]:
        if self._rows is None:
            row, time = super()._sample_starts(batch_size, successful_only)
        elif successful_only:
            row, slot = (self.success & self._rows[:, None]).nonzero(as_tuple=True)
            if len(row) == 0:
                raise OGPOError("the success buffer holds no step of the requested rows")
            pick = torch.randint(len(row), (batch_size,), device=self.device)
            row, slot = row[pick], slot[pick]
            newest = self.count[row] - 1
            time = newest - (newest - slot) % self.row_capacity
        else:
            stored = self.count.clamp(max=self.row_capacity) * self._rows
            if int(stored.sum()) == 0:
                raise OGPOError("the replay buffer holds no step of the requested rows")
            flat = torch.randint(int(stored.sum()), (batch_size,), device=self.device)
            cumulative = stored.cumsum(0)
            row = torch.searchsorted(cumulative, flat, right=True)
            oldest = self.count[row] - self.count[row].clamp(max=self.row_capacity)
            time = oldest + flat - (cumulative[row] - stored[row])
        self.last_starts = (row, time)
        return row, time

    def sample_calibrated(self, batch_size: int, horizon: int, gamma: float, successful_only: bool = False,
                          rows: Tensor | None = None) -> tuple[SequenceBatch, Tensor]:
        """H-step sequences as `sample`, from `rows` (bool [E]) only if given, and their start states' Monte-Carlo
        returns [B] (-inf where the episode has not ended yet)."""
        self._rows = rows
        try:
            batch = self.sample(batch_size, horizon, gamma, successful_only)
        finally:
            self._rows = None
        row, time = self.last_starts
        slot = time % self.row_capacity
        bound = torch.where(self.mc_known[row, slot], self.mc_return[row, slot],
                            torch.full_like(self.mc_return[row, slot], -torch.inf))
        return batch, bound

    def num_successful_in(self, rows: Tensor) -> int:
        return int((self.success & rows[:, None]).sum())


class CalQL(OGPO):
    """OGPO(+) extraction on a Cal-QL critic: offline calibrated-CQL pretraining, then the same objective online
    with the demonstrations mixed into every critic batch."""

    name = "calql"

    def __init__(self, policy, cfg, device: torch.device | str = "cpu"):
        super().__init__(policy, cfg, device)
        self.check_config()

    def check_config(self) -> None:
        if not self.cfg.train.demos_in_buffer:
            raise OGPOError("calql keeps the offline data in its critic batches (Cal-QL's mixing): set "
                            "train.demos_in_buffer true (the calql preset does)")
        if not 0.0 <= self.cfg.calql.mixing_ratio < 1.0:
            raise OGPOError(f"calql.mixing_ratio must be in [0, 1), got {self.cfg.calql.mixing_ratio}")

    def make_replay(self, num_rows: int, capacity: int, obs_dim: int, act_dim: int,
                    frame_shape: tuple[int, ...] | None = None) -> ReplayBuffer:
        """The online loop's replay buffer: one that knows each finished episode's Monte-Carlo returns."""
        return CalibratedReplayBuffer(num_rows, capacity, obs_dim, act_dim, self.cfg.critic.discount, self.device)

    def regularizer_q(self, obs: Tensor, next_obs: Tensor) -> tuple[Tensor, Tensor]:
        """Online-critic values (with autograd) of n uniform chunks [M, B, n] and of n EMA-policy chunks at s and n
        at s' [M, B, 2n], all scored at s."""
        n, (batch, dim) = self.cfg.calql.num_actions, (len(obs), self.policy.chunk_dim)
        with torch.no_grad():
            random = torch.rand(batch, n, dim, device=obs.device) * 2 - 1
            here = self.policy_target.sample_chain(obs, n, "sde", with_log_prob=False).actions
            there = self.policy_target.sample_chain(next_obs, n, "sde", with_log_prob=False).actions
            actions = torch.cat([random, here, there], dim=1).reshape(batch * 3 * n, dim)
        q = self.critic(obs.repeat_interleave(3 * n, 0), actions).view(-1, batch, 3 * n)
        return q[..., :n], q[..., n:]

    def regularized_critic_step(self, batch: SequenceBatch, lower_bound: Tensor) -> dict[str, Tensor]:
        """One step on TD + the Cal-QL regulariser; lower_bound [B] is V_mc of the batch's start states. The logged
        critic/loss is the TD part (comparable with the other methods), critic/cql_penalty the regulariser."""
        c, k = self.cfg.critic, self.cfg.calql
        with torch.no_grad():
            next_q, how = self.target_next_q(batch.next_obs)
            target = td_target(batch.reward_sum, batch.bootstrap, next_q, how)
        q = self.critic(batch.obs, batch.actions)  # [M, B]
        td = critic_loss(q, target)
        q_random, q_policy = self.regularizer_q(batch.obs, batch.next_obs)
        penalty = calql_penalty(q, q_random, q_policy, lower_bound if k.calibrated else None, k.alpha, k.temperature)
        loss = td + penalty
        check_finite("critic loss", loss)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        ema_update(self.critic_target, self.critic, c.tau)
        q_policy = q_policy.detach()
        return {"critic/loss": td.detach(), "critic/cql_penalty": penalty.detach(), "critic/q_mean": q.detach().mean(),
                "critic/q_policy": q_policy.mean(), "critic/q_random": q_random.detach().mean(),
                "critic/target_mean": target.mean(),
                "critic/bound_rate": (q_policy < lower_bound[None, :, None]).float().mean()}

    def pretrain_critic_update(self, demos: CalibratedReplayBuffer) -> dict[str, Tensor]:
        """One offline update on a batch of demonstration sequences only (counters untouched)."""
        c = self.cfg.critic
        return self.regularized_critic_step(*demos.sample_calibrated(c.batch_size, self.policy.horizon, c.discount))

    def sample_mixed_batch(self, replay: CalibratedReplayBuffer) -> tuple[SequenceBatch, Tensor]:
        """mixing_ratio of the batch from the demonstration row (the last one), the rest from the online rows, with
        half of that from the online success buffer when `actor.critic_on_success` (OGPO+) and it is ready
        (`actor.success_min_steps`); Cal-QL mixes success steps in as this half batch whatever `critic.success_batch`."""
        c, h = self.cfg.critic, self.policy.horizon
        offline = torch.zeros(replay.num_rows, dtype=torch.bool, device=replay.device)
        offline[-1] = True
        online = ~offline
        num_offline = round(c.batch_size * self.cfg.calql.mixing_ratio)
        num_online = c.batch_size - num_offline
        parts = [replay.sample_calibrated(num_offline, h, c.discount, rows=offline)] if num_offline else []
        ready = replay.num_successful_in(online) >= self.success_min_steps
        if self.cfg.actor.critic_on_success and ready and num_online > 1:
            half = num_online // 2
            parts += [replay.sample_calibrated(num_online - half, h, c.discount, rows=online),
                      replay.sample_calibrated(half, h, c.discount, successful_only=True, rows=online)]
        else:
            parts.append(replay.sample_calibrated(num_online, h, c.discount, rows=online))
        batch, bound = parts[0]
        for more, more_bound in parts[1:]:
            batch, bound = concat_batches(batch, more), torch.cat([bound, more_bound])
        return batch, bound

    def update_critic(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        metrics = self.regularized_critic_step(*self.sample_mixed_batch(replay))
        self.critic_updates += 1
        return metrics
