"""OGPO, OGPO+ and OGPO+CA: PPO inside the denoising MDP with the target critic as the terminal reward.

Per actor update: draw N_batch replay states, roll N_group SDE chains per state from the old (EMA) policy,
score each final action with the target critic ensemble, subtract the group mean (Monte-Carlo baseline), and
take one clipped-surrogate step on the chain ratio. Latents are data and the critic is only evaluated, so no
gradient flows through the chain or into the critic. OGPO+ adds lambda_BC times the flow-matching loss on
success-buffer transitions; OGPO+CA uses sign-consensus advantages across the ensemble.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ogpo.algos.base import Algorithm
from ogpo.buffers import ReplayBuffer
from ogpo.critics import aggregate, score_candidates


def conservative_advantage(per_head: Tensor) -> Tensor:
    """Sign consensus over heads: per_head [M, ...] -> [...].

    min_m A_m where every head is positive, max_m A_m where every head is negative, 0 where they disagree.
    """
    low, high = per_head.min(0).values, per_head.max(0).values
    return torch.where(low > 0, low, torch.where(high < 0, high, torch.zeros_like(low)))


def group_advantages(q: Tensor, advantage: str = "vanilla", aggregation: str = "mean",
                     drop_negative: bool = False, group_std_norm: bool = False) -> Tensor:
    """Advantages [B, G] from critic scores q [M, B, G] against each state's group mean."""
    if advantage == "vanilla":
        q_agg = aggregate(q, aggregation)
        adv = q_agg - q_agg.mean(-1, keepdim=True)
    elif advantage == "conservative":
        adv = conservative_advantage(q - q.mean(-1, keepdim=True))
    else:
        raise ValueError(f"unknown advantage {advantage!r}")
    if group_std_norm:
        adv = adv / (adv.std(-1, keepdim=True) + 1e-6)
    if drop_negative:
        adv = adv.clamp(min=0.0)
    return adv


def ppo_clip_loss(log_prob: Tensor, old_log_prob: Tensor, adv: Tensor, clip_eps: float) -> tuple[Tensor, Tensor, Tensor]:
    """Negative clipped surrogate averaged over all chains; also returns the ratio and the clipped fraction."""
    ratio = (log_prob - old_log_prob).exp()
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv)
    clipped = ((ratio - 1).abs() > clip_eps).float().mean()
    return -surrogate.mean(), ratio, clipped


class OGPO(Algorithm):
    name = "ogpo"
    compiled_losses = ("td_loss", "extraction_loss")

    def score_chains(self, obs: Tensor, actions: Tensor, frames: Tensor | None = None) -> Tensor:
        """Target-critic scores q [M, B, G] of final actions [B, G, D] for obs [B, O], in one ensemble call."""
        with torch.no_grad():
            return score_candidates(self.critic_target, obs, actions, frames)

    def advantages(self, q: Tensor) -> Tensor:
        """Advantages [B, G] of the chains from their target-critic scores q [M, B, G] (`actor.advantage`, with the
        ablation switches); `ogpo_rank.py` replaces this alone."""
        a = self.cfg.actor
        return group_advantages(q, a.advantage, self.cfg.critic.target_aggregation, a.drop_negative, a.group_std_norm)

    def extraction_loss(self, obs: Tensor, frames: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """The actor loss at replay states obs [B, O] (image tasks: their augmented frames) and its statistics; the
        other extractions (awr, fpo, bptt) replace this."""
        a, c = self.cfg.actor, self.cfg.critic
        chain = self.policy_target.sample_chain(obs, a.group_size, "sde", frames=frames)
        q = self.score_chains(obs, chain.actions, frames)  # [M, B, G]
        adv = self.advantages(q)
        stats = {"actor/adv_abs": adv.abs().mean(), "actor/adv_nonzero": (adv != 0).float().mean(),
                 "actor/q_group_std": aggregate(q, c.target_aggregation).std(-1).mean()}
        if a.extraction == "best_of_n":
            best = aggregate(q, c.target_aggregation).argmax(-1)  # [B]
            return self.policy.bc_loss(obs, chain.actions[torch.arange(len(obs)), best], frames), stats
        log_prob = self.policy.chain_log_prob(obs, chain.latents, frames)
        loss, ratio, clipped = ppo_clip_loss(log_prob, chain.log_prob, adv, a.clip_eps)
        stats.update({"actor/ratio_dev": (ratio.detach() - 1).abs().mean(), "actor/clip_frac": clipped})
        return loss, stats

    def success_bc_loss(self, replay: ReplayBuffer) -> Tensor:
        """OGPO+ cloning term on success-buffer chunks (replay chunks until the success buffer is ready)."""
        a = self.cfg.actor
        batch = replay.sample(a.bc_batch_size, self.policy.horizon, self.cfg.critic.discount,
                              successful_only=self.success_ready(replay))
        return self.policy.bc_loss(batch.obs, batch.actions, self.augment(batch.images))

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        a = self.cfg.actor
        obs, frames = replay.sample_states(a.num_states)
        loss, stats = self.extraction_loss(obs, self.augment(frames))
        stats["actor/extraction_loss"] = loss.detach()
        if a.bc_weight > 0:
            bc = self.success_bc_loss(replay)
            stats["actor/bc_loss"] = bc.detach()
            loss = loss + a.bc_weight * bc
        stats["actor/grad_norm"] = self.actor_step(loss).detach()
        stats["actor/lr"] = torch.tensor(self.actor_opt.param_groups[0]["lr"])
        return stats
