"""The off-policy baselines QC, DSRL (noise aliasing) and EXPO on tiny toy-bimodal configs: updates, exact
resume through a checkpoint, their acting rules against brute force, and that every option has an effect."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ogpo.algos import ALGORITHMS, critic_pretrain_steps, make_algorithm
from ogpo.algos.sac import TanhGaussian, ensemble_value, select_heads
from ogpo.critics import score_candidates
from ogpo.buffers import ReplayBuffer
from ogpo.config import build_config
from ogpo.envs.registry import get_task
from ogpo.envs.toy import SUCCESS_REWARD, bimodal_expert, bimodal_reward
from ogpo.policies import make_policy
from ogpo.train.checkpoint import group_sha256, load_checkpoint, save_checkpoint
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain
from ogpo.train.rundir import read_provenance
from helpers import assert_groups_equal, filled_replay, fill_noise_chunks, same

BASELINES = ("qc", "dsrl", "expo")
TINY = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.time_embed_dim": 8, "policy.denoising_steps": 4,
        "critic.hidden_dim": 32, "critic.num_layers": 2, "critic.num_critics": 3, "critic.batch_size": 16,
        "actor.num_states": 8, "actor.bc_batch_size": 16, "qc.best_of_n": 8, "expo.num_samples": 4,
        "critic.discount": 0.9}  # toy-bimodal's own discount is 0, which would hide every TD-target option


NA = {"dsrl.variant": "na"}


def tiny_algo(name: str, seed: int = 0, kind: str = "flow", **overrides):
    """A tiny method on toy-bimodal; DSRL's noise variant comes with 32 executed chunks in its own buffer."""
    torch.manual_seed(seed)
    cfg = build_config("cpu", task="toy-bimodal", algo=name, overrides={**TINY, "policy.kind": kind, **overrides})
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    if name == "dsrl" and algo.noise_space:
        fill_noise_chunks(algo)
    return algo


def params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def fingerprint(algo) -> torch.Tensor:
    """Every parameter of every network, flattened, plus actions for fixed states and a fixed generator."""
    flat = [p.detach().flatten() for m in algo.modules().values() for p in m.parameters()]
    actions = algo.act(torch.linspace(-1, 1, 6)[:, None], "sde", torch.Generator().manual_seed(7))
    return torch.cat(flat + [actions.flatten()])


# --------------------------------------------------------------------------------------------------------------
# Shared contract


def test_registered_with_presets_and_the_papers_verdict():
    verdicts = {"qc": "one mode", "dsrl": "support", "expo": "support"}
    for name in BASELINES:
        info = ALGORITHMS[name]
        assert verdicts[name] in info.description and info.policies == ("flow", "diffusion")
        assert info.switches.items() >= {"actor.bc_weight": 0.0, "actor.critic_on_success": False}.items()
        cfg = build_config("cpu", task="toy-bimodal", algo=name)
        assert cfg.actor.bc_weight == 0.0 and not cfg.actor.critic_on_success
    # QC and EXPO run their code's constant Adam at 3e-4 and tau 0.005; EXPO's updates are full ones.
    for name in ("qc", "expo"):
        for preset in ("cpu", "paper"):
            cfg = build_config(preset, task="lift", algo=name)
            assert (cfg.actor.lr, cfg.actor.lr_end, cfg.actor.lr_warmup, cfg.critic.lr, cfg.critic.tau) == \
                (3e-4, 3e-4, 0, 3e-4, 0.005)
    paper, cpu = (build_config(p, task="lift", algo="expo") for p in ("paper", "cpu"))
    assert (paper.train.utd, paper.train.actor_update_every, paper.expo.chunk_discount) == (20.0, 1, "per_chunk")
    assert (cpu.train.utd, cpu.train.actor_update_every, cpu.expo.chunk_discount) == (1.0, 1, "per_step")
    assert build_config("paper", task="transport", algo="expo").train.utd == 4.0
    square_qc, hang_qc = (build_config("paper", task=t, algo="qc") for t in ("square", "tool_hang"))
    assert (square_qc.qc.best_of_n, square_qc.qc.clone, square_qc.critic.tau) == (8, "success", 0.005)
    assert (hang_qc.qc.best_of_n, hang_qc.qc.clone, hang_qc.critic.tau, hang_qc.critic.num_layers) == (32, "replay", 0.05, 5)
    assert build_config("paper", task="lift", algo="ogpo+").critic.tau == 0.05  # a method's task values stay its own


