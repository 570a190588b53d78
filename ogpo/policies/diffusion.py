r"""Epsilon-prediction DDPM GCP (DPPO-style): K reverse Gaussian steps, std clipped from below.

Schedule (cosine, Nichol & Dhariwal 2021, as DPPO and diffusion_policy use): diffusion time t = 0..K with
    f(t) = cos^2(((t/K + s) / (1 + s)) * pi/2),  s = 0.008,
    beta_t = min(1 - f(t) / f(t-1), 0.999),  alpha_t = 1 - beta_t,  abar_t = prod_{j<=t} alpha_j  (abar_0 = 1),
so abar_t = f(t)/f(0) for t < K and only the last beta is capped (f(K) = 0). Training and sampling use the same
K steps (DPPO trains and samples its 20 DDPM steps alike), so the policy is sampled exactly as it was trained.

Forward process and BC loss: x_t = sqrt(abar_t)*a + sqrt(1 - abar_t)*eps, and the network eps(x, t/K | s) is
regressed onto eps (MSE) at t ~ U{1..K}.

Latent index k (latents[..., k, :]) holds diffusion time t = K - k: latent 0 is x_K ~ N(0, I), latent K the
action x_0, and step k maps x_t to x_{t-1}. Every step first predicts
    x0_hat = (x_t - sqrt(1 - abar_t)*eps) / sqrt(abar_t),
clipped to [-1, 1] when `clip_intermediate` (SDE) or `clip_ode` (DDIM) (the predicted clean action x0_hat is what is clipped, as in
DPPO's `denoised_clip_value` and diffusers' `clip_sample`; the step mean and the latents themselves are not).

SDE step (mode "sde", DDPM ancestral): x_{t-1} ~ N(m_t, s_t^2 I) with the DDPM posterior q(x_{t-1} | x_t, x0_hat):
    m_t = sqrt(abar_{t-1}) beta_t / (1 - abar_t) * x0_hat + sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t) * x_t,
    s_t = max(sqrt(beta_t (1 - abar_{t-1}) / (1 - abar_t)), min_std).
The min-std clip (DPPO: 0.1 for sampling and for log-probs) keeps every step, including the last one whose
posterior std is 0, a proper Gaussian, so the chain log-prob is finite and PPO has noise to exploit. Noise draws
are clipped to +-noise_clip as in flow (DPPO's `randn_clip_value`).

ODE step (mode "ode", deterministic DDIM with eta = 0 over the same schedule):
    x_{t-1} = sqrt(abar_{t-1}) * x0_hat + sqrt(1 - abar_{t-1}) * eps_hat,
with eps_hat = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t) recomputed from the clipped x0_hat (DPPO does the
same; without clipping eps_hat is the network output). ODE chains carry log-prob 0.

The chain log-prob is the sum of the K diagonal-Gaussian SDE step log-probs; one batched pass over all
[B*G*K] (latent, time) pairs evaluates it, divided by K*D when `normalize_log_prob` (as in flow).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ogpo.config import PolicyConfig
from ogpo.policies.base import GaussianChainPolicy, build_network

COSINE_S = 0.008
MAX_BETA = 0.999


def cosine_alphas_cumprod(num_steps: int) -> tuple[Tensor, Tensor]:
    """(betas [K+1] with betas[0] = 0, alphas_cumprod [K+1] with abar_0 = 1), float64, indexed by diffusion time."""
    t = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    f = torch.cos((t + COSINE_S) / (1 + COSINE_S) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(0.0, MAX_BETA)
    betas = torch.cat([betas.new_zeros(1), betas])
    return betas, torch.cumprod(1 - betas, 0)


class DiffusionPolicy(GaussianChainPolicy):
    def __init__(self, obs_dim: int, act_dim: int, cfg: PolicyConfig, encoder: nn.Module | None = None):
        super().__init__()
        self.obs_dim, self.act_dim, self.horizon, self.num_steps = obs_dim, act_dim, cfg.horizon, cfg.denoising_steps
        self.cfg, self.encoder = cfg, encoder
        self.epsilon = build_network(self.condition_dim, self.chunk_dim, cfg)
        K = self.num_steps
        betas, abar = cosine_alphas_cumprod(K)
        # Schedule by diffusion time t = 0..K.
        dtype = torch.get_default_dtype()  # computed in float64, stored in the default dtype
        self.register_buffer("betas", betas.to(dtype), persistent=False)
        self.register_buffer("alphas_cumprod", abar.to(dtype), persistent=False)
        # Per-step coefficients by step index k = 0..K-1 (diffusion time t = K - k, previous time t - 1).
        t = torch.arange(K, 0, -1)
        beta, ab, ab_prev = betas[t], abar[t], abar[t - 1]
        posterior_var = beta * (1 - ab_prev) / (1 - ab)
        per_step = {
            "net_time": t.double() / K,  # network time input
            "sqrt_abar": ab.sqrt(), "sqrt_one_minus_abar": (1 - ab).sqrt(),
            "coef_x0": ab_prev.sqrt() * beta / (1 - ab),  # posterior mean = coef_x0 * x0_hat + coef_xt * x_t
            "coef_xt": (1 - beta).sqrt() * (1 - ab_prev) / (1 - ab),
            "posterior_std": posterior_var.sqrt(),
            "step_std": posterior_var.sqrt().clamp(min=cfg.min_std),
            "ddim_coef_x0": ab_prev.sqrt(), "ddim_coef_eps": (1 - ab_prev).sqrt(),
        }
        for name, value in per_step.items():
            self.register_buffer(name, value.to(dtype), persistent=False)
        self.min_step_std = float(per_step["step_std"].min())  # a Python float: no device sync per call

    def bc_loss(self, obs: Tensor, actions: Tensor, frames: Tensor | None = None) -> Tensor:
        """DDPM denoising loss: MSE of eps(x_t, t/K | s) against eps at t ~ U{1..K}."""
        obs = self.condition(obs, frames)
        noise = torch.randn_like(actions)
        t = torch.randint(1, self.num_steps + 1, (actions.shape[0],), device=actions.device)
        abar = self.alphas_cumprod[t][:, None]
        x_t = abar.sqrt() * actions + (1 - abar).sqrt() * noise
        return F.mse_loss(self.epsilon(x_t, t.to(actions.dtype) / self.num_steps, obs), noise)

    def predict_x0(self, x: Tensor, k: Tensor | int, obs: Tensor, clip: bool = True) -> tuple[Tensor, Tensor]:
        """(x0_hat, eps_hat) of step k from latent x [..., D]; x0_hat clipped (and eps_hat made consistent with
        it) when `clip`. k is an int or a [K] index matching x's second-to-last dim."""
        eps = self.epsilon(x, self.net_time[k], obs)
        sa, s1m = self.sqrt_abar[k][..., None], self.sqrt_one_minus_abar[k][..., None]
        x0 = (x - s1m * eps) / sa
        if clip:
            x0 = x0.clamp(-1.0, 1.0)
            eps = (x - sa * x0) / s1m
        return x0, eps

    def step_mean(self, x: Tensor, k: Tensor | int, obs: Tensor, stochastic: bool) -> Tensor:
        """DDPM posterior mean (stochastic) or DDIM eta=0 update (deterministic) of step k from latent x."""
        x0, eps = self.predict_x0(x, k, obs, self.clips(stochastic))
        if stochastic:
            return self.coef_x0[k][..., None] * x0 + self.coef_xt[k][..., None] * x
        return self.ddim_coef_x0[k][..., None] * x0 + self.ddim_coef_eps[k][..., None] * eps

    def check_log_prob_defined(self) -> None:
        if self.min_step_std <= 0:
            raise ValueError("chain log-probs need policy.min_std > 0: the last DDPM step has posterior std 0")
