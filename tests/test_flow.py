"""Closed-form checks of the flow GCP (ogpo/policies/flow.py).

The central test replaces the learned velocity by the exact marginal velocity of a Gaussian mixture, so the
sampler is the only thing under test: the marginal-preserving SDE must reproduce the ODE's (and the target's)
distribution, and the dt-scaled drift correction of the reference JAX code must visibly not.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ogpo.config import PolicyConfig
from ogpo.policies import make_policy
from ogpo.policies.flow import FlowPolicy


class ExactMixtureVelocity(nn.Module):
    """Exact marginal velocity E[a - eps | x_t = x] of an isotropic Gaussian mixture target.

    Path x_t = t*a + (1-t)*eps. Given component c (a ~ N(mu_c, s^2 I)), x_t ~ N(t*mu_c, var_t I) with
    var_t = t^2 s^2 + (1-t)^2, Cov(a, x_t) = t s^2, Cov(eps, x_t) = (1-t), hence
        E[a | x, c]   = mu_c + t s^2 (x - t mu_c) / var_t
        E[eps | x, c] = (1-t) (x - t mu_c) / var_t
    and v(x, t) = sum_c w_c(x, t) (E[a|x,c] - E[eps|x,c]) with posterior weights
    w_c ∝ pi_c N(x; t mu_c, var_t I).

    t is [] or [...] broadcasting against x's leading dims without its last one (as FlowPolicy passes it:
    a scalar when sampling, [K] against x [B, G, K, D] in chain_log_prob, [B] against x [B, D] in bc_loss).
    """

    def __init__(self, weights, means, std: float):
        super().__init__()
        self.log_weights = [math.log(w) for w in weights]
        self.register_buffer("means", torch.tensor(means, dtype=torch.float32))  # [C, D]
        self.std = std
        self.calls = 0

    def forward(self, x, t, obs):
        self.calls += 1
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)[..., None]
        s2 = self.std**2
        var = t**2 * s2 + (1 - t) ** 2
        dim = x.shape[-1]
        logits, velocities = [], []
        for log_w, mu in zip(self.log_weights, self.means.to(x.dtype)):
            diff = x - t * mu
            log_norm = 0.5 * dim * torch.log(var)
            logits.append(log_w - (diff**2).sum(-1, keepdim=True) / (2 * var) - log_norm)
            e_a = mu + t * s2 * diff / var
            e_eps = (1 - t) * diff / var
            velocities.append(e_a - e_eps)
        posterior = torch.softmax(torch.cat(torch.broadcast_tensors(*logits), -1), -1)
        return sum(posterior[..., c:c + 1] * v for c, v in enumerate(velocities))


class ReversedTime(nn.Module):
    """The velocity of the opposite convention (t = 1 is noise): v'(x, t) = -v(x, 1 - t)."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, x, t, obs):
        return -self.inner(x, 1 - t, obs)


MIX_WEIGHTS = (0.3, 0.7)
MIX_MEANS = ((-0.5, 0.0), (0.5, 0.0))
MIX_STD = 0.1


def mixture_policy(num_steps: int, sigma: float, drift_scale: float = 1.0) -> FlowPolicy:
    cfg = PolicyConfig(horizon=1, denoising_steps=num_steps, hidden_dim=8, num_layers=1, time_embed_dim=4,
                       sigma=sigma, clip_intermediate=False, noise_clip=0.0)
    policy = FlowPolicy(obs_dim=1, act_dim=2, cfg=cfg)
    policy.velocity = ExactMixtureVelocity(MIX_WEIGHTS, MIX_MEANS, MIX_STD)
    policy.score_coef.mul_(drift_scale)
    return policy


def mixture_stats(policy: FlowPolicy, mode: str, n: int = 4000, seed: int = 0):
    """(weight of the x>0 mode, per-coordinate std of the x>0 samples, of the x<0 samples)."""
    gen = torch.Generator().manual_seed(seed)
    x = policy.sample_chain(torch.zeros(1, 1), n, mode, generator=gen).latents[0, :, -1]  # unclipped final latent
    right = x[:, 0] > 0
    return right.float().mean().item(), x[right].std(0), x[~right].std(0)