@pytest.mark.parametrize("name", BASELINES)
def test_updates_are_finite_and_resume_through_a_checkpoint_exactly(name, tmp_path):
    algo = tiny_algo(name)
    replay = filled_replay(24, capacity=64, random_ends=True)
    for _ in range(3):
        metrics = algo.update(replay)
        assert metrics and all(torch.isfinite(torch.as_tensor(v)).all() for v in metrics.values()), metrics
    assert algo.critic_updates == 3 and algo.actor_updates == 3
    # Save as the online loop does: one group per network, the rest (optimisers, counters) in "algo".
    state = algo.state_dict()
    groups = {**{k: state.pop(k) for k in algo.modules()}, "algo": state}
    save_checkpoint(tmp_path, "1", groups, {})
    _, states = load_checkpoint(tmp_path)
    resumed = tiny_algo(name, seed=1)
    assert not torch.equal(fingerprint(resumed), fingerprint(algo))
    resumed.load_state_dict({**states["algo"], **{k: states[k] for k in resumed.modules()}})
    assert torch.equal(fingerprint(resumed), fingerprint(algo))
    assert (resumed.critic_updates, resumed.actor_updates) == (3, 3)
    # Continuing both gives bitwise-identical networks (optimiser moments and temperatures included).
    torch.manual_seed(123)
    for _ in range(2):
        algo.update(replay)
    torch.manual_seed(123)
    for _ in range(2):
        resumed.update(replay)
    assert torch.equal(fingerprint(resumed), fingerprint(algo))


@pytest.mark.parametrize("name", BASELINES)
def test_diffusion_policy_runs(name):
    algo = tiny_algo(name, kind="diffusion")
    replay = filled_replay(24, capacity=64, random_ends=True)
    metrics = algo.update(replay)
    assert all(torch.isfinite(torch.as_tensor(v)).all() for v in metrics.values())
    actions = algo.act(torch.randn(5, 1))
    assert actions.shape == (5, 2) and actions.abs().max() <= 1


@pytest.mark.parametrize("name,key,value", [
    ("qc", "qc.best_of_n", 1), ("qc", "qc.candidate_mode", "sde"), ("qc", "qc.clone", "success"),
    ("dsrl", "dsrl.noise_action_scale", 0.3), ("dsrl", "dsrl.sac_lr", 3e-3), ("dsrl", "dsrl.init_temperature", 0.1),
    ("dsrl", "dsrl.target_entropy", 5.0), ("dsrl", "dsrl.num_min_qs", 2), ("dsrl", "dsrl.backup_entropy", True),
    ("dsrl", "dsrl.variant", "na"), ("dsrl", "dsrl.grad_clip", 0.0),
    ("expo", "expo.edit_scale", 0.5), ("expo", "expo.num_samples", 1), ("expo", "expo.sac_lr", 3e-3),
    ("expo", "expo.init_temperature", 0.1), ("expo", "expo.target_entropy", 5.0), ("expo", "expo.num_min_qs", 0),
    ("expo", "expo.edit_heads", 0), ("expo", "expo.edit_inputs", "replay"), ("expo", "expo.entropy_of", "unit"),
])
def test_every_option_changes_behaviour(name, key, value):
    runs = []
    for overrides in ({}, {key: value}):
        algo = tiny_algo(name, **overrides)
        replay = filled_replay(24, capacity=64, random_ends=True)
        torch.manual_seed(5)
        for _ in range(3):
            algo.update(replay)
        runs.append(fingerprint(algo))
    assert runs[0].shape != runs[1].shape or not torch.equal(runs[0], runs[1])


# --------------------------------------------------------------------------------------------------------------
# Shared pieces


def test_tanh_gaussian_bounds_and_log_prob_against_change_of_variables():
    torch.manual_seed(0)
    head = TanhGaussian(3, 2, 16, 2, scale=1.5, init_temperature=0.5)
    x = torch.randn(4000, 3)
    action, log_prob = head(x)
    assert action.abs().max() <= 1.5 and head.alpha.item() == pytest.approx(0.5)
    # Recompute log N(u) - sum log(1 - tanh(u)^2) from the action itself (atanh), the textbook formula.
    mean, log_std = head.net(x).chunk(2, -1)
    u = torch.atanh((action / 1.5).clamp(-1 + 1e-6, 1 - 1e-6))
    ok = (action / 1.5).abs().max(-1).values < 0.999  # atanh is ill-conditioned at the edge
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1) - torch.log(1 - torch.tanh(u) ** 2).sum(-1)
    torch.testing.assert_close(log_prob[ok], expected[ok], atol=2e-3, rtol=1e-3)
    deterministic, _ = head(x[:3], deterministic=True)
    torch.testing.assert_close(deterministic, 1.5 * torch.tanh(mean[:3]))


