"""The alternative extractions compared in the paper: AWR (three weightings), FPO and BPTT on the OGPO+ core."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ogpo import OGPOError
from ogpo.algos import ALGORITHMS, make_algorithm
from ogpo.algos.awr import AWR, awr_weights, flow_matching_residual
from ogpo.algos.bptt import BPTT
from ogpo.algos.fpo import FPO, cfm_loss, fpo_log_ratio
from ogpo.algos.ogpo import ppo_clip_loss
from ogpo.config import build_config
from ogpo.critics import aggregate
from ogpo.envs.toy import MODES
from ogpo.policies import make_policy
from helpers import filled_replay, same, snapshot

E = math.e


def tiny_algo(algo: str, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    base = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.time_embed_dim": 8, "critic.hidden_dim": 32,
            "critic.num_layers": 2, "critic.num_critics": 3, "actor.num_states": 8, "actor.group_size": 8,
            "critic.batch_size": 16, "actor.bc_batch_size": 16, "awr.num_samples": 4, "fpo.num_samples": 4,
            "bptt.num_samples": 2}
    cfg = build_config("cpu", task="toy-bimodal", algo=algo, overrides={**base, **overrides})
    return make_algorithm(make_policy(1, 2, cfg.policy), cfg)


# --------------------------------------------------------------------------------------------------------------
# AWR weights


def test_awr_weights_closed_form():
    adv = torch.tensor([-2.0, -0.5, 0.0, 0.5, 3.0, 10.0])
    sym = torch.tensor([E**-2, E**-0.5, 1.0, E**0.5, 20.0, 20.0])  # e^3 = 20.09 is clamped
    asym = torch.tensor([1.0, 1.0, 1.0, E**0.5, 20.0, 20.0])  # exp(max(A, 0)): non-positive A keep weight 1
    pos = torch.tensor([0.0, 0.0, 0.0, E**0.5, 20.0, 20.0])  # only A > 0 is cloned
    torch.testing.assert_close(awr_weights(adv, "symmetric", 1.0, 20.0), sym)
    torch.testing.assert_close(awr_weights(adv, "asymmetric", 1.0, 20.0), asym)
    torch.testing.assert_close(awr_weights(adv, "positive", 1.0, 20.0), pos)
    # The temperature divides A; the clamp is on the weight.
    torch.testing.assert_close(awr_weights(adv, "symmetric", 2.0, 5.0),
                               torch.tensor([E**-1, E**-0.25, 1.0, E**0.25, E**1.5, 5.0]))
    # No overflow for huge A / beta, and the weights are data (no gradient to the advantages).
    huge = torch.tensor([1e4, -1e4], requires_grad=True)
    w = awr_weights(huge, "symmetric", 1e-3, 20.0)
    torch.testing.assert_close(w, torch.tensor([20.0, 0.0]))
    assert not w.requires_grad
    with pytest.raises(ValueError):
        awr_weights(adv, "softmax")
    with pytest.raises(ValueError):
        awr_weights(adv, "symmetric", beta=0.0)


def test_flow_matching_residual_is_bc_loss_unreduced():
    """AWR and FPO evaluate FlowPolicy.bc_loss's own path per sample: same draws give the same mean loss."""
    algo = tiny_algo("awr")
    obs, actions = torch.randn(6, 1), torch.rand(6, 2) * 2 - 1
    torch.manual_seed(5)
    expected = algo.policy.bc_loss(obs, actions)
    torch.manual_seed(5)
    noise, t = torch.randn_like(actions), torch.rand(6)  # bc_loss's draw order
    residual = flow_matching_residual(algo.policy, obs, actions[:, None], t[None, :, None], noise[None, :, None])
    assert residual.shape == (1, 6, 1, 2)
    torch.testing.assert_close(residual.square().mean(), expected)


def test_awr_loss_reduces_to_flow_matching_at_infinite_temperature():
    algo = tiny_algo("awr", **{"awr.beta": 1e9})
    loss, stats = algo.extraction_loss(torch.randn(8, 1))
    torch.testing.assert_close(stats["awr/weight_mean"], torch.tensor(1.0))
    torch.testing.assert_close(loss.detach(), stats["awr/cfm_loss"], rtol=1e-5, atol=1e-6)


