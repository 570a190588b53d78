"""Closed-form checks of the DDPM/DDIM GCP (ogpo/policies/diffusion.py).

The sampler tests replace the learned epsilon network by the exact epsilon-prediction E[eps | x_t] of a known
target (a point mass, a Gaussian), so the sampler is the only thing under test. For a Gaussian target both
samplers are linear-Gaussian maps, so their output distribution at finite K is known exactly by a scalar
recursion; the tests check the samplers against that recursion (tight) and against the target as K grows.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ogpo.config import PolicyConfig, build_config
from ogpo.policies import POLICIES, make_policy
from ogpo.policies.diffusion import DiffusionPolicy, cosine_alphas_cumprod
from helpers import filled_replay


class ExactGaussianEpsilon(nn.Module):
    """Exact E[eps | x_t = x] for data a ~ N(mu, s^2 I) (s = 0: a point mass at mu).

    x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps ~ N(sqrt(abar_t) mu, var_t I), var_t = abar_t s^2 + 1 - abar_t,
    Cov(eps, x_t) = sqrt(1 - abar_t), hence E[eps | x] = sqrt(1 - abar_t) (x - sqrt(abar_t) mu) / var_t.
    The network time input tau = t/K is mapped back to the integer diffusion time t.
    """

    def __init__(self, alphas_cumprod: torch.Tensor, mu, std: float):
        super().__init__()
        self.register_buffer("abar", alphas_cumprod.clone())
        self.register_buffer("mu", torch.tensor(mu, dtype=torch.float32))
        self.num_steps = len(alphas_cumprod) - 1
        self.std = std
        self.calls = 0

    def forward(self, x, tau, obs):
        self.calls += 1
        t = torch.round(torch.as_tensor(tau, device=x.device) * self.num_steps).long()
        ab = self.abar[t][..., None].to(x.dtype)
        var = ab * self.std**2 + 1 - ab
        return (1 - ab).sqrt() * (x - ab.sqrt() * self.mu.to(x.dtype)) / var


MU, STD = (0.3, -0.2), 0.2


def gaussian_policy(num_steps: int, mu=MU, std=STD, min_std=0.0, clip=False) -> DiffusionPolicy:
    cfg = PolicyConfig(kind="diffusion", horizon=1, denoising_steps=num_steps, hidden_dim=8, num_layers=1,
                       time_embed_dim=4, clip_intermediate=clip, noise_clip=0.0, min_std=min_std)
    policy = DiffusionPolicy(obs_dim=1, act_dim=len(mu), cfg=cfg)
    policy.epsilon = ExactGaussianEpsilon(policy.alphas_cumprod, mu, std)
    return policy


def final_latents(policy, mode, n=20000, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return policy.sample_chain(torch.zeros(1, 1), n, mode, generator=gen, with_log_prob=False).latents[0, :, -1]


def gaussian_chain_std(num_steps, std, mode, min_std=0.0, exact_reverse_var=False):
    """Exact per-dim std (and mean offset / mu) of the final latent for data N(mu, std^2 I), in float64.

    With y_t = x_t - sqrt(abar_t) mu, x0_hat - mu = g_t y_t (g_t = sqrt(abar_t) std^2 / var_t), so a step is
    y_{t-1} = A_t y_t + q_t^(1/2) z; start y_K ~ N(-sqrt(abar_K) mu, I). `exact_reverse_var` uses the true
    reverse-kernel variance beta~_t + c0_t^2 Var(a | x_t) instead of the DDPM choice beta~_t.
    """
    betas, abar = cosine_alphas_cumprod(num_steps)
    var, offset = 1.0, -abar[num_steps].sqrt().item()
    for t in range(num_steps, 0, -1):
        a, a_prev, b = abar[t].item(), abar[t - 1].item(), betas[t].item()
        var_t = a * std**2 + 1 - a
        g = math.sqrt(a) * std**2 / var_t
        if mode == "sde":
            c0, ct = math.sqrt(a_prev) * b / (1 - a), math.sqrt(1 - b) * (1 - a_prev) / (1 - a)
            gain = c0 * g + ct
            q = max(b * (1 - a_prev) / (1 - a), min_std**2)
            if exact_reverse_var:
                q += c0**2 * std**2 * (1 - a) / var_t
        else:
            gain = math.sqrt(a_prev) * g + math.sqrt(1 - a_prev) * (1 - math.sqrt(a) * g) / math.sqrt(1 - a)
            q = 0.0
        var, offset = gain**2 * var + q, gain * offset
    return math.sqrt(var), offset


# --------------------------------------------------------------------------------------------------------------
# Schedule and one step


def test_registered_and_config_choice():
    assert POLICIES["diffusion"] is DiffusionPolicy
    cfg = build_config("cpu", task="toy-bimodal", overrides={"policy.kind": "diffusion"})
    assert cfg.policy.kind == "diffusion" and cfg.policy.min_std == 0.1
    assert isinstance(make_policy(1, 2, cfg.policy), DiffusionPolicy)


def test_cosine_schedule_alphas_cumprod():
    num_steps, s = 10, 0.008
    policy = gaussian_policy(num_steps)
    t = torch.arange(num_steps + 1, dtype=torch.float64)
    f = torch.cos((t / num_steps + s) / (1 + s) * math.pi / 2) ** 2
    abar = policy.alphas_cumprod.double()
    # abar_t = f(t)/f(0) for t < K; f(K) = 0, so the last beta is capped at 0.999.
    torch.testing.assert_close(abar[:-1], f[:-1] / f[0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(abar[-1], abar[-2] * (1 - 0.999), atol=1e-9, rtol=1e-4)
    torch.testing.assert_close(torch.cumprod(1 - policy.betas.double(), 0), abar, atol=1e-6, rtol=1e-5)
    assert abar[-1] < 1e-4 and abar[0] == 1.0 and torch.all(abar[1:] < abar[:-1])
    # Step k acts at diffusion time t = K - k and feeds the network t/K.
    torch.testing.assert_close(policy.net_time.double(), (num_steps - torch.arange(num_steps)).double() / num_steps)


def test_one_step_equals_closed_form_ddpm_posterior():
    """With the point-mass epsilon (x0_hat = a exactly), step k's mean and std are those of q(x_{t-1} | x_t, a),
    derived here by Gaussian conditioning: x_{t-1} | a ~ N(sqrt(abar_{t-1}) a, 1 - abar_{t-1}) and
    x_t | x_{t-1} ~ N(sqrt(alpha_t) x_{t-1}, beta_t); also equal to Ho et al.'s eps form of the mean."""
    num_steps, target = 8, (0.4, -0.7)
    policy = gaussian_policy(num_steps, mu=target, std=0.0)
    a = torch.tensor(target, dtype=torch.float64)
    torch.manual_seed(0)
    x = torch.randn(16, 2)
    abar, betas = policy.alphas_cumprod.double(), policy.betas.double()
    for k in range(num_steps):
        t = num_steps - k
        with torch.no_grad():
            x0, eps = policy.predict_x0(x, k, torch.zeros(16, 1))
            mean = policy.step_mean(x, k, torch.zeros(16, 1), stochastic=True).double()
        torch.testing.assert_close(x0.double(), a.expand(16, 2), atol=2e-5 if t < num_steps else 2e-3, rtol=0)
        precision = 1 / (1 - abar[t - 1]) + (1 - betas[t]) / betas[t]
        expected = (abar[t - 1].sqrt() * a / (1 - abar[t - 1]) + (1 - betas[t]).sqrt() * x.double() / betas[t]) / precision
        if t == 1:  # abar_0 = 1: the posterior is the point mass at a
            expected = a.expand(16, 2)
        torch.testing.assert_close(mean, expected, atol=1e-4, rtol=1e-4)
        eps_form = (x.double() - betas[t] / (1 - abar[t]).sqrt() * eps.double()) / (1 - betas[t]).sqrt()
        torch.testing.assert_close(mean, eps_form, atol=1e-4, rtol=1e-4)
        posterior_var = 0.0 if t == 1 else 1 / precision.item()
        assert abs(policy.posterior_std[k].item() - math.sqrt(posterior_var)) < 1e-6