def test_select_heads_takes_min_over_a_random_subset():
    q = torch.arange(12.0).view(4, 3)  # head m has values 3m .. 3m+2
    sub, how = select_heads(q, 2, "mean", torch.Generator().manual_seed(0))
    assert how == "min" and sub.shape == (2, 3) and len({int(r[0]) for r in sub}) == 2
    assert torch.equal(select_heads(q, 0, "mean")[0], q) and select_heads(q, 0, "mean")[1] == "mean"
    assert torch.equal(ensemble_value(q, 4, "mean"), q[0])  # all heads when the subset is the whole ensemble
    draws = {tuple(ensemble_value(q, 2, "mean", torch.Generator().manual_seed(s)).tolist()) for s in range(20)}
    assert len(draws) > 1  # the subset is redrawn


# --------------------------------------------------------------------------------------------------------------
# QC


def test_qc_acts_by_best_of_n_under_the_online_critic():
    algo = tiny_algo("qc")
    replay = filled_replay(24, capacity=64, random_ends=True)
    for _ in range(3):
        algo.update(replay)  # online and target critics now differ
    obs = torch.randn(5, 1)
    actions = algo.act(obs, "sde", torch.Generator().manual_seed(3))
    n = algo.cfg.qc.best_of_n
    # ODE candidates from fresh noise whatever the acting mode (qc.candidate_mode, QC's code)
    candidates = algo.policy.sample_chain(obs, n, "ode", torch.Generator().manual_seed(3), with_log_prob=False).actions
    for b in range(5):
        with torch.no_grad():
            scores = [algo.critic(obs[b:b + 1], candidates[b, j:j + 1]).mean().item() for j in range(n)]  # mean agg
        assert torch.equal(actions[b], candidates[b, max(range(n), key=scores.__getitem__)])
    with torch.no_grad():  # the ranking differs from the target critic's, so the test tells them apart
        online = score_candidates(algo.critic, obs, candidates).mean(0)
        target = score_candidates(algo.critic_target, obs, candidates).mean(0)
    assert not torch.equal(online, target)


def test_qc_td_target_evaluates_the_best_of_n_next_chunk_on_the_target_critic():
    algo = tiny_algo("qc")
    replay = filled_replay(24, capacity=64, random_ends=True)
    algo.update(replay)
    next_obs = torch.randn(6, 1)
    torch.manual_seed(9)
    q, how = algo.target_next_q(next_obs)
    torch.manual_seed(9)
    best = algo.best_of_n(next_obs, algo.critic)
    with torch.no_grad():
        assert torch.equal(q, algo.critic_target(next_obs, best)) and how == algo.cfg.critic.target_aggregation


def test_qc_more_samples_pick_higher_q_and_the_actor_is_cloned_on_replay():
    algo_1, algo_32 = tiny_algo("qc", **{"qc.best_of_n": 1}), tiny_algo("qc", **{"qc.best_of_n": 32})
    obs = torch.randn(64, 1)
    gen = torch.Generator().manual_seed(0)
    a_1, a_32 = algo_1.act(obs, "sde", gen), algo_32.act(obs, "sde", gen)
    assert not torch.equal(a_1, a_32)
    with torch.no_grad():  # same seed -> same networks; best of 32 scores above one sample per state
        assert algo_32.critic(obs, a_32).mean() > algo_32.critic(obs, a_1).mean()
    snap = params(algo_1.policy)
    stats = algo_1.update_actor(filled_replay(24, capacity=64, random_ends=True))
    assert not same(algo_1.policy, snap) and stats["actor/bc_loss"] > 0


# --------------------------------------------------------------------------------------------------------------
# DSRL


@pytest.mark.parametrize("variant", ["noise", "na"])
def test_dsrl_never_changes_the_base_policy(variant):
    algo = tiny_algo("dsrl", **{"dsrl.variant": variant})
    replay = filled_replay(24, capacity=64, random_ends=True)
    policy, policy_target = params(algo.policy), params(algo.policy_target)
    noise_critic = algo.critic if variant == "noise" else algo.noise_critic
    noise_policy, noise_critic_params = params(algo.noise_policy), params(noise_critic)
    for _ in range(4):
        algo.update(replay)
    assert same(algo.policy, policy) and same(algo.policy_target, policy_target)
    assert all(p.grad is None for p in algo.policy.parameters())
    assert not same(algo.noise_policy, noise_policy) and not same(noise_critic, noise_critic_params)


