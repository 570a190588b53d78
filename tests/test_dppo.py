"""DPPO: its pure math (GAE, per-step log-probs, clip schedule), the rollout contract with the online loop
(observe / update no-op until full / exact env-step count), what is fine-tuned, and an end-to-end fine-tune on
toy-pointmaze with a diffusion policy that checkpoints mid-rollout and resumes exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import assert_groups_equal, same, snapshot

from ogpo.algos import ALGORITHMS, make_algorithm
from ogpo.algos.dppo import DPPO, clip_schedule, gae, per_step_log_prob
from ogpo.buffers import ReplayBuffer
from ogpo.config import build_config
from ogpo.envs.registry import get_task
from ogpo.envs.vector import ChunkSteps, VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import make_policy
from ogpo.train.checkpoint import load_checkpoint, save_checkpoint
from ogpo.train.evaluate import load_acting_policy
from ogpo.train.online import add_chunk, finetune
from ogpo.train.pretrain import pretrain

NUM_ENVS = 4
SMALL = {"policy.kind": "diffusion", "policy.hidden_dim": 32, "policy.num_layers": 2, "policy.time_embed_dim": 8,
         "policy.denoising_steps": 6, "dppo.ft_steps": 3, "dppo.rollout_steps": 6, "dppo.epochs": 2,
         "dppo.batch_size": 8, "dppo.value_hidden_dim": 32, "dppo.value_num_layers": 2,
         "dppo.critic_warmup_iters": 0, "dppo.actor_lr": 1e-3, "train.num_envs": NUM_ENVS, "train.env_workers": 0}
IDENTITY = Normalizer(np.zeros(4, np.float32), np.ones(4, np.float32), -np.ones(2, np.float32), np.ones(2, np.float32))


def small_algo(seed: int = 0, **overrides) -> DPPO:
    torch.manual_seed(seed)
    cfg = build_config("cpu", task="toy-pointmaze", algo="dppo", overrides={**SMALL, **overrides})
    return make_algorithm(make_policy(4, 2, cfg.policy), cfg)


class Driver:
    """The online loop's per-chunk sequence on real toy-pointmaze envs: act -> step -> replay -> observe -> update."""

    def __init__(self, algo: DPPO, seed: int = 0):
        self.algo = algo
        self.envs = VecEnv(get_task("toy-pointmaze"), NUM_ENVS, seed, workers=0)
        self.envs.start()
        self.replay = ReplayBuffer(NUM_ENVS, 4000, 4, 2)
        self.stepped = 0

    def chunk(self) -> dict:
        actions = self.algo.act(IDENTITY.obs(self.envs.obs), "sde")
        chunk = self.envs.step_chunk(IDENTITY.actions_to_env(actions))
        add_chunk(self.replay, chunk, IDENTITY, torch.device("cpu"))
        self.algo.observe(chunk)
        self.stepped += int(chunk.stepped.sum())
        self.last = chunk
        return self.algo.update(self.replay)


# --------------------------------------------------------------------------------------------------------------
# Pure math


def test_gae_against_a_hand_computed_example_with_a_termination_and_a_truncation():
    # One env, five chunks: t1 terminates (its next value must be ignored), t3 is truncated (bootstraps with
    # V(final obs) = 9), t4 is the rollout's last chunk (bootstraps with V(next obs) = 7).
    rewards = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    values = torch.tensor([0.5, 1.0, 1.5, 2.0, 2.5])
    next_values = torch.tensor([1.0, 100.0, 2.0, 9.0, 7.0])  # values[t+1] inside an episode
    terminated = torch.tensor([False, True, False, False, False])
    cut = torch.tensor([False, True, False, True, True])
    gamma, lam = 0.9, 0.8
    # delta4 = 5 + .9*7 - 2.5 = 8.8;          A4 = 8.8
    # delta3 = 4 + .9*9 - 2   = 10.1;         A3 = 10.1 (truncated: no carry from A4)
    # delta2 = 3 + .9*2 - 1.5 = 3.3;          A2 = 3.3 + .72*10.1 = 10.572
    # delta1 = 2 + 0    - 1   = 1;            A1 = 1 (terminated)
    # delta0 = 1 + .9*1 - .5  = 1.4;          A0 = 1.4 + .72*1 = 2.12
    expected = torch.tensor([2.12, 1.0, 10.572, 10.1, 8.8])
    torch.testing.assert_close(gae(rewards, values, next_values, terminated, cut, gamma, lam), expected)
    # Batched over envs along the trailing dim, and linear in (rewards, values).
    batched = gae(torch.stack([rewards, 2 * rewards], 1), torch.stack([values, 2 * values], 1),
                  torch.stack([next_values, 2 * next_values], 1), terminated[:, None].expand(5, 2),
                  cut[:, None].expand(5, 2), gamma, lam)
    torch.testing.assert_close(batched, torch.stack([expected, 2 * expected], 1))
    # lambda = 1 and no cuts: discounted return minus value, bootstrapped at the end.
    full = gae(rewards, values, torch.cat([values[1:], torch.tensor([7.0])]), torch.zeros(5, dtype=torch.bool),
               torch.tensor([False] * 4 + [True]), 0.9, 1.0)
    mc = sum(0.9**j * rewards[j] for j in range(5)) + 0.9**5 * 7.0
    torch.testing.assert_close(full[0], mc - values[0])