@pytest.mark.parametrize("mode", ["sde", "ode"])
def test_point_mass_target_is_hit_exactly(mode):
    """x0_hat = a at every step, the last DDPM step has posterior std 0 and DDIM ends on x0_hat: every chain
    (min_std = 0) lands on the target whatever its noise."""
    target = (0.4, -0.7)
    x = final_latents(gaussian_policy(6, mu=target, std=0.0), mode, n=500)
    torch.testing.assert_close(x, torch.tensor(target).expand(500, 2), atol=1e-4, rtol=0)


def test_min_std_clips_every_step_std():
    policy = gaussian_policy(10, min_std=0.1)
    assert torch.all(policy.step_std >= 0.1)
    torch.testing.assert_close(policy.step_std, policy.posterior_std.clamp(min=0.1))
    assert policy.posterior_std[-1] == 0 and policy.step_std[-1] == pytest.approx(0.1)
    assert (policy.posterior_std < 0.1).any() and (policy.posterior_std > 0.1).any()  # the clip bites on some steps
    # The sampler uses exactly these stds: per-step residuals around the step means.
    obs = torch.zeros(1, 1)
    lat = policy.sample_chain(obs, 20000, "sde", generator=torch.Generator().manual_seed(0)).latents[0]
    with torch.no_grad():
        mean = policy.step_mean(lat[:, :-1], torch.arange(10), obs[:, None, :], stochastic=True)
    resid_std = (lat[:, 1:] - mean).std(dim=(0, 2))
    torch.testing.assert_close(resid_std, policy.step_std, atol=0.004, rtol=0.02)