def test_exact_velocity_matches_tweedie_score():
    # Sanity of the closed form itself: (t v - x)/(1 - t) must be the score of the t-marginal, checked by autograd
    # of the mixture log-density.
    vel = ExactMixtureVelocity(MIX_WEIGHTS, MIX_MEANS, MIX_STD).double()
    torch.manual_seed(0)
    x = torch.randn(64, 2, dtype=torch.float64, requires_grad=True)
    for t_val in (0.0, 0.3, 0.8, 0.97):
        t = torch.tensor(t_val, dtype=torch.float64)
        var = t**2 * MIX_STD**2 + (1 - t) ** 2
        means = torch.tensor(MIX_MEANS, dtype=torch.float64)
        log_p = torch.logsumexp(torch.stack([
            math.log(w) - ((x - t * mu) ** 2).sum(-1) / (2 * var) - torch.log(var) for w, mu in zip(MIX_WEIGHTS, means)
        ]), 0)
        (score,) = torch.autograd.grad(log_p.sum(), x)
        v = vel(x, t, None)
        torch.testing.assert_close((t * v - x) / (1 - t), score, atol=1e-9, rtol=1e-7)


@pytest.mark.parametrize("mode", ["ode", "sde"])
def test_sde_and_ode_reproduce_mixture_at_large_noise(mode):
    """K=100, sigma=0.3: both samplers keep the 0.3/0.7 mode weights and the 0.1 component std."""
    policy = mixture_policy(num_steps=100, sigma=0.3)
    weight, std_right, std_left = mixture_stats(policy, mode)
    assert abs(weight - 0.7) < 0.03, weight
    for std in (std_right, std_left):
        assert torch.all((std - 0.1).abs() < 0.02), std


def test_dt_scaled_drift_correction_distorts_mixture():
    """The reference JAX code's correction, dt times smaller, does not preserve the marginals at sigma=0.3.

    Measured (REFERENCE.md section 2): mode weight ~0.55 and component std ~0.36 instead of 0.70 / 0.10.
    """
    num_steps = 100
    weight, std_right, std_left = mixture_stats(mixture_policy(num_steps, sigma=0.3, drift_scale=1.0 / num_steps), "sde")
    assert abs(weight - 0.7) > 0.08, weight  # ~0.55
    assert std_right.min() > 0.25 and std_left.min() > 0.25, (std_right, std_left)  # ~0.36-0.45


def test_small_noise_sde_agrees_with_ode():
    """K=10, sigma=0.05: SDE and ODE agree (both carry the same K=10 Euler error w.r.t. the target)."""
    policy = mixture_policy(num_steps=10, sigma=0.05)
    w_ode, r_ode, l_ode = mixture_stats(policy, "ode")
    w_sde, r_sde, l_sde = mixture_stats(policy, "sde", seed=1)
    assert abs(w_ode - 0.7) < 0.03 and abs(w_sde - 0.7) < 0.03
    assert abs(w_sde - w_ode) < 0.03
    torch.testing.assert_close(r_sde, r_ode, atol=0.015, rtol=0)
    torch.testing.assert_close(l_sde, l_ode, atol=0.015, rtol=0)
    # At this noise level the reference's dt-scaled correction is also within Euler error.
    w_ref, r_ref, l_ref = mixture_stats(mixture_policy(10, sigma=0.05, drift_scale=0.1), "sde", seed=1)
    assert abs(w_ref - w_ode) < 0.03
    torch.testing.assert_close(r_ref, r_ode, atol=0.02, rtol=0)


# --------------------------------------------------------------------------------------------------------------
# Tapered schedule and step means


