"""What the off-policy baselines (QC, DSRL, EXPO) share on top of `algos/base.py`.

- `OffPolicyBaseline`: the shared TD critic update with one overridable hook, `target_next_q`, that says which
  next action a' bootstraps the target (the base class always samples a' from the EMA actor), plus extra
  networks and optimisers registered once so checkpoints and resume cover them.
- Ranking candidate action chunks by Q: `select_heads` / `ensemble_value` (the REDQ-style min over a random
  subset of heads that DSRL's and EXPO's code use); `score_candidates` and `pick` live in `critics.py`.
- A tanh-Gaussian SAC head (`TanhGaussian`) with its auto-tuned entropy temperature, and `SACTrainer`, which
  takes one actor step and one temperature step (DSRL's noise policy, EXPO's edit policy).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ogpo.algos.base import Algorithm, check_finite
from ogpo.critics import aggregate
from ogpo.policies.base import gaussian_log_prob, mlp

# --------------------------------------------------------------------------------------------------------------
# Ranking candidates by Q


def select_heads(q: Tensor, num_min_qs: int, how: str, generator: torch.Generator | None = None) -> tuple[Tensor, str]:
    """Heads to aggregate and how: `num_min_qs` > 0 draws that many heads at random and takes their min (REDQ
    subset, as DSRL's and EXPO's code do; all heads when the ensemble is not larger); 0 keeps every head, `how`."""
    if num_min_qs <= 0:
        return q, how
    if num_min_qs >= q.shape[0]:
        return q, "min"
    device = generator.device if generator is not None else q.device
    heads = torch.randperm(q.shape[0], generator=generator, device=device)[:num_min_qs].to(q.device)
    return q[heads], "min"


def ensemble_value(q: Tensor, num_min_qs: int, how: str, generator: torch.Generator | None = None) -> Tensor:
    """q [M, ...] -> [...] by `select_heads`."""
    return aggregate(*select_heads(q, num_min_qs, how, generator))


# --------------------------------------------------------------------------------------------------------------
# SAC head


class TanhGaussian(nn.Module):
    """a = scale * tanh(u), u ~ N(mu(x), sigma(x)^2), plus the SAC temperature alpha = exp(log_alpha).

    `forward` returns the action and the log-density of the *unit* squashed action tanh(u) (Stable-Baselines3's
    convention, which DSRL runs on): scaling by a constant only shifts log-probs by D*log(scale), and leaving it
    out keeps a target entropy meaningful whatever the scale (EXPO's code subtracts D*log(beta), which for a
    small beta puts its -D/2 target out of reach, so its temperature never settles).
    """

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3 / RLPD

    def __init__(self, in_dim: int, out_dim: int, hidden_dim: int, num_layers: int, scale: float,
                 init_temperature: float):
        super().__init__()
        if scale <= 0 or init_temperature <= 0:
            raise ValueError(f"the action scale ({scale}) and the initial temperature ({init_temperature}) must be > 0")
        self.out_dim, self.scale = out_dim, scale
        self.net = mlp(in_dim, hidden_dim, num_layers, 2 * out_dim)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(init_temperature)))

    @property
    def alpha(self) -> Tensor:
        return self.log_alpha.exp()

    def actor_parameters(self) -> list[nn.Parameter]:
        return list(self.net.parameters())

    def forward(self, x: Tensor, deterministic: bool = False,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """x [B, in] -> action [B, out] in [-scale, scale] (reparameterised), log-prob [B] of tanh(u)."""
        mean, log_std = self.net(x).chunk(2, dim=-1)
        std = log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX).exp()
        u = mean if deterministic else mean + std * torch.randn(mean.shape, device=mean.device, generator=generator)
        # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2*(log 2 - u - softplus(-2u)), stable for large |u|
        log_prob = (gaussian_log_prob(u, mean, std) - 2 * (math.log(2.0) - u - F.softplus(-2 * u))).sum(-1)
        return self.scale * torch.tanh(u), log_prob


class SACTrainer:
    """One SAC actor step, max_pi E[Q(x, a) - alpha * log pi(a|x)], and one temperature step towards the target
    entropy (loss -log_alpha * (log pi + H_target), SB3), each with its own Adam."""

    def __init__(self, head: TanhGaussian, lr: float, target_entropy: float, log_prob_shift: float = 0.0,
                 grad_clip: float = 0.0):
        """`log_prob_shift` is added to the head's log-probs (of tanh(u)) in the temperature loss: -D*log(scale)
        targets the entropy of the scaled action instead (EXPO's code). `grad_clip` > 0 clips the actor's
        gradient norm (DSRL's code: 1)."""
        self.head, self.target_entropy, self.log_prob_shift = head, target_entropy, log_prob_shift
        self.grad_clip = grad_clip
        self.actor_opt = torch.optim.Adam(head.actor_parameters(), lr=lr, fused=True)
        self.temperature_opt = torch.optim.Adam([head.log_alpha], lr=lr)

    def update(self, x: Tensor, q_fn) -> dict[str, Tensor]:
        """x: head inputs [B, in]; q_fn: actions [B, out] -> Q [B], differentiable in the actions."""
        action, log_prob = self.head(x)
        alpha = self.head.alpha.detach()
        q = q_fn(action)
        actor_loss = (alpha * log_prob - q).mean()
        check_finite("SAC actor loss", actor_loss)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=self.head.actor_parameters())  # no gradient into the critic that scored it
        if self.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.head.actor_parameters(), self.grad_clip)
        self.actor_opt.step()
        temperature_loss = -(self.head.log_alpha * (log_prob.detach() + self.log_prob_shift + self.target_entropy)).mean()
        self.temperature_opt.zero_grad(set_to_none=True)
        temperature_loss.backward()
        self.temperature_opt.step()
        return {"sac/actor_loss": actor_loss.detach(), "sac/q": q.detach().mean(), "sac/entropy": -log_prob.detach().mean(),
                "sac/alpha": alpha, "sac/action_abs": action.detach().abs().mean()}

    def optimizers(self, prefix: str) -> dict[str, torch.optim.Optimizer]:
        return {f"{prefix}_opt": self.actor_opt, f"{prefix}_temperature_opt": self.temperature_opt}


# --------------------------------------------------------------------------------------------------------------
# The shared critic update with a next-action hook


class OffPolicyBaseline(Algorithm):
    """`Algorithm` with extra networks / optimisers that `modules()`, `state_dict()` and `load_state_dict()`
    include (register them in `extra_modules` and `extra_optimizers`); subclasses override `act` and the TD
    bootstrap `target_next_q`, and since they act through more than the EMA GCP, what they are evaluated by
    (`evaluation_policy`) and what acting reads (`acting_modules`)."""

    def __init__(self, policy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        self.extra_modules: dict[str, nn.Module] = {}
        self.extra_optimizers: dict[str, torch.optim.Optimizer] = {}

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), **self.extra_modules}

    def state_dict(self) -> dict:
        return {**super().state_dict(), **{k: opt.state_dict() for k, opt in self.extra_optimizers.items()}}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        for k, opt in self.extra_optimizers.items():
            opt.load_state_dict(state[k])