def test_awr_variant_option_changes_the_loss():
    replay = filled_replay()
    losses = {}
    for variant in ("symmetric", "asymmetric", "positive"):
        algo = tiny_algo("awr", **{"awr.variant": variant, "awr.beta": 0.05})
        assert isinstance(algo, AWR) and algo.cfg.awr.variant == variant
        torch.manual_seed(7)
        loss, stats = algo.extraction_loss(replay.sample_obs(8))
        losses[variant] = loss.item()
        if variant == "positive":
            assert 0 < stats["awr/weight_zero"].item() < 1  # the non-positive half of each group is dropped
        else:
            assert stats["awr/weight_zero"].item() == 0
    values = list(losses.values())
    assert all(math.isfinite(v) for v in values)
    assert len({round(v, 6) for v in values}) == 3, losses


def test_awr_positive_only_sends_no_gradient_from_non_positive_advantages(monkeypatch):
    """With every advantage <= 0 (a group of identical scores) positive-only AWR clones nothing."""
    algo = tiny_algo("awr", **{"awr.variant": "positive"})
    monkeypatch.setattr(algo, "score_chains", lambda obs, actions, frames=None: torch.zeros(3, *actions.shape[:2]))
    loss, stats = algo.extraction_loss(torch.randn(8, 1))
    assert loss.item() == 0.0 and stats["awr/weight_zero"].item() == 1.0
    loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in algo.policy.parameters())


# --------------------------------------------------------------------------------------------------------------
# FPO ratio


def test_fpo_log_ratio_closed_form():
    same_losses = torch.rand(4, 3) * 3
    assert torch.equal(fpo_log_ratio(same_losses, same_losses), torch.zeros(4, 3))  # identical policies: r = 1
    new = torch.tensor([[0.5, 6.0, 0.0], [1.0, 1.0, 9.0]])  # [N = 2, 3]
    old = torch.tensor([[1.0, 1.0, 9.0], [1.5, 0.5, 0.0]])
    # Losses clipped to [0, 4] then differenced (old - new), then clipped to +-2.
    per_draw = torch.tensor([[0.5, -3.0, 4.0], [0.5, -0.5, -4.0]]).clamp(-2, 2)
    torch.testing.assert_close(fpo_log_ratio(new, old, 4.0, 2.0), per_draw)
    torch.testing.assert_close(fpo_log_ratio(new, old, 4.0, 2.0, per_sample=False),
                               torch.tensor([0.5, -3.5 / 2, 0.0]))
    # Disabled loss clamp: only the difference clamp applies.
    torch.testing.assert_close(fpo_log_ratio(new, old, 0.0, 5.0),
                               torch.tensor([[0.5, -5.0, 5.0], [0.5, -0.5, -5.0]]))
    # Lower new loss = higher likelihood = ratio > 1; the gradient reaches only unclipped new losses.
    new = torch.tensor([0.5, 3.0, 5.0, 0.1], requires_grad=True)
    old = torch.tensor([1.0, 2.0, 1.0, 9.0])
    log_r = fpo_log_ratio(new, old, 4.0, 2.0)
    assert log_r[0] > 0 and log_r[1] < 0
    log_r.sum().backward()
    torch.testing.assert_close(new.grad, torch.tensor([-1.0, -1.0, 0.0, 0.0]))  # 5 > clamp 4; 4 - 0.1 > 2


def test_cfm_loss_squared_and_huber():
    res = torch.tensor([[0.5, -2.0], [1.0, 0.0]])
    torch.testing.assert_close(cfm_loss(res), torch.tensor([4.25, 1.0]))
    torch.testing.assert_close(cfm_loss(res, huber_delta=1.0), torch.tensor([0.25 + 3.0, 1.0]))


def test_fpo_ratio_is_one_before_the_first_update():
    algo = tiny_algo("fpo")
    assert isinstance(algo, FPO)
    loss, stats = algo.extraction_loss(torch.randn(8, 1))
    assert stats["actor/ratio_dev"].item() == 0.0 and stats["actor/clip_frac"].item() == 0.0
    torch.testing.assert_close(stats["fpo/cfm_loss_old"], stats["fpo/cfm_loss_new"])
    assert abs(loss.item()) < 1e-6  # ratio 1 times centred advantages


