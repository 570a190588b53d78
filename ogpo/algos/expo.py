"""EXPO (Dong et al.): an expressive base GCP kept trained by BC, plus a light edit policy.

- Base GCP: flow-matching loss on replay chunks (all data), with its EMA (`policy_target`).
- Edit policy: tanh-Gaussian on (s, a_base) whose output, times beta = `expo.edit_scale`, is added to a_base and
  clipped to [-1, 1]. Trained SAC-style to maximise Q(s, clip(a + beta*e)) - alpha * log pi(e|s, a), alpha
  auto-tuned towards `expo.target_entropy` * D.
- On-the-fly selection: sample `expo.num_samples` base chunks and edit each of them once, then take the argmax
  of Q over the 2N candidates, Q = min over `expo.num_min_qs` randomly drawn target heads (EXPO: 2 of 10).
  Acting samples the base from the EMA policy, as do the TD targets, which evaluate the chosen next chunk on a
  freshly drawn head subset; no entropy backup.

As the authors ran it (OGPO_public `ogpo/agents/expo.py`, `scripts/expo/*.sh`), each a switch:
- full updates: every update is critic, edit, temperature and base BC (`train.actor_update_every 1`), 4 per env
  step, 20 on square (`train.utd`; the cpu preset runs 1);
- the edit policy trains on the EMA base policy's samples at replay states (`expo.edit_inputs base_samples`;
  ogpo used replay chunks) and maximises the min over 2 random online heads (`expo.edit_heads`; ogpo used the
  mean over all);
- its temperature targets -D/2 on the log-probs of the *scaled* edit (`expo.entropy_of scaled`). With beta 0.05
  those are 3.0 nats per dimension above the unit edit's, so the target is out of reach and alpha keeps growing:
  the edit is pushed towards maximal entropy within its bound. `unit` puts the target on tanh(u) instead;
- evaluation scores the EMA base GCP alone (`expo.evaluate base`, the evaluation their code logs);
  `eval_acting/*` scores base-and-edit selection as it acts;
- their TD target discounts a chunk by gamma once although its reward is the H-step discounted sum
  (`expo.chunk_discount per_chunk`); ogpo's cpu preset uses gamma^H.
The paper's verdict: a bounded residual can expand the support only in a limited manner, so EXPO reaches at most
the nearby mode; it is strong where small corrections suffice (dense, dexterous Adroit).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ogpo.algos.sac import OffPolicyBaseline, SACTrainer, TanhGaussian, ensemble_value, select_heads
from ogpo.buffers import ReplayBuffer, SequenceBatch
from ogpo.critics import pick, score_candidates
from ogpo.policies import GenerativePolicy


class EXPO(OffPolicyBaseline):
    name = "expo"

    def __init__(self, policy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        e, c = cfg.expo, cfg.critic
        dim = policy.chunk_dim
        self.edit_policy = TanhGaussian(policy.obs_dim + dim, dim, c.hidden_dim, c.num_layers, e.edit_scale,
                                        e.init_temperature).to(self.device)
        scaled = e.entropy_of == "scaled"  # log-probs of beta*tanh(u): those of tanh(u) minus D*log(beta)
        self.sac = SACTrainer(self.edit_policy, e.sac_lr, e.target_entropy * dim,
                              log_prob_shift=-dim * math.log(e.edit_scale) if scaled else 0.0)
        self.extra_modules["edit_policy"] = self.edit_policy
        self.extra_optimizers.update(self.sac.optimizers("edit_policy"))

    def edit(self, obs: Tensor, base: Tensor, deterministic: bool = False,
             generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """clip(a_base + beta * e, -1, 1) for obs [..., O], base [..., D]; also log pi(e|s, a)."""
        x = torch.cat([obs, base], -1)
        delta, log_prob = self.edit_policy(x.reshape(-1, x.shape[-1]), deterministic, generator)
        return (base + delta.view(base.shape)).clamp(-1.0, 1.0), log_prob.view(base.shape[:-1])

    @torch.no_grad()
    def candidates(self, policy: GenerativePolicy, obs: Tensor, mode: str,
                   generator: torch.Generator | None = None) -> Tensor:
        """`num_samples` base chunks and their edits: [B, 2N, D] (bases first)."""
        n = self.cfg.expo.num_samples
        base = policy.sample_chain(obs, n, mode, generator, with_log_prob=False).actions  # [B, N, D]
        edited, _ = self.edit(obs[:, None].expand(-1, n, -1), base, mode == "ode", generator)
        return torch.cat([base, edited], 1)

    @torch.no_grad()
    def select(self, obs: Tensor, candidates: Tensor,
               generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Argmax over candidates [B, N, D] of the target critic's value (random-head min): the chosen chunks
        [B, D] and every target head's value of them [M, B]. The TD target reads those values instead of scoring
        its chosen next chunks again: the same network on the same rows, so equal up to the kernels' rounding (bit
        for bit at the cpu preset's shapes and in tests/fixtures/regression.json)."""
        q = score_candidates(self.critic_target, obs, candidates)  # [M, B, N]
        best = ensemble_value(q, self.cfg.expo.num_min_qs, self.cfg.critic.target_aggregation, generator).argmax(-1)
        return pick(candidates, best), q[:, torch.arange(len(best), device=best.device), best]

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        """Best of base and edited samples; `ode` samples the base by ODE and takes the edit policy's mode."""
        return self.select(obs, self.candidates(self.policy_target, obs, mode, generator), generator)[0]

    def evaluation_policy(self):
        return self.policy_target if self.cfg.expo.evaluate == "base" else self

    def acting_modules(self) -> tuple[str, ...]:
        return ("policy_target", "critic_target", "edit_policy")  # EMA base, its edits, ranked by the target critic

    def target_next_q(self, next_obs: Tensor, next_frames: Tensor | None = None) -> tuple[Tensor, str]:
        c = self.cfg.critic
        _, next_q = self.select(next_obs, self.candidates(self.policy_target, next_obs, c.target_sample_mode))
        return select_heads(next_q, self.cfg.expo.num_min_qs, c.target_aggregation)  # a fresh head subset

    def bootstrap(self, batch: SequenceBatch) -> Tensor:
        if self.cfg.expo.chunk_discount == "per_step":
            return batch.bootstrap
        return self.cfg.critic.discount * (batch.bootstrap > 0).to(batch.bootstrap.dtype)  # gamma * (1 - terminal)

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        a, c, e = self.cfg.actor, self.cfg.critic, self.cfg.expo
        batch = replay.sample(a.bc_batch_size, self.policy.horizon, c.discount)
        obs = batch.obs
        # The edit policy's inputs are drawn before this step's base update, from the EMA base (as EXPO's code).
        if e.edit_inputs == "base_samples":
            with torch.no_grad():
                base = self.policy_target.sample(obs, c.target_sample_mode)
        else:
            base = batch.actions
        bc = self.policy.bc_loss(obs, batch.actions)
        stats = {"actor/bc_loss": bc.detach(), "actor/grad_norm": self.actor_step(bc).detach(),
                 "actor/lr": torch.tensor(self.actor_opt.param_groups[0]["lr"])}
        x = torch.cat([obs, base], -1)
        stats.update(self.sac.update(x, lambda delta: ensemble_value(
            self.critic(obs, (base + delta).clamp(-1.0, 1.0)), e.edit_heads, c.target_aggregation)))
        return stats