@pytest.mark.parametrize("scale", [0.3, 1.5])
def test_dsrl_actions_are_the_gcp_of_bounded_noise(scale):
    algo = tiny_algo("dsrl", **{"dsrl.noise_action_scale": scale, "dsrl.eval_noise": "mode"})
    algo.update(filled_replay(24, capacity=64, random_ends=True))
    obs = torch.randn(64, 1)
    for mode in ("sde", "ode"):
        actions = algo.act(obs, mode, torch.Generator().manual_seed(1))
        with torch.no_grad():
            noise, _ = algo.noise_policy(obs, mode == "ode", torch.Generator().manual_seed(1))
            assert noise.abs().max() <= scale
            assert torch.equal(actions, algo.policy.denoise(obs, noise, "ode"))
        if mode == "sde":
            assert noise.abs().max() > 0.5 * scale  # the bound is used, not just respected


@pytest.mark.parametrize("variant", ["noise", "na"])
def test_dsrl_td_target(variant):
    # noise (DSRL's code): Q_W' at w' ~ pi_W(s'), every head by the mean, no soft backup; na with a soft backup and
    # the min of 2 heads: Q_A' at GCP(s', w') minus alpha log pi_W(w'|s')
    soft = {**NA, "dsrl.backup_entropy": True, "dsrl.num_min_qs": 2}
    algo = tiny_algo("dsrl", **({} if variant == "noise" else soft))
    algo.update(filled_replay(24, capacity=64, random_ends=True))
    next_obs = torch.randn(6, 1)
    torch.manual_seed(4)
    q, how = algo.target_next_q(next_obs)
    torch.manual_seed(4)
    with torch.no_grad():
        noise, log_prob = algo.noise_policy(next_obs)
        if variant == "noise":
            expected, expected_how = algo.critic_target(next_obs, noise), "mean"
        else:
            shifted = algo.critic_target(next_obs, algo.policy.denoise(next_obs, noise, "ode")) - algo.noise_policy.alpha * log_prob
            expected, expected_how = select_heads(shifted, 2, "mean")
    torch.testing.assert_close(q, expected)
    assert how == expected_how and q.shape == ((3 if variant == "noise" else 2), 6)


@pytest.mark.parametrize("variant", ["noise", "na"])
def test_dsrl_value_probe_scores_what_it_executed(variant):
    """Noise variant: Q_W' of the noise each evaluated chunk came from, with chunk-level returns; NA: the action
    critic of the chunk, with per-step returns. One (Q, return) pair per decision of a real evaluation."""
    from ogpo.critics import aggregate
    from ogpo.normalization import Normalizer
    from ogpo.train.evaluate import evaluate

    algo = tiny_algo("dsrl", **({"dsrl.variant": variant}))
    algo.update(filled_replay(24, capacity=64, random_ends=True))
    probe = algo.value_probe()
    obs = torch.randn(5, 1)
    chunks = algo.sample(obs, "ode", torch.Generator().manual_seed(2))
    with torch.no_grad():
        scored = algo.sampled_noise if variant == "noise" else chunks
        torch.testing.assert_close(probe.q(obs, chunks), aggregate(algo.critic_target(obs, scored), "mean"))
    assert probe.chunk_reward == ("max" if variant == "noise" else None)
    if variant == "noise":
        with pytest.raises(Exception, match="last `sample` call, of 5 states, not 3"):
            probe.q(obs[:3], chunks[:3])
    task = get_task("toy-bimodal")
    norm = Normalizer(np.zeros(1, np.float32), np.ones(1, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))
    result = evaluate(task, algo.evaluation_policy(), norm, 8, 4, seed=0, probe=probe)
    assert len(probe.pairs) == 8 and np.isfinite(np.asarray(probe.pairs)).all()  # one decision per bandit episode
    assert result["q_vs_mc/mc_mean"] == pytest.approx(result["eval/return"])


def test_dsrl_noise_critic_distils_the_action_critic():
    algo = tiny_algo("dsrl", **NA, **{"critic.lr": 3e-3})
    obs = torch.randn(64, 1)
    losses = [algo.distill_noise_critic(obs)["dsrl/noise_critic_loss"].item() for _ in range(60)]
    assert losses[-1] < 0.2 * losses[0]
    with torch.no_grad():  # Q_W(s, w) ~ Q_A(s, GCP(s, w)) on fresh noise
        noise = torch.randn(64, 2).clamp(-1.5, 1.5)
        gap = algo.noise_critic(obs, noise) - algo.critic(obs, algo.policy.denoise(obs, noise, "ode"))
        assert gap.abs().mean() < 0.5 * algo.critic(obs, algo.policy.denoise(obs, noise, "ode")).abs().mean() + 0.05