@pytest.mark.parametrize("per_sample", [True, False])
def test_fpo_step_raises_the_ratio_of_positive_advantages(per_sample):
    """One surrogate step on fixed actions/draws: positive-advantage actions gain likelihood ratio, negative lose."""
    algo = tiny_algo("fpo", **{"fpo.per_sample": per_sample})
    policy, old = algo.policy, algo.policy_target
    torch.manual_seed(3)
    obs, actions = torch.randn(4, 1), torch.rand(4, 6, 2) * 2 - 1
    adv = torch.randn(4, 6)
    adv = adv - adv.mean(-1, keepdim=True)
    t, noise = torch.rand(16, 4, 6), torch.randn(16, 4, 6, 2)

    def log_ratio():
        with torch.no_grad():
            loss_old = cfm_loss(flow_matching_residual(old, obs, actions, t, noise))
        return fpo_log_ratio(cfm_loss(flow_matching_residual(policy, obs, actions, t, noise)), loss_old,
                             100.0, 100.0, per_sample)

    lr0 = log_ratio()
    assert lr0.abs().max() == 0
    loss, _, _ = ppo_clip_loss(lr0, torch.zeros_like(lr0), adv.expand_as(lr0), clip_eps=0.5)
    opt = torch.optim.SGD(policy.parameters(), lr=1e-2)
    loss.backward()
    opt.step()
    moved = log_ratio().detach()
    moved = moved.mean(0) if per_sample else moved  # [4, 6]
    assert (moved * adv).sum() > 0
    assert moved[adv > 0].mean() > 0 > moved[adv < 0].mean()


# --------------------------------------------------------------------------------------------------------------
# Shared: each method updates the policy only, through the shared OGPO+ actor step


@pytest.mark.parametrize("name", ["awr", "fpo", "bptt"])
def test_registered_with_ogpo_plus_switches(name):
    info = ALGORITHMS[name]
    assert info.cls.name == name and info.description and "flow" in info.policies
    cfg = build_config("cpu", task="toy-bimodal", algo=name)
    assert cfg.actor.bc_weight == 1.0 and cfg.actor.critic_on_success and cfg.actor.advantage == "vanilla"


@pytest.mark.parametrize("name", ["awr", "fpo", "bptt"])
def test_actor_update_changes_policy_only(name):
    algo = tiny_algo(name)
    replay = filled_replay()
    critic, critic_target = snapshot(algo.critic), snapshot(algo.critic_target)
    policy, policy_target = snapshot(algo.policy), snapshot(algo.policy_target)
    stats = algo.update_actor(replay)
    assert same(algo.critic, critic) and same(algo.critic_target, critic_target)
    assert all(p.grad is None for p in algo.critic.parameters())
    assert all(p.grad is None for p in algo.critic_target.parameters())
    assert all(p.requires_grad for p in algo.critic.parameters())  # BPTT's freeze is undone
    assert not same(algo.policy, policy) and not same(algo.policy_target, policy_target)
    assert algo.actor_updates == 1 and algo.critic_updates == 0
    for key in ("actor/extraction_loss", "actor/bc_loss", "actor/grad_norm"):
        assert torch.isfinite(stats[key]), (key, stats[key])
    # The full update (critic TD step, then actor step) runs too and its critic step still trains the critic.
    metrics = algo.update(replay)
    assert all(torch.isfinite(v).all() for v in metrics.values()), metrics
    assert not same(algo.critic, critic)


# --------------------------------------------------------------------------------------------------------------
# BPTT


