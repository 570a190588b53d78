"""EXPO (Dong et al.): an expressive base GCP kept trained by BC, plus a light edit policy.

- Base GCP: flow-matching loss on replay chunks (all data), the shared actor schedule and EMA (`policy_target`).
- Edit policy: tanh-Gaussian on (s, a_base) whose output, times beta = `expo.edit_scale`, is added to a_base and
  clipped to [-1, 1]. Trained SAC-style to maximise Q(s, clip(a + beta*e)) - alpha * log pi(e|s, a) on replay
  chunks a (as EXPO's code), Q aggregated over all online heads by `critic.target_aggregation` (EXPO: mean),
  alpha auto-tuned towards `expo.target_entropy` * D (RLPD/EXPO: -D/2, here of the unscaled edit).
- On-the-fly selection: sample `expo.num_samples` base chunks and edit each of them once, then take the argmax
  of Q over the 2N candidates, Q = min over `expo.num_min_qs` randomly drawn target heads (EXPO: 2 of 10).
  Acting samples the base from the EMA policy; TD targets from the current one and evaluate the chosen next
  chunk on a freshly drawn head subset (both as EXPO's code); no entropy backup (EXPO's scripts).

EXPO runs 20 critic updates per env step with one actor/edit update after them (`--train.utd 20
--train.actor_update_every 20`); the edit policy has the critic's width and depth. The paper's verdict: a
bounded residual can expand the support only in a limited manner, so EXPO reaches at most the nearby mode;
it is strong where small corrections suffice (dense, dexterous Adroit).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ogpo.algos.sac import OffPolicyBaseline, SACTrainer, TanhGaussian, ensemble_value, select_heads
from ogpo.buffers import ReplayBuffer
from ogpo.critics import aggregate, pick, score_candidates
from ogpo.policies import GenerativePolicy


class EXPO(OffPolicyBaseline):
    name = "expo"

    def __init__(self, policy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        e, c = cfg.expo, cfg.critic
        dim = policy.chunk_dim
        self.edit_policy = TanhGaussian(policy.obs_dim + dim, dim, c.hidden_dim, c.num_layers, e.edit_scale,
                                        e.init_temperature).to(self.device)
        self.sac = SACTrainer(self.edit_policy, e.sac_lr, e.target_entropy * dim)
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
    def select(self, obs: Tensor, candidates: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Argmax over candidates [B, N, D] of the target critic's value (random-head min)."""
        q = ensemble_value(score_candidates(self.critic_target, obs, candidates), self.cfg.expo.num_min_qs,
                           self.cfg.critic.target_aggregation, generator)  # [B, N]
        return pick(candidates, q.argmax(-1))

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        """Best of base and edited samples; `ode` samples the base by ODE and takes the edit policy's mode."""
        return self.select(obs, self.candidates(self.policy_target, obs, mode, generator), generator)

    def target_next_q(self, next_obs: Tensor) -> tuple[Tensor, str]:
        c = self.cfg.critic
        actions = self.select(next_obs, self.candidates(self.policy, next_obs, c.target_sample_mode))
        return select_heads(self.critic_target(next_obs, actions), self.cfg.expo.num_min_qs, c.target_aggregation)

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        a, c = self.cfg.actor, self.cfg.critic
        batch = replay.sample(a.bc_batch_size, self.policy.horizon, c.discount)
        bc = self.policy.bc_loss(batch.obs, batch.actions)
        stats = {"actor/bc_loss": bc.detach(), "actor/grad_norm": self.actor_step(bc).detach(),
                 "actor/lr": torch.tensor(self.actor_opt.param_groups[0]["lr"])}
        obs, base = batch.obs, batch.actions
        x = torch.cat([obs, base], -1)
        stats.update(self.sac.update(x, lambda delta: aggregate(
            self.critic(obs, (base + delta).clamp(-1.0, 1.0)), c.target_aggregation)))
        return stats