def test_dsrl_stays_inside_the_base_policys_support_on_toy_bimodal():
    """Behaviour: a weak BC start, a critic trained on uniform actions (it sees the optima), yet DSRL's actions
    remain among the base policy's samples, and no noise in the box reaches a successful action."""
    torch.manual_seed(0)
    # The set-up needs a base whose ODE samples miss the optima; clipping every ODE step keeps this short BC
    # narrow enough (unclipped, its tails reach within 0.04 of them).
    cfg = build_config("cpu", task="toy-bimodal", algo="dsrl", overrides={
        "policy.hidden_dim": 64, "policy.num_layers": 2, "critic.hidden_dim": 64, "critic.num_layers": 2,
        "critic.num_critics": 2, "critic.batch_size": 64, "policy.clip_ode": True, **NA})
    policy = make_policy(1, 2, cfg.policy)
    demos = torch.as_tensor(bimodal_expert(2000, 0).actions)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    for _ in range(600):
        loss = policy.bc_loss(torch.ones(256, 1), demos[torch.randint(len(demos), (256,))])
        opt.zero_grad()
        loss.backward()
        opt.step()
    algo = make_algorithm(policy, cfg)
    replay, rows = ReplayBuffer(16, 1024, 1, 2), torch.arange(16)
    for _ in range(64):
        a = torch.rand(16, 2) * 2 - 1
        r = torch.as_tensor(bimodal_reward(a.numpy()), dtype=torch.float32)
        replay.add(rows, torch.ones(16, 1), a, r, torch.ones(16, dtype=torch.bool), torch.zeros(16, dtype=torch.bool),
                   torch.ones(16, 1), r >= SUCCESS_REWARD)
    for _ in range(100):
        algo.update(replay)
    with torch.no_grad():
        base = policy.sample_chain(torch.ones(1, 1), 4096, "ode", with_log_prob=False).actions[0]
        acted = torch.cat([algo.act(torch.ones(256, 1), mode) for mode in ("sde", "ode")])
        box = algo.policy.denoise(torch.ones(20000, 1), (torch.rand(20000, 2) * 2 - 1) * cfg.dsrl.noise_action_scale)
    optima = torch.tensor([[-0.6, 0.0], [0.6, 0.0]])
    assert torch.cdist(acted, base).min(1).values.max() < 0.03  # every action sits among base samples
    assert torch.cdist(optima, base).min(1).values.min() > 0.08  # the optima do not
    assert bimodal_reward(box.numpy()).max() < SUCCESS_REWARD  # no steering noise can succeed


# --------------------------------------------------------------------------------------------------------------
# EXPO


@pytest.mark.parametrize("scale", [0.05, 0.5])
def test_expo_acts_within_edit_scale_of_a_base_sample_by_argmax_q(scale):
    algo = tiny_algo("expo", **{"expo.edit_scale": scale})
    algo.update(filled_replay(24, capacity=64, random_ends=True))
    obs = torch.randn(16, 1)
    n = algo.cfg.expo.num_samples
    for mode in ("sde", "ode"):
        actions = algo.act(obs, mode, torch.Generator().manual_seed(2))
        gen = torch.Generator().manual_seed(2)
        candidates = algo.candidates(algo.policy_target, obs, mode, gen)  # [B, 2N, D], bases first
        assert candidates.shape == (16, 2 * n, 2)
        base, edited = candidates[:, :n], candidates[:, n:]
        assert (edited - base).abs().max() <= scale + 1e-6
        with torch.no_grad():
            q = ensemble_value(score_candidates(algo.critic_target, obs, candidates), algo.cfg.expo.num_min_qs,
                               "mean", gen)
        assert torch.equal(actions, candidates[torch.arange(16), q.argmax(-1)])
        assert (actions[:, None] - base).abs().max(-1).values.min(-1).values.max() <= scale + 1e-6
        if mode == "sde":
            assert (edited - base).abs().max() > 0.3 * scale  # the edit is used


