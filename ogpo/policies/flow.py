r"""Flow-matching GCP with a marginal-preserving SDE sampler.

Path (CondOT, reference convention): t runs from 0 (noise) to 1 (data), x_t = t*a + (1-t)*eps, and the network
predicts the velocity v(x, t | s) ~ a - eps. Euler grid t_k = k/K, dt = 1/K, x_0 ~ N(0, I).

ODE step:  x_{k+1} = x_k + dt * v(x_k, t_k).

SDE step. The score follows from the velocity: grad log p_t(x) = (t*v - x) / (1 - t). The SDE
    dx = [v + (g_t^2 / 2) * score] dt + g_t dW
has the same marginals p_t as the ODE for any g. Euler-Maruyama with per-step std s_k = g_k*sqrt(dt) gives
    x_{k+1} ~ N(m_k, s_k^2 I),   m_k = x_k + dt*v + (s_k^2 / 2) * score(x_k, t_k).
The tapered schedule picks s_k = sigma*sqrt(1 - t_k), so (s_k^2/2)*score = (sigma^2/2)*(t_k*v - x_k): the
(1 - t) cancels the score's pole and no step is singular. (The reference JAX code uses a correction dt times
smaller than this consistent one; with large sigma that shifts the sampled distribution, see the tests.)

Because each step is a diagonal Gaussian, the chain log-prob of stored latents is a sum of K Gaussian terms that
one batched pass over all [B*G*K] (latent, time) pairs evaluates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ogpo.config import PolicyConfig
from ogpo.policies.base import GaussianChainPolicy, build_network


class FlowPolicy(GaussianChainPolicy):
    def __init__(self, obs_dim: int, act_dim: int, cfg: PolicyConfig, encoder: nn.Module | None = None):
        super().__init__()
        self.obs_dim, self.act_dim, self.horizon, self.num_steps = obs_dim, act_dim, cfg.horizon, cfg.denoising_steps
        self.cfg, self.encoder = cfg, encoder
        self.velocity = build_network(self.condition_dim, self.chunk_dim, cfg)
        times = torch.arange(self.num_steps, dtype=torch.float32) / self.num_steps  # t_k, [K]
        step_std = cfg.sigma * torch.sqrt(1.0 - times)  # s_k, [K]
        self.register_buffer("times", times, persistent=False)
        self.register_buffer("step_std", step_std, persistent=False)
        # (s_k^2 / 2) / (1 - t_k): multiplies (t*v - x) to give the drift correction of step k.
        self.register_buffer("score_coef", 0.5 * step_std**2 / (1.0 - times), persistent=False)

    def bc_loss(self, obs: Tensor, actions: Tensor, frames: Tensor | None = None) -> Tensor:
        """Conditional flow matching: regress v(x_t, t | s) onto a - eps at t ~ U(0, 1)."""
        obs = self.condition(obs, frames)
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0], device=actions.device)
        x_t = t[:, None] * actions + (1 - t[:, None]) * noise
        return F.mse_loss(self.velocity(x_t, t, obs), actions - noise)

    def step_mean(self, x: Tensor, k: Tensor | int, obs: Tensor, stochastic: bool) -> Tensor:
        """Mean of step k from latent x [..., D]; k is an int or a [K] index matching x's second-to-last dim."""
        t = self.times[k]  # [] or [K]
        v = self.velocity(x, t, obs)
        mean = x + v / self.num_steps
        if stochastic:
            mean = mean + self.score_coef[k][..., None] * (t[..., None] * v - x)
        return mean.clamp(-1.0, 1.0) if self.clips(stochastic) else mean