def test_clip_schedule_runs_from_the_noisy_end_to_the_final_step():
    clip = clip_schedule(10, 1e-3, 1e-2, 3.0)
    assert clip.shape == (10,)
    torch.testing.assert_close(clip[[0, -1]], torch.tensor([1e-3, 1e-2]))
    assert bool((clip[1:] > clip[:-1]).all())
    # DPPO's exponential interpolation at the midpoint of 3 steps: base + (final - base)(e^1.5 - 1)/(e^3 - 1).
    torch.testing.assert_close(clip_schedule(3, 1e-3, 1e-2, 3.0)[1], torch.tensor(1e-3 + 9e-3 * math.expm1(1.5) / math.expm1(3.0)))
    torch.testing.assert_close(clip_schedule(3, 0.0, 1.0, 0.0), torch.tensor([0.0, 0.5, 1.0]))
    assert clip_schedule(1, 1e-3, 1e-2, 3.0).tolist() == pytest.approx([1e-2])


@pytest.mark.parametrize("kind", ["diffusion", "flow"])
def test_per_step_log_prob_sums_to_the_unnormalised_chain_log_prob(kind):
    torch.manual_seed(0)
    cfg = build_config("cpu", task="toy-pointmaze", algo="dppo",
                       overrides={**SMALL, "policy.kind": kind, "policy.normalize_log_prob": False, "policy.sigma": 0.3})
    policy = make_policy(4, 2, cfg.policy)
    obs = torch.randn(5, 4)
    chain = policy.sample_chain(obs, 1, "sde")
    steps = per_step_log_prob(policy, obs, chain.latents[:, 0])
    assert steps.shape == (5, policy.num_steps)
    torch.testing.assert_close(steps.sum(-1), policy.chain_log_prob(obs, chain.latents)[:, 0], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(steps.sum(-1), chain.log_prob[:, 0], rtol=1e-5, atol=1e-4)
    # A suffix of the chain gives the same per-step values for those steps; per_dim sums back.
    tail = per_step_log_prob(policy, obs, chain.latents[:, 0, 2:], first_step=2, per_dim=True)
    assert tail.shape == (5, policy.num_steps - 2, policy.chunk_dim)
    torch.testing.assert_close(tail.sum(-1), steps[:, 2:])


# --------------------------------------------------------------------------------------------------------------
# Registration and configuration


def test_registered_with_its_preset_winning_over_task_defaults():
    info = ALGORITHMS["dppo"]
    assert info.cls is DPPO and info.policies == ("diffusion", "flow")
    assert "order of magnitude" in info.description and "fresh rollouts" in info.description
    assert info.switches["actor.bc_weight"] == 0.0 and not info.switches["actor.critic_on_success"]
    # toy-pointmaze's own defaults (utd 0.25, warm-up 500) come before the method switches, so DPPO's win.
    cfg = build_config("cpu", task="toy-pointmaze", algo="dppo")
    assert (cfg.train.utd, cfg.train.warmup_env_steps, cfg.actor.bc_weight, cfg.actor.critic_on_success) == (1.0, 0, 0.0, False)
    assert build_config("paper", task="cube-single", algo="dppo").dppo.rollout_steps == 400
    algo = small_algo()
    assert not info.q_critic and algo.critic is None and algo.critic_target is None  # no Q critic: V(s)
    assert algo.evaluation_policy() is algo  # evaluated as it acts, the composite chain
    assert set(algo.modules()) == {"policy", "value", "base_policy"}
    assert set(small_algo(**{"dppo.ft_steps": 10}).modules()) == {"policy", "value"}  # K = 6 < 10: all fine-tuned


# --------------------------------------------------------------------------------------------------------------
# Rollout contract


def test_update_is_a_no_op_until_the_rollout_is_full_and_env_steps_are_counted_exactly():
    algo = small_algo()
    driver = Driver(algo)
    policy_before, value_before = snapshot(algo.policy), snapshot(algo.value)
    full_at = algo.cfg.dppo.rollout_steps * NUM_ENVS
    stored = 0
    results = []
    for i in range(40):
        if i == 20:
            driver.envs.drain()  # envs finish their episodes and then sit idle: idle envs must add nothing
        metrics = driver.chunk()
        stored += int(driver.last.stepped.any(0).sum())
        if metrics:
            assert stored >= full_at and algo._stored == 0
            results.append((metrics, driver.stepped))
            stored = 0
        else:
            assert algo._stored == stored < full_at
        if not results:
            assert same(algo.policy, policy_before) and same(algo.value, value_before)
    assert len(results) >= 2
    for metrics, stepped_so_far in results:
        assert metrics["dppo/env_steps_used"] == stepped_so_far  # every executed env step, exactly
    assert results[1][0]["dppo/rollout_env_steps"] == results[1][1] - results[0][1]
    assert not same(algo.policy, policy_before) and not same(algo.value, value_before)
    assert algo.iterations == len(results) and algo.critic_updates > 0 and algo.actor_updates > 0


def synthetic_chunks(algo: DPPO, num_chunks: int, seed: int = 0, limit: int = 10):
    """Random chunks with every case the loop produces: terminations and time-limit truncations inside a chunk
    (the rest of it not stepped), envs idle for a whole chunk after an episode, and a replay filled alongside."""
    rng = np.random.default_rng(seed)
    horizon, n = algo.policy.horizon, NUM_ENVS
    replay = ReplayBuffer(n, 4000, 4, 2)
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    elapsed = np.zeros(n, int)
    idle = np.zeros(n, bool)
    stepped_total = 0
    for _ in range(num_chunks):
        algo.act(IDENTITY.obs(obs), "sde")
        c = ChunkSteps(*(np.zeros((horizon, n, *shape), dtype) for shape, dtype in
                         [((4,), np.float32), ((2,), np.float32), ((), np.float32), ((), bool), ((), bool),
                          ((4,), np.float32), ((), bool), ((), bool)]), finished=[])
        for i in range(n):
            if idle[i]:  # sat out this chunk after its episode ended; starts a new one next chunk
                idle[i] = False
                continue
            for j in range(horizon):
                c.obs[j, i], c.stepped[j, i], c.rewards[j, i] = obs[i], True, rng.normal()
                c.next_obs[j, i] = obs[i] = rng.normal(size=4)
                elapsed[i] += 1
                c.terminated[j, i] = rng.random() < 0.08
                c.truncated[j, i] = not c.terminated[j, i] and elapsed[i] >= limit
                if c.terminated[j, i] or c.truncated[j, i]:
                    elapsed[i] = 0
                    idle[i] = rng.random() < 0.5
                    obs[i] = rng.normal(size=4)  # the reset observation
                    break
        add_chunk(replay, c, IDENTITY, torch.device("cpu"))
        algo.observe(c)
        stepped_total += int(c.stepped.sum())
        yield c, replay, stepped_total


@pytest.mark.parametrize("bootstrap_truncated,reward_scale", [(True, False), (False, False), (True, True)])
def test_rollout_advantages_match_a_per_env_reference(bootstrap_truncated, reward_scale):
    algo = small_algo(**{"dppo.bootstrap_truncated": bootstrap_truncated, "dppo.reward_scale": reward_scale,
                         "dppo.gamma": 0.9, "dppo.gae_lambda": 0.8, "dppo.rollout_steps": 100})
    chunks = list(synthetic_chunks(algo, 14))
    replay = chunks[-1][1]
    assert int(torch.as_tensor(algo.env_time).sum()) == chunks[-1][2]
    out = algo.advantages(algo._rollout_tensors(), replay)
    scale = float(out["reward_scale"])
    assert (scale != 1.0) == reward_scale
    # Reference: per env, in time order, from the raw chunks (summed rewards, flags) and V of the observations.
    expected = []
    for i in range(NUM_ENVS):
        steps = []
        for c, _, _ in chunks:
            rows = np.flatnonzero(c.stepped[:, i])
            if len(rows):
                last = rows[-1]
                steps.append((c.obs[rows[0], i], c.next_obs[last, i], float(c.rewards[rows, i].sum()) * scale,
                              bool(c.terminated[last, i]), bool(c.truncated[last, i])))
        with torch.no_grad():
            v = algo._v(torch.tensor(np.array([s[0] for s in steps])))
            v_next = algo._v(torch.tensor(np.array([s[1] for s in steps])))
        adv, carry = [], 0.0
        for t in reversed(range(len(steps))):
            _, _, r, term, trunc = steps[t]
            stop = term or (trunc and not bootstrap_truncated)
            delta = r + 0.9 * (0.0 if stop else float(v_next[t])) - float(v[t])
            carry = delta + (0.0 if (term or trunc or t == len(steps) - 1) else 0.9 * 0.8 * carry)
            adv.append(carry)
        expected += adv[::-1]
    assert len(expected) == len(out["advantages"])
    torch.testing.assert_close(out["advantages"], torch.tensor(expected), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["returns"], out["advantages"] + out["values"])
    # The cases the reference must cover did occur.
    assert sum(c.terminated.sum() for c, _, _ in chunks) and sum(c.truncated.sum() for c, _, _ in chunks)
    assert any((~c.stepped.any(0)).any() for c, _, _ in chunks) and any(
        (c.stepped.any(0) & ~c.stepped.all(0)).any() for c, _, _ in chunks)


def test_observe_without_act_is_refused():
    algo = small_algo()
    driver = Driver(algo)
    driver.chunk()
    with pytest.raises(Exception, match="without a preceding act"):
        algo.observe(driver.last)


def test_ratios_are_one_before_the_first_step():
    # One epoch of one minibatch: the only loss is evaluated before any step, on old log-probs recomputed with
    # the same network, so every ratio is exactly 1.
    algo = small_algo(**{"dppo.epochs": 1, "dppo.batch_size": 10_000})
    driver = Driver(algo)
    metrics = {}
    while not metrics:
        metrics = driver.chunk()
    assert metrics["dppo/minibatches"] == 1
    assert metrics["dppo/ratio_dev"] == 0.0 and metrics["dppo/approx_kl"] == 0.0 and metrics["dppo/clip_frac"] == 0.0
    # Several epochs: the later minibatches see a changed policy.
    algo = small_algo(**{"dppo.epochs": 4})
    driver = Driver(algo)
    metrics = {}
    while not metrics:
        metrics = driver.chunk()
    assert metrics["dppo/ratio_dev"] > 0 and math.isfinite(metrics["dppo/value_loss"])


def test_only_the_last_ft_steps_are_fine_tuned():
    algo = small_algo()  # K = 6, ft_steps = 3
    K, first = algo.policy.num_steps, algo.first_ft
    assert (K, first) == (6, 3)
    obs = torch.randn(16, 4)
    # The loss sees only the fine-tuned steps: no gradient reaches the earlier latents of a full chain.
    chain = algo.policy.sample_chain(obs, 1, "sde").latents[:, 0].requires_grad_(True)
    with torch.no_grad():
        old = algo._ft_log_prob(obs, chain[:, first:])
    loss, _ = algo.policy_loss(obs, chain[:, first:], old + 0.001 * torch.randn_like(old), torch.randn(16))
    loss.backward()
    assert bool((chain.grad[:, :first] == 0).all()) and bool((chain.grad[:, first:] != 0).any())
    # Stored chains are the fine-tuned part only.
    driver = Driver(algo)
    driver.chunk()
    assert algo._rollout_tensors()["latents"].shape[1:] == (algo.ft_steps + 1, algo.policy.chunk_dim)
    # After PPO iterations the early steps (the frozen base network) still produce the same latents.
    base = snapshot(algo.base_policy)
    before = algo.sample_latents(obs, "sde", torch.Generator().manual_seed(3))
    while algo.iterations < 2:
        driver.chunk()
    after = algo.sample_latents(obs, "sde", torch.Generator().manual_seed(3))
    assert same(algo.base_policy, base)
    assert torch.equal(before[:, :first + 1], after[:, :first + 1])
    assert not torch.allclose(before[:, -1], after[:, -1])
    # With nothing frozen, acting is exactly the policy's own chain sampler.
    whole = small_algo(**{"dppo.ft_steps": 6})
    assert whole.base_policy is None and whole.first_ft == 0
    expected = whole.policy.sample_chain(obs, 1, "sde", torch.Generator().manual_seed(5), with_log_prob=False)
    assert torch.equal(whole.act(obs, "sde", torch.Generator().manual_seed(5)), expected.actions[:, 0])


def test_partial_rollout_survives_a_checkpoint(tmp_path):
    algo = small_algo()
    driver = Driver(algo)
    for _ in range(3):
        assert not driver.chunk()
    state = algo.state_dict()
    groups = {**{k: state.pop(k) for k in algo.modules()}, "algo": state}
    save_checkpoint(tmp_path, "1", groups, {})
    _, states = load_checkpoint(tmp_path)
    resumed = small_algo(seed=1)
    resumed.load_state_dict({**states["algo"], **{k: states[k] for k in resumed.modules()}})
    for key, value in algo._rollout_tensors().items():
        assert torch.equal(resumed._rollout_tensors()[key], value), key
    assert resumed._stored == algo._stored > 0 and torch.equal(resumed.env_time, algo.env_time)
    for name, module in algo.modules().items():
        assert same(resumed.modules()[name], snapshot(module)), name


# --------------------------------------------------------------------------------------------------------------
# End to end


LOOP = {**SMALL, "policy.denoising_steps": 5, "dppo.ft_steps": 3, "dppo.rollout_steps": 7, "dppo.batch_size": 12,
        "pretrain.max_steps": 150, "pretrain.eval_every": 150, "pretrain.eval_episodes": 4,
        "pretrain.clip_threshold": 0.0, "train.env_steps": 480, "train.checkpoint_every": 200,
        "train.eval_every": 240, "train.eval_episodes": 4, "train.eval_envs": 4, "train.log_every": 80}


@pytest.fixture(scope="module")
def pointmaze_diffusion_bc(tmp_path_factory):
    path = tmp_path_factory.mktemp("bc")
    cfg = build_config("cpu", task="toy-pointmaze", algo="dppo", overrides=LOOP)
    pretrain(cfg, path, get_task("toy-pointmaze").expert(20, 0), progress=False)
    return path


def test_finetune_checkpoints_mid_rollout_and_resumes_exactly(tmp_path, pointmaze_diffusion_bc):
    cfg = build_config("cpu", task="toy-pointmaze", algo="dppo", overrides=LOOP)
    full = finetune(cfg, tmp_path / "full", init_checkpoint=pointmaze_diffusion_bc, progress=False)
    cut = finetune(cfg, tmp_path / "cut", init_checkpoint=pointmaze_diffusion_bc, progress=False, stop_after_env_steps=200)
    assert cut["interrupted_at"] < full["env_steps"]
    _, at_cut = load_checkpoint(tmp_path / "cut")
    assert len(at_cut["algo"]["rollout"]["env"]) > 0  # the checkpoint fell inside a rollout
    assert at_cut["algo"]["counters"]["iterations"] >= 1
    assert finetune(None, tmp_path / "cut", resume=True, progress=False)["env_steps"] == full["env_steps"]
    meta, a = load_checkpoint(tmp_path / "full")
    _, b = load_checkpoint(tmp_path / "cut")
    assert meta["acting_policy"] == "algorithm" and a["algo"]["counters"]["iterations"] > at_cut["algo"]["counters"]["iterations"]
    assert a["algo"]["counters"]["env_steps_used"] <= full["env_steps"]
    assert_groups_equal(a, b, ["policy", "value", "base_policy", "algo"])
    assert not torch.equal(a["policy"]["epsilon.x_in.weight"], a["base_policy"]["epsilon.x_in.weight"])
    # The run is evaluated, and reloads for `ogpo eval`, as the composite it acts with.
    acting, _, _ = load_acting_policy(tmp_path / "full")
    assert isinstance(acting, DPPO)
    obs = torch.randn(8, 4)
    assert acting.sample(obs, "ode", torch.Generator().manual_seed(0)).shape == (8, 2 * cfg.policy.horizon)
    rows = [r for r in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines() if "dppo/env_steps_used" in r]
    assert rows


def test_a_fault_before_a_chunks_first_step_ends_the_episode_at_the_previous_chunk(monkeypatch):
    # A simulator fault on the first step of env 1's second chunk: no step of that chunk is stored, so the episode
    # ends (truncated) at the env's previous rollout entry, as it does in the replay buffer.
    from test_env_faults import FAULTS_VAR, FaultyPointMaze
    from dataclasses import replace
    from ogpo.envs.registry import episode_seed

    horizon = small_algo().horizon
    monkeypatch.setenv(FAULTS_VAR, f"raise@{episode_seed(0, 1, 0)}@{horizon}")
    algo = small_algo()
    driver = Driver(algo)
    driver.envs.close()
    driver.envs = VecEnv(replace(get_task("toy-pointmaze"), make_env=FaultyPointMaze), NUM_ENVS, 0, workers=0)
    driver.envs.start()
    driver.chunk()
    assert not algo._rollout["truncated"][0][1]
    driver.chunk()
    assert driver.last.faulted == [1] and not driver.last.stepped[:, 1].any()
    assert algo._rollout["truncated"][0][1] and driver.replay.done[1, horizon - 1]