def test_expo_trains_the_base_by_bc_and_the_edit_by_sac():
    algo = tiny_algo("expo")
    replay = filled_replay(24, capacity=64, random_ends=True)
    policy, edit, critic = params(algo.policy), params(algo.edit_policy), params(algo.critic)
    stats = algo.update_actor(replay)
    assert not same(algo.policy, policy) and not same(algo.edit_policy, edit)
    assert same(algo.critic, critic) and all(p.grad is None for p in algo.critic.parameters())
    assert stats["actor/bc_loss"] > 0 and stats["sac/alpha"].item() == pytest.approx(algo.cfg.expo.init_temperature)
    alpha = algo.edit_policy.alpha.item()
    assert alpha != pytest.approx(algo.cfg.expo.init_temperature, abs=1e-6)  # the temperature is tuned


def test_expo_td_target_bootstraps_the_selected_next_chunk():
    algo = tiny_algo("expo")
    algo.update(filled_replay(24, capacity=64, random_ends=True))
    next_obs = torch.randn(6, 1)
    torch.manual_seed(8)
    q, how = algo.target_next_q(next_obs)
    torch.manual_seed(8)
    with torch.no_grad():
        candidates = algo.candidates(algo.policy_target, next_obs, algo.cfg.critic.target_sample_mode)
        best, _ = algo.select(next_obs, candidates)
        expected, _ = select_heads(algo.critic_target(next_obs, best), 2, "mean")
    # the chosen rows of the candidates' scoring: the values of scoring them again, up to the kernels' rounding
    torch.testing.assert_close(q, expected)
    assert how == "min"


# --------------------------------------------------------------------------------------------------------------
# Through the online loop


LOOP_SMALL = {"pretrain.max_steps": 100, "pretrain.eval_every": 100, "pretrain.eval_episodes": 8,
              "train.env_steps": 192, "train.warmup_env_steps": 48, "train.checkpoint_every": 96,
              "train.eval_every": 96, "train.eval_episodes": 8, "train.eval_envs": 4, "train.log_every": 48,
              "train.num_envs": 8, "train.env_workers": 0, "policy.hidden_dim": 32, "policy.num_layers": 2,
              "critic.hidden_dim": 32, "critic.num_layers": 2, "actor.num_states": 8, "critic.batch_size": 32,
              "actor.bc_batch_size": 16, "qc.best_of_n": 8, "expo.num_samples": 4, "qc.critic_pretrain_steps": 0}


@pytest.fixture(scope="module")
def bimodal_bc(tmp_path_factory):
    path = tmp_path_factory.mktemp("bc")
    cfg = build_config("cpu", task="toy-bimodal", algo="qc", overrides=LOOP_SMALL)
    pretrain(cfg, path, get_task("toy-bimodal").expert(200, 0), progress=False)
    return path


@pytest.mark.parametrize("name", BASELINES)
def test_online_loop_resumes_exactly(name, tmp_path, bimodal_bc):
    cfg = build_config("cpu", task="toy-bimodal", algo=name, overrides=LOOP_SMALL)
    full = finetune(cfg, tmp_path / "full", init_checkpoint=bimodal_bc, progress=False)
    cut = finetune(cfg, tmp_path / "cut", init_checkpoint=bimodal_bc, progress=False, stop_after_env_steps=96)
    assert cut["interrupted_at"] < full["env_steps"]
    assert finetune(None, tmp_path / "cut", resume=True, progress=False)["env_steps"] == full["env_steps"]
    start = {"policy_sha256": group_sha256(bimodal_bc, "policy")}  # what `ogpo report` checks a shared start by
    assert start["policy_sha256"] is not None
    assert read_provenance(tmp_path / "full")["start"] == read_provenance(tmp_path / "cut")["start"] == start
    _, a = load_checkpoint(tmp_path / "full")
    _, b = load_checkpoint(tmp_path / "cut")
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    assert set(algo.modules()) <= set(a)  # the extra networks are checkpoint groups of their own
    assert_groups_equal(a, b, [*algo.modules(), "algo"])


@pytest.mark.parametrize("name,switch", [("dsrl", {}), ("qc", {"qc.evaluate": "best_of_n"}),
                                         ("expo", {"expo.evaluate": "full"})])
