"""QC (Q-chunking, Li et al.), best-of-N variant: an action-chunked critic ensemble trained by TD, and a flow BC
actor trained by the flow-matching loss on replay chunks (all data, no filtering). The policy is never trained
on Q: acting and the TD targets take the best of `qc.best_of_n` actor samples ranked by Q.

Following QC's code (`actor_type="best-of-n"`): candidates come from the current BC actor (QC keeps no actor
EMA) and are ranked by the *online* critic, aggregated over heads by `critic.target_aggregation` (QC: mean of
2); the TD target then evaluates the chosen next chunk with the *target* critic. REFERENCE defaults: N = 32,
tau 0.005, lr 3e-4 for actor and critics. The paper's verdict: supervised extraction of the best sample cannot
learn new behaviour; it concentrates on one mode and plateaus at partial success.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ogpo.algos.sac import OffPolicyBaseline
from ogpo.buffers import ReplayBuffer
from ogpo.critics import aggregate, pick, score_candidates


class QC(OffPolicyBaseline):
    name = "qc"

    @torch.no_grad()
    def best_of_n(self, obs: Tensor, mode: str, critic: nn.Module, generator: torch.Generator | None = None) -> Tensor:
        """The highest-Q of `qc.best_of_n` actor samples per observation: obs [B, O] -> [B, D]."""
        candidates = self.policy.sample_chain(obs, self.cfg.qc.best_of_n, mode, generator, with_log_prob=False).actions
        q = aggregate(score_candidates(critic, obs, candidates), self.cfg.critic.target_aggregation)  # [B, N]
        return pick(candidates, q.argmax(-1))

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        return self.best_of_n(obs, mode, self.critic, generator)

    def target_next_q(self, next_obs: Tensor) -> tuple[Tensor, str]:
        actions = self.best_of_n(next_obs, self.cfg.critic.target_sample_mode, self.critic)
        return self.critic_target(next_obs, actions), self.cfg.critic.target_aggregation

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        a = self.cfg.actor
        batch = replay.sample(a.bc_batch_size, self.policy.horizon, self.cfg.critic.discount)
        loss = self.policy.bc_loss(batch.obs, batch.actions)
        grad_norm = self.actor_step(loss)
        return {"actor/bc_loss": loss.detach(), "actor/grad_norm": grad_norm.detach(),
                "actor/lr": torch.tensor(self.actor_opt.param_groups[0]["lr"])}
