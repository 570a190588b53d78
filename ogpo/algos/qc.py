"""QC (Q-chunking, Li et al.), best-of-N variant: an action-chunked critic ensemble trained by TD, and a flow BC
actor trained by the flow-matching loss. The policy is never trained on Q: acting and the TD targets take the best
of `qc.best_of_n` actor samples ranked by Q.

As the authors ran it (OGPO_public `ogpo/agents/qc.py`, `scripts/qc/*.sh`), each a switch:
- candidates are ODE samples of the current BC actor from fresh noise (`qc.candidate_mode`; QC keeps no actor
  EMA), ranked by the *online* critic's mean over heads (`critic.target_aggregation`); the TD target evaluates
  the chosen next chunk with the *target* critic, mean over all heads;
- the BC actor clones the success buffer once it holds bc_batch*UTD+H steps, else replay (`qc.clone success`,
  their square script; elsewhere, and in the QC paper, all replay);
- the critic is trained by TD on the demonstrations before going online (`qc.critic_pretrain_steps`; their code
  trains it jointly with BC, "so Q-values are meaningful"), so online training does not start from a random,
  optimistic critic;
- constant Adam at 3e-4, tau 0.005, 10 critics (its registry switches), N = 32 (square: 8, the task defaults);
- evaluation scores the plain ODE of the BC flow (`qc.evaluate bc`); `eval_acting/*` scores best-of-N.
The QC paper keeps the demonstrations in the buffer: `--train.demos_in_buffer true`. The paper's verdict:
supervised extraction of the best sample cannot learn new behaviour; it concentrates on one mode and plateaus.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ogpo.algos.sac import OffPolicyBaseline
from ogpo.buffers import ReplayBuffer
from ogpo.critics import aggregate, pick, score_candidates


class QC(OffPolicyBaseline):
    """Its offline phase is the shared `pretrain_critic_update` (TD on the demonstrations), for
    `qc.critic_pretrain_steps` updates (its registry entry)."""

    name = "qc"

    @torch.no_grad()
    def best_of_n(self, obs: Tensor, critic: nn.Module, generator: torch.Generator | None = None) -> Tensor:
        """The highest-Q of `qc.best_of_n` actor samples per observation: obs [B, O] -> [B, D]."""
        q_cfg = self.cfg.qc
        candidates = self.policy.sample_chain(obs, q_cfg.best_of_n, q_cfg.candidate_mode, generator,
                                              with_log_prob=False).actions  # [B, N, D]
        q = aggregate(score_candidates(critic, obs, candidates), self.cfg.critic.target_aggregation)  # [B, N]
        return pick(candidates, q.argmax(-1))

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        return self.best_of_n(obs, self.critic, generator)

    def evaluation_policy(self):
        return self.policy if self.cfg.qc.evaluate == "bc" else self

    def acting_modules(self) -> tuple[str, ...]:
        return ("policy", "critic")  # best-of-N of the BC actor under the online critic; evaluation: that actor

    def target_next_q(self, next_obs: Tensor, next_frames: Tensor | None = None) -> tuple[Tensor, str]:
        actions = self.best_of_n(next_obs, self.critic)
        return self.critic_target(next_obs, actions), self.cfg.critic.target_aggregation

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        a = self.cfg.actor
        from_success = self.cfg.qc.clone == "success" and self.success_ready(replay)
        batch = replay.sample(a.bc_batch_size, self.policy.horizon, self.cfg.critic.discount,
                              successful_only=from_success)
        loss = self.policy.bc_loss(batch.obs, batch.actions)
        grad_norm = self.actor_step(loss)
        return {"actor/bc_loss": loss.detach(), "actor/grad_norm": grad_norm.detach(),
                "actor/lr": torch.tensor(self.actor_opt.param_groups[0]["lr"]),
                "actor/bc_on_success": torch.tensor(float(from_success))}