def test_evaluation_acts_as_the_method_acts(name, switch, tmp_path, bimodal_bc):
    # Best-of-N, noise and edit policies are part of acting: checkpoints are evaluated through the algorithm.
    from ogpo.train.evaluate import load_acting_policy

    cfg = build_config("cpu", task="toy-bimodal", algo=name, overrides={**LOOP_SMALL, "train.env_steps": 96, **switch})
    finetune(cfg, tmp_path, init_checkpoint=bimodal_bc, progress=False)
    acting, _, meta = load_acting_policy(tmp_path)
    assert meta["acting_policy"] == "algorithm" and type(acting).__name__ == type(make_algorithm(
        make_policy(1, 2, cfg.policy), cfg)).__name__
    _, states = load_checkpoint(tmp_path)
    reference = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    for group, module in reference.modules().items():
        module.load_state_dict(states[group])
    obs = torch.randn(16, 1)
    expected = reference.act(obs, "ode", torch.Generator().manual_seed(3))
    torch.testing.assert_close(acting.sample(obs, "ode", torch.Generator().manual_seed(3)), expected)


@pytest.mark.parametrize("name,evaluated", [("qc", "policy"), ("expo", "policy_target")])
def test_qc_and_expo_are_scored_as_their_code_logs_and_their_acting_rule_too(name, evaluated, tmp_path, bimodal_bc):
    # QC's code logs the plain ODE of its BC flow, EXPO's the EMA base alone; eval_acting/* scores how they act.
    import json

    cfg = build_config("cpu", task="toy-bimodal", algo=name,
                       overrides={**LOOP_SMALL, "train.env_steps": 96, "train.eval_acting": True})
    finetune(cfg, tmp_path, init_checkpoint=bimodal_bc, progress=False)
    meta = json.loads(sorted((tmp_path / "checkpoints").glob("*/meta.json"))[-1].read_text())
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if "eval/success_rate" in r and r["phase"] == "online"]
    assert meta["acting_policy"] == evaluated and all("eval_acting/success_rate" in r for r in evals)


def test_qc_trains_its_critic_on_the_demonstrations_before_going_online(tmp_path, bimodal_bc):
    import json

    cfg = build_config("cpu", task="toy-bimodal", algo="qc",
                       overrides={**LOOP_SMALL, "train.env_steps": 96, "qc.critic_pretrain_steps": 40})
    with pytest.raises(Exception, match="pretrains its critic offline on the demonstrations"):
        finetune(cfg, tmp_path / "no-demos", init_checkpoint=bimodal_bc, progress=False)
    finetune(cfg, tmp_path / "run", init_checkpoint=bimodal_bc, demos=get_task("toy-bimodal").expert(50, 1),
             progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    pretraining = [r for r in rows if r["phase"] == "critic_pretrain"]
    assert pretraining[-1]["critic_pretrain/step"] == 40 and rows.index(pretraining[-1]) < next(
        i for i, r in enumerate(rows) if r["phase"] == "online")
    # -1: as many TD steps as the BC start took (QC's code trains the critic during its whole BC phase)
    assert critic_pretrain_steps(tiny_algo("qc", **{"qc.critic_pretrain_steps": -1}).cfg) == -1


def test_expo_temperature_targets_the_scaled_or_the_unit_edit():
    # With beta 0.05 the scaled edit's entropy sits 3 nats per dimension below the unit one, under the -D/2 target:
    # EXPO's code raises alpha; on the unit edit the same target is met and alpha falls.
    replay = filled_replay(24, capacity=64, random_ends=True)
    alphas = {}
    for entropy_of in ("scaled", "unit"):
        algo = tiny_algo("expo", **{"expo.entropy_of": entropy_of, "expo.edit_scale": 0.05})
        for _ in range(5):
            algo.update_actor(replay)
        alphas[entropy_of] = algo.edit_policy.alpha.item()
    assert alphas["scaled"] > 1.0 > alphas["unit"]


def test_expo_per_chunk_discount_bootstraps_with_gamma_once():
    chunked = {"policy.horizon": 4}  # toy-bimodal's H = 1 would make gamma^H and gamma the same
    algo = tiny_algo("expo", **chunked, **{"expo.chunk_discount": "per_chunk"})
    gamma = algo.cfg.critic.discount
    batch = filled_replay(24, capacity=64, random_ends=True).sample(64, 4, gamma)
    full = (batch.length == 4) & (batch.bootstrap > 0)
    assert full.any() and torch.allclose(batch.bootstrap[full], torch.tensor(gamma ** 4))
    assert torch.equal(algo.bootstrap(batch), gamma * (batch.bootstrap > 0).float())
    assert torch.equal(tiny_algo("expo", **chunked).bootstrap(batch), batch.bootstrap)


def test_dsrl_noise_beyond_one_is_not_a_dead_zone():
    # ODE steps are not clamped (policy.clip_ode false): a noise beyond 1 stays distinct along the chain instead of
    # being clamped to 1 at the first step, so DSRL's noise actions in (1, 1.5] do not collapse onto one chunk.
    algo = tiny_algo("dsrl")
    assert not algo.cfg.policy.clip_ode and algo.cfg.dsrl.noise_action_scale == 1.5
    obs = torch.zeros(64, 1)
    for clip_ode, beyond in ((False, True), (True, False)):
        policy = tiny_algo("dsrl", **{"policy.clip_ode": clip_ode}).policy
        chain = policy.sample_chain(obs, 8, "ode", torch.Generator().manual_seed(0), with_log_prob=False)
        assert bool((chain.latents[:, :, 1:-1].abs() > 1).any()) is beyond


def test_dsrl_noise_variant_stores_executed_chunks_in_noise_space():
    # act -> step -> replay -> observe, as the online loop does, on toy-pointmaze (H-step chunks of -1 rewards)
    from ogpo.envs.vector import VecEnv
    from ogpo.normalization import Normalizer
    from ogpo.train.online import add_chunk

    cfg = build_config("cpu", task="toy-pointmaze", algo="dsrl", overrides={**TINY, "train.success_bonus": 5.0})
    algo = make_algorithm(make_policy(4, 2, cfg.policy), cfg)
    identity = Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))
    envs, replay = VecEnv(get_task("toy-pointmaze"), 3, 0, workers=0), ReplayBuffer(3, 3000, 4, 2)
    obs = identity.obs(envs.start())
    chunks = algo.act(obs, "sde")
    _, noise = algo._pending
    chunk = envs.step_chunk(identity.actions_to_env(chunks))
    add_chunk(replay, chunk, identity, torch.device("cpu"), 5.0)
    algo.observe(chunk, replay)
    h = algo.horizon
    assert algo.num_chunks == 3 and torch.equal(algo.chunks["obs"][:3], obs) and torch.equal(algo.chunks["noise"][:3], noise)
    assert torch.equal(algo.chunks["next_obs"][:3], torch.as_tensor(chunk.next_obs[h - 1]))
    assert torch.equal(algo.chunks["reward"][:3], torch.full((3,), -1.0))  # the max of H rewards of -1
    torch.testing.assert_close(algo.chunks["bootstrap"][:3], torch.full((3,), cfg.critic.discount ** h))
    # a success inside the chunk: the max is the success step's reward plus the bonus, and nothing is bootstrapped
    chunk.rewards[:, 0], chunk.success[h - 1, 0], chunk.terminated[h - 1, 0] = -1.0, True, True
    chunk.rewards[h - 1, 0] = 0.0
    algo._pending = (obs, noise)
    algo.observe(chunk, replay)
    assert algo.chunks["reward"][3] == 5.0 and algo.chunks["bootstrap"][3] == 0.0
    envs.close()