def small_policy(num_steps=5, sigma=0.3, clip=False, normalize=True, horizon=2, act_dim=3, obs_dim=4, seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig(horizon=horizon, denoising_steps=num_steps, hidden_dim=32, num_layers=2, time_embed_dim=8,
                       sigma=sigma, clip_intermediate=clip, noise_clip=3.0, normalize_log_prob=normalize)
    return FlowPolicy(obs_dim, act_dim, cfg)


def test_tapered_schedule_buffers():
    num_steps, sigma = 7, 0.3
    policy = small_policy(num_steps=num_steps, sigma=sigma)
    k = torch.arange(num_steps, dtype=torch.float64)
    torch.testing.assert_close(policy.times.double(), k / num_steps)
    torch.testing.assert_close(policy.step_std.double(), sigma * torch.sqrt(1 - k / num_steps), atol=1e-7, rtol=1e-6)
    # (s_k^2/2)/(1-t_k) == sigma^2/2 for every step: the tapered std cancels the score's pole.
    torch.testing.assert_close(policy.score_coef.double(), torch.full((num_steps,), sigma**2 / 2, dtype=torch.float64),
                               atol=1e-7, rtol=1e-6)


def test_step_mean_closed_form():
    """ODE mean x + v/K; SDE mean adds exactly (sigma^2/2)(t_k v - x); clipping applies to the mean."""
    num_steps, sigma = 6, 0.3
    policy = small_policy(num_steps=num_steps, sigma=sigma)
    torch.manual_seed(1)
    x = 2.0 * torch.randn(3, 5, policy.chunk_dim)
    obs = torch.randn(3, 1, policy.obs_dim)
    for k in range(num_steps):
        t = torch.tensor(k / num_steps)
        with torch.no_grad():
            v = policy.velocity(x, t, obs)
            ode = policy.step_mean(x, k, obs, stochastic=False)
            sde = policy.step_mean(x, k, obs, stochastic=True)
        torch.testing.assert_close(ode, x + v / num_steps, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(sde - ode, (sigma**2 / 2) * (t * v - x), atol=1e-6, rtol=1e-5)
    policy.cfg.clip_intermediate = True
    with torch.no_grad():
        clipped = policy.step_mean(x, 2, obs, stochastic=True)
        policy.cfg.clip_intermediate = False
        unclipped = policy.step_mean(x, 2, obs, stochastic=True)
    assert unclipped.abs().max() > 1.0  # the test exercises the clip
    torch.testing.assert_close(clipped, unclipped.clamp(-1, 1))
    # ODE steps follow `clip_ode` alone (the authors evaluate the ODE unclipped), whatever `clip_intermediate` says.
    policy.cfg.clip_intermediate = True
    with torch.no_grad():
        policy.cfg.clip_ode = False
        ode_free = policy.step_mean(x, 2, obs, stochastic=False)
        policy.cfg.clip_ode = True
        ode_clipped = policy.step_mean(x, 2, obs, stochastic=False)
    assert ode_free.abs().max() > 1.0
    torch.testing.assert_close(ode_clipped, ode_free.clamp(-1, 1))


def test_sde_step_std_is_tapered():
    """Empirical per-step noise std of the sampler (noise clip off) equals sigma*sqrt(1 - t_k)."""
    num_steps, sigma = 4, 0.3
    policy = small_policy(num_steps=num_steps, sigma=sigma, clip=False, horizon=1, act_dim=2)
    policy.cfg.noise_clip = 0.0
    obs = torch.zeros(1, policy.obs_dim)
    chain = policy.sample_chain(obs, 20000, "sde", generator=torch.Generator().manual_seed(0))
    lat = chain.latents[0]  # [G, K+1, D]
    steps = torch.arange(num_steps)
    with torch.no_grad():
        mean = policy.step_mean(lat[:, :-1], steps, obs[:, None, :], stochastic=True)
    resid_std = (lat[:, 1:] - mean).std(dim=(0, 2))  # [K]
    torch.testing.assert_close(resid_std, sigma * torch.sqrt(1 - steps / num_steps), atol=0.005, rtol=0)


# --------------------------------------------------------------------------------------------------------------
# Chain log-probs


def stepwise_log_prob(policy: FlowPolicy, obs, latents):
    """Sum over the K steps, one at a time, of the diagonal-Gaussian log-density written out by hand."""
    num_steps, dim = policy.num_steps, policy.chunk_dim
    total = torch.zeros(latents.shape[:2], dtype=torch.float64)
    for k in range(num_steps):
        with torch.no_grad():
            mean = policy.step_mean(latents[:, :, k], k, obs[:, None, :], stochastic=True)
        std = policy.cfg.sigma * math.sqrt(1 - k / num_steps)
        z = (latents[:, :, k + 1].double() - mean.double()) / std
        total += (-0.5 * z**2 - math.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    if policy.cfg.normalize_log_prob:
        total = total / (num_steps * dim)
    return total


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("clip", [False, True])
def test_chain_log_prob_matches_stepwise_and_sampler(normalize, clip):
    policy = small_policy(num_steps=5, sigma=0.3, clip=clip, normalize=normalize)
    torch.manual_seed(2)
    obs = torch.randn(3, policy.obs_dim)
    chain = policy.sample_chain(obs, 4, "sde", generator=torch.Generator().manual_seed(3))
    assert chain.latents.shape == (3, 4, 6, policy.chunk_dim)
    assert chain.log_prob.shape == (3, 4)
    with torch.no_grad():
        batched = policy.chain_log_prob(obs, chain.latents)
    reference = stepwise_log_prob(policy, obs, chain.latents)
    # Plain sums reach |log p| ~ 30: keep the absolute tolerance at 1e-5 but allow float32 relative error.
    rtol = 0 if normalize else 1e-6
    torch.testing.assert_close(batched.double(), reference, atol=1e-5, rtol=rtol)
    torch.testing.assert_close(batched, chain.log_prob, atol=1e-5, rtol=rtol)
    if not normalize:
        normalized = small_policy(num_steps=5, sigma=0.3, clip=clip, normalize=True)
        with torch.no_grad():
            per_dim = normalized.chain_log_prob(obs, chain.latents)
        torch.testing.assert_close(per_dim * (5 * policy.chunk_dim), batched, atol=1e-4, rtol=1e-6)


def test_chain_log_prob_is_one_batched_velocity_call():
    policy = mixture_policy(num_steps=8, sigma=0.3)
    obs = torch.zeros(2, 1)
    chain = policy.sample_chain(obs, 3, "sde", generator=torch.Generator().manual_seed(0))
    policy.velocity.calls = 0
    log_prob = policy.chain_log_prob(obs, chain.latents)
    assert policy.velocity.calls == 1
    torch.testing.assert_close(log_prob, chain.log_prob, atol=1e-5, rtol=0)
    torch.testing.assert_close(log_prob.double(), stepwise_log_prob(policy, obs, chain.latents), atol=1e-5, rtol=0)


def test_chain_log_prob_is_differentiable_and_ode_chain_has_zero_log_prob():
    policy = small_policy()
    obs = torch.randn(2, policy.obs_dim)
    chain = policy.sample_chain(obs, 3, "sde")
    assert not chain.latents.requires_grad and not chain.log_prob.requires_grad
    policy.chain_log_prob(obs, chain.latents).sum().backward()
    assert all(p.grad is not None for p in policy.velocity.parameters())
    ode = policy.sample_chain(obs, 3, "ode")
    assert torch.equal(ode.log_prob, torch.zeros(2, 3))
    with pytest.raises(ValueError):
        policy.sample_chain(obs, 3, "euler")


# --------------------------------------------------------------------------------------------------------------
# Flow-matching (BC) loss


def test_bc_loss_with_exact_velocity_equals_irreducible_value():
    """For a single Gaussian target a ~ N(mu, s^2 I) and the exact velocity, the flow-matching loss is the
    expected conditional variance of a - eps given x_t: per dim Var = s^2 + 1 - (t s^2 - (1-t))^2 / var_t
    = s^2 / (t^2 s^2 + (1-t)^2), integrated over t ~ U(0, 1)."""
    s, mu = 0.5, (0.3, -0.2)
    cfg = PolicyConfig(horizon=1, denoising_steps=4, hidden_dim=8, num_layers=1, time_embed_dim=4)
    policy = FlowPolicy(obs_dim=1, act_dim=2, cfg=cfg)
    policy.velocity = ExactMixtureVelocity((1.0,), (mu,), s)
    torch.manual_seed(0)
    n = 200_000
    actions = torch.tensor(mu) + s * torch.randn(n, 2)
    loss = policy.bc_loss(torch.zeros(n, 1), actions).item()
    t = (torch.arange(100_000, dtype=torch.float64) + 0.5) / 100_000
    expected = (s**2 / (t**2 * s**2 + (1 - t) ** 2)).mean().item()  # midpoint rule; pi/4 for s = 0.5
    assert abs(loss - expected) < 0.02 * expected, (loss, expected)
    # A velocity of the reversed convention (t = 1 noise) is far from the optimum, so the check has teeth.
    policy.velocity = ReversedTime(ExactMixtureVelocity((1.0,), (mu,), s))
    assert policy.bc_loss(torch.zeros(n, 1), actions).item() > 1.5 * expected


@pytest.mark.parametrize("kind", ["flow", "diffusion"])
def test_bc_training_moves_ode_samples_to_modes(kind):
    """A tiny policy of either kind cloned on a 1-D bimodal target (+-0.5, std 0.05) puts its ODE (DDIM) samples
    on the two modes."""
    torch.manual_seed(0)
    cfg = PolicyConfig(kind=kind, horizon=1, denoising_steps=10, hidden_dim=64, num_layers=2, time_embed_dim=16)
    policy = make_policy(1, 1, cfg)

    def near_modes(x):
        return ((x.abs() - 0.5).abs() < 0.15).float().mean().item()

    gen = torch.Generator().manual_seed(1)
    before = policy.sample_chain(torch.zeros(1, 1), 2000, "ode", generator=gen).latents[0, :, -1, 0]
    steps, batch = 1000, 256
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    obs = torch.zeros(batch, 1)
    for _ in range(steps):
        a = torch.where(torch.rand(batch, 1) < 0.5, -0.5, 0.5) + 0.05 * torch.randn(batch, 1)
        loss = policy.bc_loss(obs, a)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    gen = torch.Generator().manual_seed(1)
    after = policy.sample_chain(torch.zeros(1, 1), 2000, "ode", generator=gen).latents[0, :, -1, 0]
    assert near_modes(before) < 0.4
    assert near_modes(after) > 0.75, near_modes(after)
    assert 0.35 < (after > 0).float().mean().item() < 0.65  # both modes kept
    assert (after.abs() < 0.25).float().mean().item() < 0.15  # little mass between the modes


@pytest.mark.parametrize("kind", ["flow", "diffusion"])
@pytest.mark.parametrize("mode", ["ode", "sde"])
def test_denoise_reproduces_sample_chain_from_the_same_noise_and_is_differentiable(kind, mode):
    """Either policy kind's single-chain `denoise` (BPTT's and DSRL's path) equals `sample_chain` fed the
    same first draw and generator, and passes gradients to every network weight."""
    torch.manual_seed(0)
    cfg = PolicyConfig(kind=kind, horizon=2, denoising_steps=5, hidden_dim=32, num_layers=2, time_embed_dim=8,
                       clip_intermediate=True, noise_clip=3.0)
    policy = make_policy(4, 3, cfg)
    obs = torch.randn(3, 4)
    chain = policy.sample_chain(obs, 1, mode, generator=torch.Generator().manual_seed(0), with_log_prob=False)
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(3, 1, policy.chunk_dim, generator=gen)[:, 0]  # the chain's first draw
    actions = policy.denoise(obs, noise, mode, generator=gen)
    torch.testing.assert_close(actions, chain.actions[:, 0], atol=1e-6, rtol=0)
    actions.sum().backward()
    assert all(p.grad is not None for p in policy.parameters())