def test_clip_intermediate_clips_predicted_x0():
    torch.manual_seed(0)
    cfg = PolicyConfig(kind="diffusion", horizon=2, denoising_steps=5, hidden_dim=16, num_layers=2, time_embed_dim=8)
    policy = DiffusionPolicy(3, 2, cfg)
    x, obs = 3.0 * torch.randn(4, 6, 4), torch.randn(4, 1, 3)
    with torch.no_grad():
        for k in range(5):
            policy.cfg.clip_intermediate = False
            x0_raw, _ = policy.predict_x0(x, k, obs, clip=False)
            mean_raw = policy.step_mean(x, k, obs, stochastic=True)
            policy.cfg.clip_intermediate = True
            x0, eps = policy.predict_x0(x, k, obs, clip=True)
            torch.testing.assert_close(x0, x0_raw.clamp(-1, 1))
            # eps_hat stays consistent with the clipped x0_hat (x_t = sqrt(abar) x0 + sqrt(1-abar) eps).
            torch.testing.assert_close(policy.sqrt_abar[k] * x0 + policy.sqrt_one_minus_abar[k] * eps, x,
                                       atol=1e-5, rtol=1e-5)
            mean = policy.step_mean(x, k, obs, stochastic=True)
            torch.testing.assert_close(mean, policy.coef_x0[k] * x0 + policy.coef_xt[k] * x)
            if k == 0:
                assert x0_raw.abs().max() > 1.0 and not torch.allclose(mean, mean_raw)  # the clip is exercised


# --------------------------------------------------------------------------------------------------------------
# Samplers on a Gaussian target


@pytest.mark.parametrize(("mode", "min_std"), [("sde", 0.0), ("sde", 0.1), ("ode", 0.0)])
def test_gaussian_target_samplers_match_exact_finite_k_distribution(mode, min_std):
    """K = 10: sample mean and std equal the exact linear-Gaussian recursion (which the target only matches
    as K grows: DDPM's posterior variance beta~ drops c0^2 Var(a | x_t), DDIM has discretisation error)."""
    policy = gaussian_policy(10, min_std=min_std)
    x = final_latents(policy, mode)
    std, offset = gaussian_chain_std(10, STD, mode, min_std)
    torch.testing.assert_close(x.std(0), torch.full((2,), std), atol=0, rtol=0.02)
    torch.testing.assert_close(x.mean(0), torch.tensor(MU) * (1 + offset), atol=4 * std / math.sqrt(len(x)), rtol=0)


@pytest.mark.parametrize("mode", ["sde", "ode"])
def test_gaussian_target_reproduced_at_many_steps(mode):
    """min_std = 0: both samplers converge to N(mu, 0.2^2 I) as K grows (the std error of the exact recursion
    falls like ~1/K: SDE 0.129 / 0.185 / 0.198 at K = 10 / 100 / 1000, DDIM 0.141 / 0.193 / 0.199), and at
    K = 1000 the samples reproduce the target's mean and std."""
    num_steps = 1000
    policy = gaussian_policy(num_steps)
    x = final_latents(policy, mode, n=8000)
    std, _ = gaussian_chain_std(num_steps, STD, mode)
    assert abs(std - STD) < (0.015 if mode == "sde" else 0.005) * STD
    torch.testing.assert_close(x.std(0), torch.full((2,), STD), atol=0, rtol=0.04)
    torch.testing.assert_close(x.mean(0), torch.tensor(MU), atol=0.008, rtol=0)
    errors = [abs(gaussian_chain_std(k, STD, mode)[0] - STD) for k in (10, 100, 1000)]
    assert errors[0] > 3 * errors[1] > 9 * errors[2], errors


