"""Closed-form checks of the OGPO actor update, the critic ensemble and the shared optimisation helpers."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from ogpo.algos import make_algorithm
from ogpo.algos.base import warmup_cosine
from ogpo.algos.ogpo import conservative_advantage, group_advantages, ppo_clip_loss
from ogpo.buffers import ReplayBuffer
from ogpo.config import CriticConfig, build_config
from ogpo.critics import CriticEnsemble, EnsembleLayerNorm, EnsembleLinear, aggregate, critic_loss, ema_update, td_target
from ogpo.policies import make_policy
from helpers import filled_replay, same, snapshot


# --------------------------------------------------------------------------------------------------------------
# Advantages


def test_conservative_advantage_sign_consensus():
    per_head = torch.tensor([
        # all +   all -   mixed   zero+pos  all + (min in head 3)
        [1.0, -1.0, 1.0, 0.0, 4.0],
        [2.0, -2.0, -1.0, 1.0, 3.0],
        [3.0, -3.0, 2.0, 2.0, 0.5],
    ])  # [M=3, 5 actions]
    expected = torch.tensor([1.0, -1.0, 0.0, 0.0, 0.5])
    assert torch.equal(conservative_advantage(per_head), expected)
    # Extra leading dims ([M, B, G]) are handled elementwise.
    stacked = torch.stack([per_head, -per_head], dim=1)  # [3, 2, 5]
    assert torch.equal(conservative_advantage(stacked), torch.stack([expected, -expected]))


def test_group_advantages_conservative_is_consensus_of_per_head_centred_values():
    torch.manual_seed(0)
    q = torch.randn(4, 3, 6)  # [M, B, G]
    per_head = q - q.mean(-1, keepdim=True)
    expected = torch.zeros(3, 6)
    for b in range(3):
        for g in range(6):
            col = per_head[:, b, g]
            if (col > 0).all():
                expected[b, g] = col.min()
            elif (col < 0).all():
                expected[b, g] = col.max()
    torch.testing.assert_close(group_advantages(q, "conservative"), expected)


@pytest.mark.parametrize("aggregation", ["mean", "min"])
def test_vanilla_group_advantages(aggregation):
    torch.manual_seed(0)
    q = torch.randn(5, 4, 8, dtype=torch.float64) + torch.arange(4.0, dtype=torch.float64)[:, None] * 10  # [M, B, G]
    adv = group_advantages(q, "vanilla", aggregation)
    q_agg = q.mean(0) if aggregation == "mean" else q.min(0).values
    torch.testing.assert_close(adv, q_agg - q_agg.mean(-1, keepdim=True))
    torch.testing.assert_close(adv.sum(-1), torch.zeros(4, dtype=torch.float64), atol=1e-12, rtol=0)

    dropped = group_advantages(q, "vanilla", aggregation, drop_negative=True)
    assert (dropped >= 0).all()
    torch.testing.assert_close(dropped, adv.clamp(min=0))

    normed = group_advantages(q, "vanilla", aggregation, group_std_norm=True)
    torch.testing.assert_close(normed.std(-1), torch.ones(4, dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(normed.sum(-1), torch.zeros(4, dtype=torch.float64), atol=1e-12, rtol=0)
    with pytest.raises(ValueError):
        group_advantages(q, "gae")


# --------------------------------------------------------------------------------------------------------------
# PPO surrogate


def test_ppo_clip_loss_closed_form():
    eps = 0.2
    log_prob = torch.log(torch.tensor([1.5, 0.5, 1.1, 0.9, 1.5, 0.5]))
    old = torch.zeros(6)
    adv = torch.tensor([2.0, 2.0, -1.0, 3.0, -1.0, -4.0])
    loss, ratio, clipped = ppo_clip_loss(log_prob, old, adv, eps)
    r = torch.tensor([1.5, 0.5, 1.1, 0.9, 1.5, 0.5])
    # min(r A, clip(r) A) per element, written out:
    surrogate = torch.tensor([
        1.2 * 2.0,  # r > 1+eps, A > 0: clipped
        0.5 * 2.0,  # r < 1-eps, A > 0: unclipped (pessimistic)
        1.1 * -1.0,  # inside the interval
        0.9 * 3.0,  # inside the interval
        1.5 * -1.0,  # r > 1+eps, A < 0: unclipped (pessimistic)
        0.8 * -4.0,  # r < 1-eps, A < 0: clipped
    ])
    torch.testing.assert_close(ratio, r)
    torch.testing.assert_close(loss, -surrogate.mean())
    assert clipped.item() == pytest.approx(4 / 6)


def test_ppo_clip_loss_gradient_vanishes_where_clipped():
    log_prob = torch.log(torch.tensor([1.5, 0.5, 1.1])).requires_grad_(True)
    adv = torch.tensor([2.0, -4.0, 1.0])
    loss, _, _ = ppo_clip_loss(log_prob, torch.zeros(3), adv, 0.2)
    loss.backward()
    # d(-r A / n)/d log r = -r A / n where unclipped, 0 where clipped.
    torch.testing.assert_close(log_prob.grad, torch.tensor([0.0, 0.0, -1.1 * 1.0 / 3]))


# --------------------------------------------------------------------------------------------------------------
# The OGPO algorithm on a tiny config


def tiny_algo(seed=0, **overrides):
    torch.manual_seed(seed)
    base = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.time_embed_dim": 8, "critic.hidden_dim": 32,
            "critic.num_layers": 2, "critic.num_critics": 3, "actor.num_states": 8, "actor.group_size": 8,
            "critic.batch_size": 16, "actor.bc_batch_size": 16}
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo", overrides={**base, **overrides})
    policy = make_policy(1, 2, cfg.policy)
    return make_algorithm(policy, cfg)


def test_ppo_ratio_is_one_before_first_update():
    algo = tiny_algo()
    assert algo.cfg.policy.normalize_log_prob and algo.cfg.policy.clip_intermediate  # reference defaults
    torch.manual_seed(1)
    obs = torch.randn(8, 1)
    chain = algo.policy_target.sample_chain(obs, 8, "sde")
    log_prob = algo.policy.chain_log_prob(obs, chain.latents)
    torch.testing.assert_close(log_prob, chain.log_prob, atol=1e-5, rtol=0)
    adv = torch.randn(8, 8)
    loss, ratio, clipped = ppo_clip_loss(log_prob, chain.log_prob, adv, algo.cfg.actor.clip_eps)
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=1e-5, rtol=0)
    assert clipped.item() == 0.0
    torch.testing.assert_close(loss, -adv.mean(), atol=1e-5, rtol=0)
    # The same holds inside the algorithm's own loss.
    _, stats = algo.extraction_loss(obs)
    assert stats["actor/ratio_dev"].item() < 1e-5
    assert stats["actor/clip_frac"].item() == 0.0


def test_score_chains_pairs_each_state_with_its_own_chains():
    algo = tiny_algo()
    torch.manual_seed(2)
    obs, actions = torch.randn(3, 1), torch.rand(3, 5, 2) * 2 - 1
    q = algo.score_chains(obs, actions)
    assert q.shape == (3, 3, 5)  # [M, B, G]
    for b in range(3):
        with torch.no_grad():
            direct = algo.critic_target(obs[b:b + 1].expand(5, 1), actions[b])  # [M, G]
        torch.testing.assert_close(q[:, b], direct, atol=1e-6, rtol=1e-6)


def test_actor_loss_sends_no_gradient_to_critic_or_chain():
    algo = tiny_algo()
    captured = {}
    sample_chain, chain_log_prob = algo.policy_target.sample_chain, algo.policy.chain_log_prob

    def recording_sample_chain(*args, **kwargs):
        captured["chain"] = sample_chain(*args, **kwargs)
        return captured["chain"]

    def recording_chain_log_prob(obs, latents, frames=None):
        captured["latents"] = latents
        return chain_log_prob(obs, latents, frames)

    algo.policy_target.sample_chain = recording_sample_chain
    algo.policy.chain_log_prob = recording_chain_log_prob
    torch.manual_seed(3)
    loss, _ = algo.extraction_loss(torch.randn(8, 1))
    assert loss.requires_grad
    assert not captured["chain"].latents.requires_grad and not captured["chain"].log_prob.requires_grad
    assert not captured["latents"].requires_grad
    loss.backward()
    assert all(p.grad is None for p in algo.critic.parameters())
    assert all(p.grad is None for p in algo.critic_target.parameters())
    assert all(p.grad is None for p in algo.policy_target.parameters())
    grads = [p.grad for p in algo.policy.parameters()]
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


@pytest.mark.parametrize("algo_name", ["ogpo", "ogpo+"])
def test_actor_update_changes_policy_only(algo_name):
    overrides = {"actor.bc_weight": 1.0} if algo_name == "ogpo+" else {}
    algo = tiny_algo(**overrides)
    replay = filled_replay()
    critic, critic_target = snapshot(algo.critic), snapshot(algo.critic_target)
    policy, policy_target = snapshot(algo.policy), snapshot(algo.policy_target)
    stats = algo.update_actor(replay)
    assert same(algo.critic, critic) and same(algo.critic_target, critic_target)
    assert all(p.grad is None for p in algo.critic.parameters())
    assert not same(algo.policy, policy)
    assert not same(algo.policy_target, policy_target)  # EMA of the old policy moved
    assert algo.actor_updates == 1 and algo.critic_updates == 0
    # First step of the warm-up schedule.
    a = algo.cfg.actor
    assert stats["actor/lr"].item() == pytest.approx(a.lr / a.lr_warmup)


def test_policy_target_tracks_policy_by_ema():
    algo = tiny_algo()
    replay = filled_replay()
    old_target = snapshot(algo.policy_target)
    algo.update_actor(replay)
    tau = algo.cfg.actor.tau
    for p_t, p_old, p in zip(algo.policy_target.parameters(), old_target, algo.policy.parameters()):
        torch.testing.assert_close(p_t, (1 - tau) * p_old + tau * p, atol=1e-7, rtol=1e-6)


def test_critic_update_leaves_policy_unchanged():
    algo = tiny_algo()
    replay = filled_replay()
    policy, policy_target, critic = snapshot(algo.policy), snapshot(algo.policy_target), snapshot(algo.critic)
    algo.update_critic(replay)
    assert same(algo.policy, policy) and same(algo.policy_target, policy_target)
    assert all(p.grad is None for p in algo.policy.parameters())
    assert not same(algo.critic, critic)


# --------------------------------------------------------------------------------------------------------------
# Critic ensemble


def manual_head(net: nn.Sequential, m: int, x: torch.Tensor) -> torch.Tensor:
    """Head m of the ensemble evaluated on its own weight slices, one layer at a time."""
    for layer in net:
        if isinstance(layer, EnsembleLinear):
            x = x @ layer.weight[m] + layer.bias[m, 0]
        elif isinstance(layer, EnsembleLayerNorm):
            mean = x.mean(-1, keepdim=True)
            var = x.var(-1, unbiased=False, keepdim=True)
            x = (x - mean) / torch.sqrt(var + 1e-5) * layer.weight[m, 0] + layer.bias[m, 0]
        elif isinstance(layer, nn.SiLU):
            x = x * torch.sigmoid(x)
        else:
            raise AssertionError(f"unexpected layer {layer}")
    return x.squeeze(-1)


@pytest.mark.parametrize("layer_norm", [True, False])
def test_critic_ensemble_matches_per_head_loop(layer_norm):
    torch.manual_seed(0)
    cfg = CriticConfig(num_critics=4, hidden_dim=16, num_layers=3, layer_norm=layer_norm)
    critic = CriticEnsemble(obs_dim=3, chunk_dim=5, cfg=cfg)
    with torch.no_grad():  # make LayerNorm affine parameters non-trivial and distinct per head
        for layer in critic.net:
            if isinstance(layer, EnsembleLayerNorm):
                layer.weight.uniform_(0.5, 1.5)
                layer.bias.uniform_(-0.5, 0.5)
    obs, act = torch.randn(7, 3), torch.randn(7, 5)
    calls = []
    hooks = [layer.register_forward_hook(lambda *_: calls.append(1)) for layer in critic.net
             if isinstance(layer, EnsembleLinear)]
    with torch.no_grad():
        q = critic(obs, act)
    for h in hooks:
        h.remove()
    assert q.shape == (4, 7)
    assert len(calls) == 3 + 1  # each layer runs once for all heads: no loop over heads
    x = torch.cat([obs, act], -1)
    with torch.no_grad():
        loop = torch.stack([manual_head(critic.net, m, x) for m in range(4)])
    torch.testing.assert_close(q, loop, atol=1e-5, rtol=1e-5)
    for i in range(4):
        for j in range(i + 1, 4):
            assert (q[i] - q[j]).abs().max() > 1e-3  # independently initialised heads differ


def test_critic_heads_are_independent():
    torch.manual_seed(0)
    critic = CriticEnsemble(obs_dim=2, chunk_dim=2, cfg=CriticConfig(num_critics=3, hidden_dim=8, num_layers=2))
    obs, act = torch.randn(5, 2), torch.randn(5, 2)
    with torch.no_grad():
        before = critic(obs, act)
        critic.net[0].weight[1].add_(torch.randn_like(critic.net[0].weight[1]))  # perturb head 1 only
        after = critic(obs, act)
    assert torch.equal(after[0], before[0]) and torch.equal(after[2], before[2])
    assert (after[1] - before[1]).abs().max() > 1e-3
    # Each head's gradient comes only from its own loss term.
    q = critic(obs, act)
    q[2].sum().backward()
    w = critic.net[0].weight.grad
    assert torch.equal(w[0], torch.zeros_like(w[0])) and torch.equal(w[1], torch.zeros_like(w[1]))
    assert w[2].abs().sum() > 0


def test_td_target_around_episode_end_and_aggregation():
    gamma = 0.9
    # Three chunks of H = 4 with -1 per step: no end (L = 4), terminated after 2 steps, truncated after 3 steps.
    reward_sum = torch.tensor([-(1 + 0.9 + 0.81 + 0.729), -(1 + 0.9), -(1 + 0.9 + 0.81)])
    bootstrap = torch.tensor([gamma**4, 0.0, gamma**3])
    next_q = torch.tensor([[-5.0, -2.0, -3.0],
                           [-7.0, -4.0, -1.0]])  # [M = 2, B = 3]
    torch.testing.assert_close(aggregate(next_q, "mean"), torch.tensor([-6.0, -3.0, -2.0]))
    torch.testing.assert_close(aggregate(next_q, "min"), torch.tensor([-7.0, -4.0, -3.0]))
    with pytest.raises(ValueError):
        aggregate(next_q, "max")
    y_mean = td_target(reward_sum, bootstrap, next_q, "mean")
    y_min = td_target(reward_sum, bootstrap, next_q, "min")
    torch.testing.assert_close(y_mean, torch.tensor([-3.439 + 0.6561 * -6.0, -1.9, -2.71 + 0.729 * -2.0]))
    torch.testing.assert_close(y_min, torch.tensor([-3.439 + 0.6561 * -7.0, -1.9, -2.71 + 0.729 * -3.0]))


def test_critic_loss_closed_form():
    q = torch.tensor([[1.0, 2.0], [0.0, 4.0]])
    target = torch.tensor([0.0, 1.0])
    # head 0: (1 + 1)/2 = 1; head 1: (0 + 9)/2 = 4.5 -> 5.5
    assert critic_loss(q, target).item() == pytest.approx(5.5)


def test_ema_update_closed_form():
    torch.manual_seed(0)
    source, target = nn.Linear(3, 2), nn.Linear(3, 2)
    src, tgt = snapshot(source), snapshot(target)
    ema_update(target, source, 0.25)
    for p_t, t0, s0, p_s in zip(target.parameters(), tgt, src, source.parameters()):
        torch.testing.assert_close(p_t, 0.75 * t0 + 0.25 * s0)
        assert torch.equal(p_s, s0)
    ema_update(target, source, 1.0)
    assert same(target, src)


def test_warmup_cosine_schedule():
    warmup, decay, peak, end = 10, 100, 1e-3, 1e-4
    lr = [warmup_cosine(s, warmup, decay, peak, end) for s in range(warmup + decay + 20)]
    assert lr[0] == pytest.approx(peak / warmup)  # starts near 0
    assert all(b > a for a, b in zip(lr[:warmup], lr[1:warmup]))  # linear warm-up
    assert lr[warmup - 1] == pytest.approx(peak) and lr[warmup] == pytest.approx(peak)
    assert max(lr) == pytest.approx(peak)
    assert lr[warmup + decay // 2] == pytest.approx((peak + end) / 2)  # cosine midpoint
    mid = warmup + 25
    assert lr[mid] == pytest.approx(end + 0.5 * (peak - end) * (1 + math.cos(math.pi * 0.25)))
    assert all(b <= a + 1e-15 for a, b in zip(lr[warmup:], lr[warmup + 1:]))  # non-increasing after warm-up
    assert lr[warmup + decay] == pytest.approx(end)
    assert all(v == pytest.approx(end) for v in lr[warmup + decay:])


def test_best_of_n_clones_each_states_top_scored_chain(monkeypatch):
    algo = tiny_algo(**{"actor.extraction": "best_of_n"})
    replay = filled_replay()
    obs = replay.sample_obs(4)
    captured = {}
    real_sample_chain = type(algo.policy_target).sample_chain

    def capture_chain(self, *args, **kwargs):
        captured["chain"] = real_sample_chain(self, *args, **kwargs)
        return captured["chain"]

    monkeypatch.setattr(type(algo.policy_target), "sample_chain", capture_chain)
    cloned = {}
    monkeypatch.setattr(algo.policy, "bc_loss", lambda o, a, frames=None: cloned.setdefault("actions", a).sum() * 0)
    algo.extraction_loss(obs)
    actions = captured["chain"].actions  # [B, G, D]
    scores = algo.score_chains(obs, actions).mean(0)  # [B, G], mean aggregation
    expected = actions[torch.arange(4), scores.argmax(-1)]
    assert torch.equal(cloned["actions"], expected)


def test_critic_on_success_draws_half_the_batch_from_successful_episodes():
    replay = ReplayBuffer(num_rows=1, capacity=64, obs_dim=1, act_dim=2)
    for t in range(20):  # episode 0 (t < 10) fails, episode 1 succeeds; obs encodes t
        end = t in (9, 19)
        replay.add(torch.tensor([0]), torch.tensor([[float(t)]]), torch.zeros(1, 2), -torch.ones(1),
                   torch.tensor([end and t == 19]), torch.tensor([end and t == 9]), torch.tensor([[t + 1.0]]),
                   torch.tensor([t == 19]))
    half = {"critic.success_batch": "half", "actor.success_min_steps": 1, "critic.batch_size": 64}
    on = tiny_algo(**{"actor.critic_on_success": True, **half})
    off = tiny_algo(**{"actor.critic_on_success": False, **half})
    torch.manual_seed(0)
    batch_on = on.sample_critic_batch(replay).obs[:, 0]
    batch_off = off.sample_critic_batch(replay).obs[:, 0]
    assert len(batch_on) == len(batch_off) == 64
    assert (batch_on[32:] >= 10).all()  # the success half comes only from episode 1
    assert (batch_off < 10).any() and (batch_on[:32] < 10).any()


def test_actor_update_every_sets_the_actor_to_critic_update_ratio():
    algo = tiny_algo(**{"train.actor_update_every": 3})
    replay = filled_replay()
    for _ in range(9):
        algo.update(replay)
    assert (algo.critic_updates, algo.actor_updates) == (9, 3)


def test_the_actor_waits_for_the_critic_warmup_then_keeps_its_ratio():
    algo = tiny_algo(**{"train.actor_update_every": 2, "actor.critic_warmup_updates": 5})
    replay = filled_replay()
    before = [p.detach().clone() for p in algo.policy.parameters()]
    reports = [algo.update(replay) for _ in range(5)]
    assert algo.actor_updates == 0 and not any("actor/grad_norm" in r for r in reports)
    assert all(torch.equal(p, q) for p, q in zip(before, algo.policy.parameters()))
    reports = [algo.update(replay) for _ in range(4)]
    assert (algo.critic_updates, algo.actor_updates) == (9, 2)
    assert ["actor/grad_norm" in r for r in reports] == [True, False, True, False]
