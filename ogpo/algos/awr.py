r"""AWR extraction: OGPO+ with advantage-weighted flow matching in place of the clipped chain-ratio surrogate.

The paper (ogpo-paper.txt l. 219) swaps only the extraction objective, keeping the off-policy critic fixed:
"Comparing PPO against advantage-weighted regression (AWR, with its asymmetric and positive-only variants) and
Flow Policy Optimization (FPO), PPO-style extraction is the most performant across tasks." The paper does not
write the variants out; the definitions below are those of the authors' public code (`compute_awr_cfm_loss`):

    symmetric:   w = min(exp(A / beta), w_max)                  up-weights A > 0, down-weights A < 0
    asymmetric:  w = min(exp(max(A, 0) / beta), w_max)          A <= 0 keeps the plain cloning weight 1
    positive:    w = min(exp(A / beta), w_max) * [A > 0]        A <= 0 is not cloned at all

Per actor update: for N_batch replay states draw N_group actions per state from the EMA (old) policy, score them
with the target critic ensemble and take OGPO's group-mean advantages A (`OGPO.advantages`, so
`actor.advantage`, `drop_negative` and `group_std_norm` apply unchanged). The loss is

    L_AWR = mean_ij w_ij * l_CFM(s_i, a_ij),   l_CFM(s, a) = E_{t~U(0,1), eps~N(0,I)} |v(x_t, t | s) - (a - eps)|^2 / D

with x_t = t*a + (1 - t)*eps (the path of `FlowPolicy.bc_loss`), l_CFM estimated from `awr.num_samples` draws
per action and the weights divided by their batch mean (`awr.normalize`, as the reference code does) so that
beta changes the relative weighting and not the step size. Weights are data: no gradient flows through them,
the critic or the sampled actions.

Why a per-sample loss from `policy.velocity` rather than `policy.bc_loss`: `bc_loss` returns the batch mean, so
weighting it per sample would need either a policy API change or a weighted resample (an unbiased but noisier
estimate whose zero-weight rows are still drawn with probability 0). The flow-matching residual is two lines on
top of `FlowPolicy.velocity`, uses exactly `bc_loss`'s path (a test checks they agree), gives deterministic
weights, and is needed by FPO anyway, so AWR and FPO take flow policies only.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.algos.ogpo import OGPO
from ogpo.critics import aggregate
from ogpo.policies import FlowPolicy, GenerativePolicy

AWR_VARIANTS = ("symmetric", "asymmetric", "positive")


def awr_weights(adv: Tensor, variant: str = "symmetric", beta: float = 1.0, max_weight: float = 20.0) -> Tensor:
    """Advantage weights (same shape as adv) of the three AWR variants, clamped at max_weight; no gradient."""
    if variant not in AWR_VARIANTS:
        raise ValueError(f"unknown AWR variant {variant!r}; choose one of {', '.join(AWR_VARIANTS)}")
    if beta <= 0:
        raise ValueError(f"AWR temperature beta must be positive, got {beta}")
    adv = adv.detach()
    exponent = adv.clamp(min=0.0) if variant == "asymmetric" else adv
    # exp(min(x, log w_max)) == min(exp(x), w_max) without overflowing to inf for large A / beta.
    weights = torch.exp((exponent / beta).clamp(max=math.log(max_weight)))
    if variant == "positive":
        weights = weights * (adv > 0).to(weights.dtype)
    return weights


def require_flow(policy: GenerativePolicy, method: str) -> FlowPolicy:
    if not isinstance(policy, FlowPolicy):
        raise OGPOError(f"--algo {method} needs a flow policy (it evaluates the conditional flow-matching loss "
                        f"per action); got {type(policy).__name__}")
    return policy


def flow_matching_residual(policy: FlowPolicy, obs: Tensor, actions: Tensor, t: Tensor, noise: Tensor) -> Tensor:
    """v(x_t, t | s) - (a - eps) at x_t = t*a + (1-t)*eps, the unreduced `FlowPolicy.bc_loss` integrand.

    obs [B, O], actions [B, G, D], t [N, B, G], noise [N, B, G, D] -> [N, B, G, D]; one batched network call
    (each state's obs term is computed once and broadcast over its N*G rows).
    """
    x_t = t[..., None] * actions + (1 - t[..., None]) * noise
    return policy.velocity(x_t, t, obs[:, None, :]) - (actions - noise)


def draw_flow_matching_noise(actions: Tensor, num_samples: int) -> tuple[Tensor, Tensor]:
    """Monte-Carlo draws t [N, B, G] ~ U(0, 1) and eps [N, B, G, D] ~ N(0, I) for actions [B, G, D]."""
    t = torch.rand((num_samples, *actions.shape[:-1]), device=actions.device, dtype=actions.dtype)
    return t, torch.randn((num_samples, *actions.shape), device=actions.device, dtype=actions.dtype)


def scored_group(algo: OGPO, obs: Tensor, mode: str) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """OGPO's sampling and scoring step: N_group EMA-policy actions per state [B, G, D], their group-mean
    advantages [B, G] under the target critic, and OGPO's advantage statistics."""
    a, c = algo.cfg.actor, algo.cfg.critic
    actions = algo.policy_target.sample_chain(obs, a.group_size, mode, with_log_prob=False).actions
    q = algo.score_chains(obs, actions)  # [M, B, G]
    adv = algo.advantages(q)
    stats = {"actor/adv_abs": adv.abs().mean(), "actor/adv_nonzero": (adv != 0).float().mean(),
             "actor/q_group_std": aggregate(q, c.target_aggregation).std(-1).mean()}
    return actions, adv, stats


class AWR(OGPO):
    """OGPO(+) whose actor step is advantage-weighted flow matching on its own sampled actions."""

    name = "awr"

    def __init__(self, policy, cfg, device="cpu"):
        require_flow(policy, self.name)
        super().__init__(policy, cfg, device)

    def extraction_loss(self, obs: Tensor, frames: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """OGPO's extraction signature; awr learns from state vectors only (its registry entry): frames are None."""
        w = self.cfg.awr
        actions, adv, stats = scored_group(self, obs, w.sample_mode)
        weights = awr_weights(adv, w.variant, w.beta, w.max_weight)
        stats.update({"awr/weight_mean": weights.mean(), "awr/weight_max": weights.max(),
                      "awr/weight_zero": (weights == 0).float().mean()})
        if w.normalize:
            weights = weights / (weights.mean() + 1e-8)
        t, noise = draw_flow_matching_noise(actions, w.num_samples)
        per_action = flow_matching_residual(self.policy, obs, actions, t, noise).square().mean((0, -1))  # [B, G]
        stats["awr/cfm_loss"] = per_action.detach().mean()
        return (weights * per_action).mean(), stats