def test_dsrl_noise_variant_learns_from_its_own_chunks_with_clipped_gradients():
    algo = tiny_algo("dsrl")
    assert algo.noise_space and not ALGORITHMS["dsrl"].has_chunk_critic(algo.cfg) and algo.critic_grad_clip == 1.0
    batch = algo.sample_chunks(16)
    assert batch.actions.shape == (16, algo.policy.chunk_dim) and (batch.length == algo.horizon).all()
    assert tiny_algo("dsrl").update(filled_replay(4, capacity=8))  # its own data, not the replay's


def test_dsrl_evaluation_draws_the_noise_policy_or_takes_its_mode():
    obs = torch.randn(32, 1)
    sampled, mode = tiny_algo("dsrl"), tiny_algo("dsrl", **{"dsrl.eval_noise": "mode"})
    draws = [sampled.sample(obs, "ode", torch.Generator().manual_seed(s)) for s in (1, 2)]
    assert not torch.equal(*draws)  # the authors evaluate a draw of pi_W
    greedy = [mode.sample(obs, "ode", torch.Generator().manual_seed(s)) for s in (1, 2)]
    assert torch.equal(*greedy)


def test_ogpo_tasks_shows_each_tasks_defaults_per_preset_and_method(capsys):
    from ogpo.cli import main

    assert main(["tasks", "--show-defaults"]) == 0
    out = capsys.readouterr().out
    assert "--algo qc (paper): qc.best_of_n=8, qc.clone=success" in out
    assert "--algo dsrl (cpu): train.utd=0.25, critic.tau=0.05" in out  # toy-pointmaze's DSRL
    assert "defaults (cpu): pretrain.eval_every=100" in out
