"""Critic ensemble Q_m(s, a_chunk), m = 1..M, evaluated for all heads in one batched call, and its TD update.

Each head is a LayerNorm MLP; the M heads' weights are stacked so every layer is one batched matmul
(`torch.baddbmm`) over [M, N, in] -> [M, N, out]. There is no Python loop over heads.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ogpo.config import CriticConfig
from ogpo.policies.base import HiddenAutocast


class EnsembleLinear(nn.Module):
    def __init__(self, num_heads: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default init, per head
        self.weight = nn.Parameter(torch.empty(num_heads, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_heads, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:  # [M, N, in] -> [M, N, out]
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    def __init__(self, num_heads: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_heads, 1, dim))
        self.bias = nn.Parameter(torch.zeros(num_heads, 1, dim))

    def forward(self, x: Tensor) -> Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)


class CriticEnsemble(HiddenAutocast):
    """Q_m(s, a) for all M heads at once. An image task's critics see their own `encoder`'s features of (state,
    frames), computed once per state and shared by the heads; or the actor's encoder's features, without gradient
    (`read_features_of`); or the privileged full state (neither)."""

    def __init__(self, obs_dim: int, chunk_dim: int, cfg: CriticConfig, encoder: nn.Module | None = None,
                 features_dim: int | None = None):
        """`features_dim`: the size of the features `read_features_of` will give, in place of obs_dim."""
        super().__init__()
        self.num_heads = cfg.num_critics
        self.encoder = encoder
        self._features_of: list[nn.Module] = []  # the actor's encoder (not a submodule: its weights are the actor's)
        layers: list[nn.Module] = []
        in_dim = (encoder.out_dim if encoder is not None else features_dim or obs_dim) + chunk_dim
        for _ in range(cfg.num_layers):
            layers.append(EnsembleLinear(self.num_heads, in_dim, cfg.hidden_dim))
            if cfg.layer_norm:
                layers.append(EnsembleLayerNorm(self.num_heads, cfg.hidden_dim))
            layers.append(nn.SiLU())
            in_dim = cfg.hidden_dim
        layers.append(EnsembleLinear(self.num_heads, in_dim, 1))
        self.net = nn.Sequential(*layers)

    def read_features_of(self, encoder: nn.Module) -> None:
        """See states through `encoder`'s features (an actor's; `critic.obs shared`), which TD does not train."""
        self._features_of = [encoder]

    @property
    def reads_frames(self) -> bool:
        """Whether `condition` looks at frames (own or the actor's encoder); the privileged critic does not."""
        return self.encoder is not None or bool(self._features_of)

    def __deepcopy__(self, memo):
        """A copy (the target critic) leaves out the actor's encoder it reads; give it one by `read_features_of`."""
        copied = nn.Module.__new__(type(self))
        memo[id(self)] = copied
        copied.__dict__.update(copy.deepcopy({k: v for k, v in self.__dict__.items() if k != "_features_of"}, memo))
        copied._features_of = []
        return copied

    def condition(self, obs: Tensor, frames: Tensor | None = None) -> Tensor:
        """What the heads see of a state: obs [N, O] itself, or encoder features [N, E] of obs and frames."""
        if self.encoder is not None:
            return self.encoder(obs, frames)
        if self._features_of:
            with torch.no_grad():
                return self._features_of[0](obs, frames)
        return obs

    def forward(self, obs: Tensor, actions: Tensor, frames: Tensor | None = None) -> Tensor:
        """obs [N, O], actions [N, D] (image critics: frames [N, V, Hi, Wi, 3]) -> Q [M, N]."""
        return self.heads(self.condition(obs, frames), actions)

    def heads(self, features: Tensor, actions: Tensor) -> Tensor:
        """`condition`'s features [N, F], actions [N, D] -> Q [M, N]."""
        x = torch.cat([features, actions], dim=-1)
        with self.hidden_precision(x.device):
            hidden = self.net[:-1](x.expand(self.num_heads, *x.shape))
        return self.net[-1](hidden.to(x.dtype)).squeeze(-1)


def aggregate(q: Tensor, how: str) -> Tensor:
    """Combine heads: q [M, ...] -> [...] by mean or min."""
    if how == "mean":
        return q.mean(0)
    if how == "min":
        return q.min(0).values
    raise ValueError(f"unknown ensemble aggregation {how!r}")


def random_head_min(q: Tensor, num_heads: int, generator: torch.Generator | None = None) -> Tensor:
    """q [M, B, N] -> [B, N]: for every (state, candidate) the min over `num_heads` heads drawn at random with
    replacement (the authors' `subsample_bon`); `num_heads` <= 0 takes the min over all heads."""
    if num_heads <= 0:
        return q.min(0).values
    device = generator.device if generator is not None else q.device
    heads = torch.randint(q.shape[0], (num_heads, *q.shape[1:]), generator=generator, device=device).to(q.device)
    return q.gather(0, heads).min(0).values


def score_candidates(critic: nn.Module, obs: Tensor, candidates: Tensor, frames: Tensor | None = None) -> Tensor:
    """Per-head values q [M, B, N] of candidate chunks [B, N, D] for obs [B, O] (image critics: their frames), in
    one ensemble call; each state is encoded once."""
    batch, num, dim = candidates.shape
    if frames is None:  # any critic(obs, actions) module
        q = critic(obs.repeat_interleave(num, 0), candidates.reshape(batch * num, dim))
    else:
        q = critic.heads(critic.condition(obs, frames).repeat_interleave(num, 0), candidates.reshape(batch * num, dim))
    return q.view(-1, batch, num)


def pick(candidates: Tensor, index: Tensor) -> Tensor:
    """candidates [B, N, D], index [B] -> [B, D]."""
    return candidates[torch.arange(candidates.shape[0], device=candidates.device), index]


def td_target(reward_sum: Tensor, bootstrap: Tensor, next_q: Tensor, how: str) -> Tensor:
    """y = sum_{j<L} gamma^j r_{t+j} + gamma^L * (1 - terminal) * agg_m Qtarg_m(s_{t+L}, a').

    reward_sum [B] is the discounted reward over the L <= H valid steps of the chunk; bootstrap [B] is
    gamma^L * (1 - terminal), already zero when the episode terminated inside the chunk; next_q [M, B].
    """
    return reward_sum + bootstrap * aggregate(next_q, how)


def critic_loss(q: Tensor, target: Tensor) -> Tensor:
    """Sum over heads of each head's mean squared TD error: q [M, B], target [B]."""
    return (q - target).pow(2).mean(-1).sum()


@torch.no_grad()
def ema_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) * target + tau * source, for all parameters at once."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