def test_step_mean_is_the_exact_reverse_mean():
    """With the true reverse-kernel std sqrt(beta~_t + c0_t^2 Var(a | x_t)) in place of the DDPM one, the same
    step means reproduce the Gaussian target exactly at only K = 5 steps: the mean is right, the only
    approximation of DDPM is the variance choice."""
    num_steps = 5
    policy = gaussian_policy(num_steps)
    betas, abar = cosine_alphas_cumprod(num_steps)
    t = torch.arange(num_steps, 0, -1)
    c0 = abar[t - 1].sqrt() * betas[t] / (1 - abar[t])
    extra = c0**2 * STD**2 * (1 - abar[t]) / (abar[t] * STD**2 + 1 - abar[t])
    policy.step_std.copy_((policy.posterior_std.double() ** 2 + extra).sqrt().float())
    x = final_latents(policy, "sde")
    assert abs(gaussian_chain_std(num_steps, STD, "sde", exact_reverse_var=True)[0] - STD) < 1e-6
    torch.testing.assert_close(x.std(0), torch.full((2,), STD), atol=0, rtol=0.02)
    torch.testing.assert_close(x.mean(0), torch.tensor(MU), atol=0.005, rtol=0)


# --------------------------------------------------------------------------------------------------------------
# Chain log-probs and denoise


def small_policy(num_steps=5, min_std=0.1, clip=False, normalize=True, horizon=2, act_dim=3, obs_dim=4, seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind="diffusion", horizon=horizon, denoising_steps=num_steps, hidden_dim=32, num_layers=2,
                       time_embed_dim=8, min_std=min_std, clip_intermediate=clip, noise_clip=3.0,
                       normalize_log_prob=normalize)
    return DiffusionPolicy(obs_dim, act_dim, cfg)