def test_bptt_gradient_flows_through_the_chain_into_the_policy_only():
    algo = tiny_algo("bptt")
    assert isinstance(algo, BPTT)
    obs = torch.randn(8, 1)
    torch.manual_seed(11)
    loss, stats = algo.extraction_loss(obs)
    assert math.isnan(stats["bptt/noise_grad_norm"].item())  # filled by the backward pass
    loss.backward()
    grads = [p.grad for p in algo.policy.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0
    assert all(p.grad is None for p in algo.critic.parameters())
    assert all(p.grad is None for p in algo.policy_target.parameters())
    # The recorded norm is the per-sample |dQ/d eps| of the same chain, recomputed here by hand.
    torch.manual_seed(11)
    obs_rep = obs.repeat_interleave(algo.cfg.bptt.num_samples, 0)
    noise = torch.randn(len(obs_rep), 2, requires_grad=True)
    actions = algo.policy.denoise(obs_rep, noise, "ode")
    q = aggregate(algo.critic(obs_rep, actions), "mean")
    torch.testing.assert_close(-q.mean(), loss.detach())
    d_noise, d_action = torch.autograd.grad(q.sum(), [noise, actions])
    torch.testing.assert_close(stats["bptt/noise_grad_norm"], d_noise.norm(dim=-1).mean())
    torch.testing.assert_close(stats["bptt/action_grad_norm"], d_action.norm(dim=-1).mean())
    assert stats["bptt/noise_grad_norm"] > 0
    torch.testing.assert_close(stats["bptt/chain_gain"], stats["bptt/noise_grad_norm"] / stats["bptt/action_grad_norm"])


@pytest.mark.parametrize("overrides", [{"bptt.mode": "sde"}, {"bptt.critic": "target"}])
def test_bptt_options_run_and_log_finite_chain_gradients(overrides):
    algo = tiny_algo("bptt", **overrides)
    stats = algo.update_actor(filled_replay())
    for key in ("bptt/noise_grad_norm", "bptt/action_grad_norm", "actor/grad_norm"):
        assert torch.isfinite(stats[key]) and stats[key] > 0, (key, stats[key])
    assert all(p.grad is None for p in algo.critic.parameters())


def test_bptt_takes_a_diffusion_policy_and_awr_fpo_refuse_it():
    algo = tiny_algo("bptt", **{"policy.kind": "diffusion"})
    critic, policy = snapshot(algo.critic), snapshot(algo.policy)
    stats = algo.update_actor(filled_replay())
    assert same(algo.critic, critic) and not same(algo.policy, policy)
    assert all(torch.isfinite(stats[k]) for k in ("bptt/noise_grad_norm", "actor/extraction_loss", "actor/grad_norm"))
    for name in ("awr", "fpo"):  # their losses are flow-matching losses
        with pytest.raises(OGPOError, match="flow"):
            tiny_algo(name, **{"policy.kind": "diffusion"})


def test_bptt_critic_option_selects_the_ensemble():
    algo = tiny_algo("bptt")
    with torch.no_grad():  # make the target ensemble differ from the online one
        for p in algo.critic_target.parameters():
            p.add_(0.5)
    obs = torch.randn(8, 1)
    torch.manual_seed(0)
    online, _ = algo.extraction_loss(obs)
    algo.cfg.bptt.critic = "target"
    torch.manual_seed(0)
    target, _ = algo.extraction_loss(obs)
    assert online.item() != target.item()


# --------------------------------------------------------------------------------------------------------------
# Behaviour on toy-bimodal's value landscape


class BimodalValue(nn.Module):
    """A fixed, exact critic: toy-bimodal's two mode bumps (widened to std 0.3), replicated over M heads."""

    def __init__(self, heads: int):
        super().__init__()
        self.heads = heads
        self.register_buffer("modes", torch.tensor(MODES, dtype=torch.float32))

    def forward(self, obs, actions):
        sq = ((actions[:, None, :] - self.modes) ** 2).sum(-1)  # [N, 2]
        return torch.exp(-sq / (2 * 0.3**2)).max(-1).values.expand(self.heads, -1)


@pytest.mark.parametrize("name,overrides", [
    ("awr", {"awr.variant": "positive", "awr.beta": 0.05}),  # the brief's check: positive-only AWR
    ("fpo", {"actor.clip_eps": 0.2}),
    ("bptt", {"bptt.critic": "target"}),
])
def test_extraction_raises_the_value_of_samples(name, overrides):
    """With an exact fixed critic (toy-bimodal's mode bumps) each extraction alone moves samples uphill."""
    algo = tiny_algo(name, **{"actor.lr": 3e-3, "actor.lr_warmup": 1, "actor.lr_end": 3e-3, "actor.bc_weight": 0.0,
                              "actor.tau": 0.5, "actor.group_size": 16, "policy.hidden_dim": 64, **overrides})
    algo.critic_target = BimodalValue(3)
    replay = filled_replay()
    obs = replay.sample_obs(256)

    def mean_value():
        return algo.critic_target(obs, algo.policy_target.sample(obs, "ode"))[0].mean().item()

    before = mean_value()
    for _ in range(60):
        algo.update_actor(replay)
    after = mean_value()
    assert after > before + 0.1, (before, after)
