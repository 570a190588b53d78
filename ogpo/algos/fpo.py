r"""FPO extraction: OGPO+ with Flow Policy Optimization's likelihood-free ratio in the clipped surrogate.

The paper compares it as an alternative extraction with the critic fixed (ogpo-paper.txt l. 219-222: "PPO-style
extraction is consistently strongest"). FPO (McAllister et al., "Flow Matching Policy Gradients") replaces the
intractable action likelihood ratio by the difference of conditional flow-matching (CFM) losses on the same
Monte-Carlo draws (t_n, eps_n) for the new and the old policy:

    l_theta(s, a; t, eps) = |v_theta(t*a + (1-t)*eps, t | s) - (a - eps)|^2          (summed over the D dims)
    r_n = exp(clip(clip(l_old, 0, c) - clip(l_theta, 0, c), -d, d))                   per draw (FPO++, default)
    r   = exp(clip(mean_n [clip(l_old, 0, c) - clip(l_theta, 0, c)], -d, d))          `fpo.per_sample false`

with c = `fpo.loss_clamp`, d = `fpo.diff_clamp` (reference defaults 4 and 5; REFERENCE.md section 4: "ratio
from differences of conditional flow-matching losses over 16 Monte-Carlo (t, eps) draws, clamped"). A lower
CFM loss than the old policy's means higher likelihood, so r > 1. The PPO clipped surrogate (`ppo_clip_loss`,
`actor.clip_eps`) is then taken with OGPO's group-mean advantages of each sampled action, each per-draw ratio
clipped on its own. The old policy is the EMA target that sampled the actions, as in OGPO, so r = 1 exactly
before the first update. `fpo.huber_delta > 0` swaps the squared error for the reference FPO++ scripts' Huber
variant (2*delta*|e| - delta^2 beyond delta).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ogpo.algos.awr import (
    draw_flow_matching_noise,
    flow_matching_residual,
    require_flow,
    scored_group,
)
from ogpo.algos.ogpo import OGPO, ppo_clip_loss


def cfm_loss(residual: Tensor, huber_delta: float = 0.0) -> Tensor:
    """Per-draw CFM loss from residuals [..., D]: the squared norm (or the Huber analogue) over the last dim."""
    if huber_delta > 0:
        err = residual.abs()
        per_dim = torch.where(err <= huber_delta, err.square(), 2 * huber_delta * err - huber_delta**2)
    else:
        per_dim = residual.square()
    return per_dim.sum(-1)


def fpo_log_ratio(loss_new: Tensor, loss_old: Tensor, loss_clamp: float = 4.0, diff_clamp: float = 5.0,
                  per_sample: bool = True) -> Tensor:
    """log r = clamped (L_old - L_new) from CFM losses [N, ...] of the same N draws for the new and old policy.

    Each loss is clipped to [0, loss_clamp] (<= 0 disables), the difference to +-diff_clamp; per_sample keeps one
    ratio per draw [N, ...], otherwise the difference is averaged over the draws first [...].
    """
    if loss_clamp > 0:
        loss_new, loss_old = loss_new.clamp(0.0, loss_clamp), loss_old.clamp(0.0, loss_clamp)
    diff = loss_old.detach() - loss_new
    if not per_sample:
        diff = diff.mean(0)
    return diff.clamp(-diff_clamp, diff_clamp)


class FPO(OGPO):
    """OGPO(+) whose actor step is PPO on FPO's CFM-loss ratio instead of the denoising-chain ratio."""

    name = "fpo"

    def __init__(self, policy, cfg, device="cpu"):
        require_flow(policy, self.name)
        super().__init__(policy, cfg, device)

    def extraction_loss(self, obs: Tensor, frames: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """OGPO's extraction signature; fpo learns from state vectors only (its registry entry): frames are None."""
        f = self.cfg.fpo
        actions, adv, stats = scored_group(self, obs, f.sample_mode)
        t, noise = draw_flow_matching_noise(actions, f.num_samples)  # the same draws for new and old
        with torch.no_grad():
            loss_old = cfm_loss(flow_matching_residual(self.policy_target, obs, actions, t, noise), f.huber_delta)
        loss_new = cfm_loss(flow_matching_residual(self.policy, obs, actions, t, noise), f.huber_delta)  # [N, B, G]
        log_ratio = fpo_log_ratio(loss_new, loss_old, f.loss_clamp, f.diff_clamp, f.per_sample)
        loss, ratio, clipped = ppo_clip_loss(log_ratio, torch.zeros_like(log_ratio), adv.expand_as(log_ratio),
                                             self.cfg.actor.clip_eps)
        stats.update({"actor/ratio_dev": (ratio.detach() - 1).abs().mean(), "actor/clip_frac": clipped,
                      "fpo/cfm_loss_old": loss_old.mean(), "fpo/cfm_loss_new": loss_new.detach().mean()})
        return loss, stats