def stepwise_log_prob(policy: DiffusionPolicy, obs, latents):
    """Per step, one at a time: DDPM posterior mean from x0_hat written out here, std max(posterior, min_std)."""
    num_steps, dim = policy.num_steps, policy.chunk_dim
    betas, abar = cosine_alphas_cumprod(num_steps)
    total = torch.zeros(latents.shape[:2], dtype=torch.float64)
    for k in range(num_steps):
        t = num_steps - k
        x = latents[:, :, k].double()
        with torch.no_grad():
            eps = policy.epsilon(latents[:, :, k], torch.tensor(t / num_steps, dtype=latents.dtype),
                                 obs[:, None, :]).double()
        x0 = (x - (1 - abar[t]).sqrt() * eps) / abar[t].sqrt()
        if policy.cfg.clip_intermediate:
            x0 = x0.clamp(-1, 1)
        mean = (abar[t - 1].sqrt() * betas[t] * x0 + (1 - betas[t]).sqrt() * (1 - abar[t - 1]) * x) / (1 - abar[t])
        std = max(math.sqrt(betas[t] * (1 - abar[t - 1]) / (1 - abar[t])), policy.cfg.min_std)
        z = (latents[:, :, k + 1].double() - mean) / std
        total += (-0.5 * z**2 - math.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    if policy.cfg.normalize_log_prob:
        total = total / (num_steps * dim)
    return total


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("clip", [False, True])
def test_chain_log_prob_matches_stepwise_and_sampler(normalize, clip):
    policy = small_policy(clip=clip, normalize=normalize)
    torch.manual_seed(2)
    obs = torch.randn(3, policy.obs_dim)
    chain = policy.sample_chain(obs, 4, "sde", generator=torch.Generator().manual_seed(3))
    assert chain.latents.shape == (3, 4, 6, policy.chunk_dim) and chain.log_prob.shape == (3, 4)
    with torch.no_grad():
        batched = policy.chain_log_prob(obs, chain.latents)
    rtol = 0 if normalize else 1e-6
    torch.testing.assert_close(batched, chain.log_prob, atol=1e-5, rtol=rtol)
    if not normalize:
        normalized = small_policy(clip=clip, normalize=True)
        with torch.no_grad():
            per_dim = normalized.chain_log_prob(obs, chain.latents)
        torch.testing.assert_close(per_dim * (5 * policy.chunk_dim), batched, atol=1e-4, rtol=1e-6)
    # Against the hand-written per-step formula in float64 (same weights, schedule built in float64): the
    # untrained network's x0_hat = (x - ...)/sqrt(abar_K) reaches ~250 without the clip, which float32 rounding
    # (not the formula) would blur at 1e-5.
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        policy64 = DiffusionPolicy(policy.obs_dim, policy.act_dim, policy.cfg)
    finally:
        torch.set_default_dtype(default)
    policy64.load_state_dict(policy.state_dict())
    policy, obs = policy64, obs.double()
    chain = policy.sample_chain(obs, 4, "sde", generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        batched = policy.chain_log_prob(obs, chain.latents)
    torch.testing.assert_close(batched, stepwise_log_prob(policy, obs, chain.latents), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(batched, chain.log_prob, atol=1e-9, rtol=1e-9)


def test_chain_log_prob_is_one_batched_network_call_and_differentiable():
    policy = gaussian_policy(8, min_std=0.1)
    obs = torch.zeros(2, 1)
    chain = policy.sample_chain(obs, 3, "sde", generator=torch.Generator().manual_seed(0))
    policy.epsilon.calls = 0
    log_prob = policy.chain_log_prob(obs, chain.latents)
    assert policy.epsilon.calls == 1
    torch.testing.assert_close(log_prob, chain.log_prob, atol=1e-5, rtol=0)

    policy = small_policy()
    obs = torch.randn(2, policy.obs_dim)
    chain = policy.sample_chain(obs, 3, "sde")
    assert not chain.latents.requires_grad and not chain.log_prob.requires_grad
    policy.chain_log_prob(obs, chain.latents).sum().backward()
    assert all(p.grad is not None for p in policy.epsilon.parameters())
    assert torch.equal(policy.sample_chain(obs, 3, "ode").log_prob, torch.zeros(2, 3))
    with pytest.raises(ValueError):
        policy.sample_chain(obs, 3, "euler")
    with pytest.raises(ValueError, match="min_std"):  # log-probs are undefined without the clip
        small_policy(min_std=0.0).chain_log_prob(obs, chain.latents)


# --------------------------------------------------------------------------------------------------------------
# Denoising (BC) loss and training


def test_bc_loss_with_exact_epsilon_equals_irreducible_value():
    """For a ~ N(mu, s^2 I) and the exact E[eps | x_t], the loss is the mean over t ~ U{1..K} of
    Var(eps | x_t) = 1 - (1 - abar_t) / var_t = abar_t s^2 / var_t per dim."""
    num_steps, n = 10, 200_000
    policy = gaussian_policy(num_steps)
    torch.manual_seed(0)
    actions = torch.tensor(MU) + STD * torch.randn(n, 2)
    loss = policy.bc_loss(torch.zeros(n, 1), actions).item()
    abar = policy.alphas_cumprod.double()[1:]
    expected = (abar * STD**2 / (abar * STD**2 + 1 - abar)).mean().item()
    assert abs(loss - expected) < 0.02 * expected, (loss, expected)
    # An epsilon of the wrong target (mean shifted by 0.5) is far from the optimum, so the check has teeth.
    policy.epsilon = ExactGaussianEpsilon(policy.alphas_cumprod, (0.8, 0.3), STD)
    assert policy.bc_loss(torch.zeros(n, 1), actions).item() > 1.5 * expected


# --------------------------------------------------------------------------------------------------------------
# OGPO on a diffusion policy


def test_ogpo_updates_a_diffusion_policy():
    from ogpo.algos.ogpo import OGPO, ppo_clip_loss

    torch.manual_seed(0)
    overrides = {"policy.kind": "diffusion", "policy.hidden_dim": 32, "policy.num_layers": 2,
                 "policy.time_embed_dim": 8, "critic.hidden_dim": 32, "critic.num_layers": 2, "critic.num_critics": 3,
                 "actor.num_states": 8, "actor.group_size": 8, "critic.batch_size": 16, "actor.bc_batch_size": 16}
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo+", overrides=overrides)
    policy = make_policy(1, 2, cfg.policy)
    assert isinstance(policy, DiffusionPolicy)
    algo = OGPO(policy, cfg)
    # Before any update the EMA target equals the policy: the PPO ratio is exactly 1.
    obs = torch.randn(8, 1)
    chain = algo.policy_target.sample_chain(obs, 8, "sde")
    log_prob = algo.policy.chain_log_prob(obs, chain.latents)
    torch.testing.assert_close(log_prob, chain.log_prob, atol=1e-5, rtol=0)
    _, ratio, clipped = ppo_clip_loss(log_prob, chain.log_prob, torch.randn(8, 8), cfg.actor.clip_eps)
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=1e-5, rtol=0)
    assert clipped.item() == 0.0
    _, stats = algo.extraction_loss(obs)
    assert stats["actor/ratio_dev"].item() < 1e-5

    replay = filled_replay()
    before = [p.detach().clone() for p in algo.policy.parameters()]
    for _ in range(2):
        metrics = algo.update(replay)
        for key in ("critic/loss", "actor/extraction_loss", "actor/bc_loss", "actor/grad_norm"):
            assert torch.isfinite(torch.as_tensor(metrics[key])), (key, metrics[key])
    assert algo.actor_updates == 2
    assert any(not torch.equal(p, b) for p, b in zip(algo.policy.parameters(), before))
