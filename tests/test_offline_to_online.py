"""Cal-QL and WSRL critic recipes under OGPO's extraction: Monte-Carlo returns, the calibrated CQL regulariser,
offline critic pretraining, what each keeps in its critic batches, WSRL's warm-up and UTD, and end-to-end runs
that resume exactly."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from helpers import assert_groups_equal, same, snapshot

from ogpo import OGPOError
from ogpo.algos import ALGORITHMS, make_algorithm
from ogpo.algos.base import Algorithm
from ogpo.algos.calql import CalibratedReplayBuffer, CalQL, calql_penalty, mc_returns
from ogpo.algos.wsrl import WSRL
from ogpo.buffers import ReplayBuffer
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.critics import critic_loss, td_target
from ogpo.data import write_demos
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import get_task
from ogpo.normalization import Normalizer
from ogpo.policies import make_policy
from ogpo.train import online
from ogpo.train.checkpoint import load_checkpoint
from ogpo.train.critic_pretrain import demo_buffer, pretrain_critic
from ogpo.train.pretrain import pretrain

TINY = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.time_embed_dim": 8, "policy.denoising_steps": 3,
        "critic.hidden_dim": 32, "critic.num_layers": 2, "critic.num_critics": 3, "critic.batch_size": 32,
        "actor.num_states": 8, "actor.group_size": 4, "actor.bc_batch_size": 16, "calql.num_actions": 2,
        "train.env_steps": 10_000, "train.num_envs": 2}


def tiny_algo(name: str, obs_dim: int = 4, act_dim: int = 2, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    cfg = build_config("cpu", task="toy-pointmaze", algo=name, overrides={**TINY, **overrides})
    return make_algorithm(make_policy(obs_dim, act_dim, cfg.policy), cfg)


def fingerprint(algo) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for m in algo.modules().values() for p in m.parameters()])


def toy_demos(num_success: int = 6, num_fail: int = 6, seed: int = 0) -> DemoSet:
    """Successful episodes (5 steps, -1 -1 -1 -1 0, terminated) start near x = +1; failing ones (20 steps of -1,
    truncated) near x = -1. Observations drift a little along each episode; actions are small noise."""
    rng = np.random.default_rng(seed)
    obs, acts, rews, ends, success = [], [], [], [], []
    for e in range(num_success + num_fail):
        ok = e < num_success
        length = 5 if ok else 20
        start = np.array([1.0 if ok else -1.0, 0.0, 0.0, 0.0]) + 0.1 * rng.standard_normal(4)
        for t in range(length):
            obs.append(start + np.array([0.0, 0.02 * t, 0.0, 0.0]))
            acts.append(0.1 * rng.standard_normal(2))
            rews.append(0.0 if ok and t == length - 1 else -1.0)
        ends.append(len(obs))
        success.append(ok)
    return DemoSet(np.array(obs), np.array(acts), np.array(rews), np.array(ends), np.array(success))


def online_rows(replay: ReplayBuffer, num_rows: int, steps: int, seed: int = 0, episode_len: int = 6) -> None:
    """Write `steps` steps into each of the first `num_rows` rows: observations in [0, 1), fixed-length episodes
    that alternate terminated-successful and truncated-failed."""
    gen = torch.Generator().manual_seed(seed)
    rows = torch.arange(num_rows)
    for t in range(steps):
        end = (t + 1) % episode_len == 0
        episode = t // episode_len
        ok = episode % 2 == 0
        replay.add(rows, torch.rand(num_rows, replay.obs_dim, generator=gen),
                   torch.rand(num_rows, replay.act_dim, generator=gen) * 2 - 1,
                   torch.full((num_rows,), 0.0 if end and ok else -1.0), torch.full((num_rows,), end and ok),
                   torch.full((num_rows,), end and not ok), torch.rand(num_rows, replay.obs_dim, generator=gen),
                   torch.full((num_rows,), ok and end))


# --------------------------------------------------------------------------------------------------------------
# Monte-Carlo returns


def test_mc_returns_closed_form_termination_versus_truncation():
    g = 0.9
    rewards = np.array([-1, -1, 0, -1, -1, 1, 2], dtype=np.float32)
    out = mc_returns(rewards, np.array([3, 5, 7]), np.array([True, False, False]), g)
    # Terminated: the plain discounted sum, nothing after the end.
    np.testing.assert_allclose(out[:3], [-1 + g * -1 + g * g * 0, -1 + g * 0, 0], rtol=1e-6)
    # Truncated failing sparse episode: -1 forever, so -1/(1-g) at every step (Cal-QL's r_neg / (1 - gamma)).
    np.testing.assert_allclose(out[3:5], [-1 / (1 - g)] * 2, rtol=1e-6)
    # Truncated with other rewards: the last reward is taken to repeat, tail r_{T-1}/(1-g) after the last step.
    tail = 2 / (1 - g)
    np.testing.assert_allclose(out[5:], [1 + g * 2 + g * g * tail, 2 + g * tail], rtol=1e-6)
    # gamma 0: the reward itself, whatever the end.
    np.testing.assert_array_equal(mc_returns(rewards, np.array([3, 5, 7]), np.array([True, False, False]), 0.0),
                                  rewards)
    with pytest.raises(OGPOError):
        mc_returns(rewards, np.array([3, 6]), np.array([True, False]), g)


def test_buffer_bounds_finished_episodes_only_and_matches_the_pure_function():
    replay = CalibratedReplayBuffer(2, 64, 3, 2, gamma=0.8)
    online_rows(replay, 2, 15, episode_len=6)  # episodes 0-5 (success), 6-11 (truncated), 12-14 still running
    expected = mc_returns(replay.rewards[0, :12].numpy(), np.array([6, 12]), np.array([True, False]), 0.8)
    torch.testing.assert_close(replay.mc_return[0, :12], torch.as_tensor(expected))
    assert replay.mc_known[:, :12].all() and not replay.mc_known[:, 12:].any()
    torch.manual_seed(0)
    batch, bound = replay.sample_calibrated(400, 3, 0.8)
    start_row, start_time = replay.last_starts
    running = start_time >= 12
    assert running.any() and torch.isneginf(bound[running]).all() and torch.isfinite(bound[~running]).all()
    torch.testing.assert_close(bound[~running], replay.mc_return[start_row, start_time][~running])
    torch.testing.assert_close(batch.obs, replay.obs[start_row, start_time])
    # Overwriting a slot forgets its return until the new episode ends; the state survives a round trip.
    small = CalibratedReplayBuffer(1, 8, 3, 2, gamma=0.8)
    online_rows(small, 1, 10, episode_len=6)  # steps 6..9 of episode 2 overwrote slots 6, 7, 0, 1
    assert small.mc_known[0].tolist() == [False, False, True, True, True, True, False, False]
    restored = CalibratedReplayBuffer(1, 8, 3, 2, gamma=0.8)
    restored.load_state_dict(small.state_dict())
    assert torch.equal(restored.mc_return, small.mc_return) and torch.equal(restored.mc_known, small.mc_known)


# --------------------------------------------------------------------------------------------------------------
# The Cal-QL regulariser


def test_calql_penalty_equals_the_formula_and_calibration_binds_where_q_is_below_the_return():
    torch.manual_seed(0)
    heads, batch, n, k = 3, 4, 5, 6
    q_data, q_random, q_policy = torch.randn(heads, batch), torch.randn(heads, batch, n), torch.randn(heads, batch, k)
    bound = torch.tensor([-10.0, 0.5, 2.0, -torch.inf])
    alpha, temp = 2.5, 0.7

    def by_hand(calibrated: bool) -> float:
        total = 0.0
        for m in range(heads):
            per_state = []
            for b in range(batch):
                values = [*q_random[m, b].tolist(), q_data[m, b].item()]
                values += [max(v, bound[b].item()) if calibrated else v for v in q_policy[m, b].tolist()]
                per_state.append(temp * np.log(np.sum(np.exp(np.array(values) / temp))) - q_data[m, b].item())
            total += np.mean(per_state)
        return alpha * total

    calibrated = calql_penalty(q_data, q_random, q_policy, bound, alpha, temp)
    plain = calql_penalty(q_data, q_random, q_policy, None, alpha, temp)
    assert calibrated.item() == pytest.approx(by_hand(True), rel=1e-5)
    assert plain.item() == pytest.approx(by_hand(False), rel=1e-5)
    # Policy values below V_mc are raised to it (states 1 and 2 here), so the bound raises the penalty ...
    assert (q_policy[:, 1:3] < bound[1:3, None]).any() and calibrated > plain
    # ... and with V_mc below every policy value (or unknown: -inf) it changes nothing.
    low = torch.full((batch,), -100.0)
    assert calql_penalty(q_data, q_random, q_policy, low, alpha, temp).item() == pytest.approx(plain.item())
    # The gradient no longer pushes down policy values that sit under their bound: they are replaced by a constant.
    q_policy.requires_grad_(True)
    calql_penalty(q_data, q_random, q_policy, bound, alpha, temp).backward()
    under = q_policy.detach() < bound[None, :, None]
    assert (q_policy.grad[under] == 0).all() and (q_policy.grad[~under] > 0).all()


def test_regularized_step_adds_the_penalty_to_td_and_uses_the_bound():
    algo = tiny_algo("calql")
    replay = algo.make_replay(3, 96, 4, 2)
    online_rows(replay, 3, 30)
    torch.manual_seed(1)
    batch, bound = replay.sample_calibrated(32, algo.policy.horizon, algo.cfg.critic.discount)
    state = {k: v.clone() for k, v in algo.critic.state_dict().items()}
    target_state = {k: v.clone() for k, v in algo.critic_target.state_dict().items()}
    torch.manual_seed(2)
    metrics = algo.regularized_critic_step(batch, bound)
    # Recompute the loss the step took from the pre-step critics and the same random draws.
    algo.critic.load_state_dict(state)
    algo.critic_target.load_state_dict(target_state)
    torch.manual_seed(2)
    with torch.no_grad():
        next_q, how = algo.target_next_q(batch.next_obs)
        target = td_target(batch.reward_sum, batch.bootstrap, next_q, how)
        q = algo.critic(batch.obs, batch.actions)
        q_random, q_policy = algo.regularizer_q(batch.obs, batch.next_obs)
    assert metrics["critic/loss"].item() == pytest.approx(critic_loss(q, target).item(), rel=1e-5)
    expected = calql_penalty(q, q_random, q_policy, bound, 5.0, 1.0)
    assert metrics["critic/cql_penalty"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert q_random.shape == (3, 32, 2) and q_policy.shape == (3, 32, 4)  # n uniform; n at s and n at s'


@pytest.mark.parametrize("key,value", [("calql.alpha", 0.5), ("calql.num_actions", 1), ("calql.temperature", 3.0),
                                       ("calql.calibrated", False), ("calql.mixing_ratio", 0.25)])
def test_every_calql_option_changes_behaviour(key, value):
    runs = []
    for overrides in ({}, {key: value}):
        algo = tiny_algo("calql", **overrides)
        replay = algo.make_replay(3, 96, 4, 2)
        online_rows(replay, 2, 30, seed=0)
        online_rows(replay, 3, 12, seed=1)  # the last row plays the demonstrations
        torch.manual_seed(5)
        for _ in range(3):
            algo.update(replay)
        runs.append(fingerprint(algo))
    assert not torch.equal(runs[0], runs[1])


# --------------------------------------------------------------------------------------------------------------
# Offline pretraining


def test_offline_pretraining_lowers_td_error_and_orders_q_by_outcome(tmp_path):
    from ogpo.train.rundir import RunDir

    demos = toy_demos()
    cfg_overrides = {"critic.discount": 0.9, "critic.lr": 1e-3, "critic.batch_size": 64, "calql.alpha": 1.0}
    algo = tiny_algo("calql", **cfg_overrides)
    normalizer = Normalizer.from_demos(demos, -1.0, 1.0)
    buffer = demo_buffer(demos, normalizer, 0.9)
    gen_state = torch.get_rng_state()
    torch.manual_seed(3)
    probe, _ = buffer.sample_calibrated(512, algo.policy.horizon, 0.9)
    torch.set_rng_state(gen_state)

    def td_error() -> float:
        with torch.no_grad():
            torch.manual_seed(4)
            next_q, how = algo.target_next_q(probe.next_obs)
            target = td_target(probe.reward_sum, probe.bootstrap, next_q, how)
            return critic_loss(algo.critic(probe.obs, probe.actions), target).item()

    before = td_error()
    policy = snapshot(algo.policy)
    run = RunDir(tmp_path, algo.cfg)
    summary = pretrain_critic(algo, demos, normalizer, run, steps=400, progress=False)
    assert td_error() < 0.25 * before
    assert same(algo.policy, policy) and algo.critic_updates == 0  # only the critic learns; counters untouched
    with torch.no_grad():
        q = algo.critic(probe.obs, probe.actions).mean(0)
    successful = probe.obs[:, 0] > 0
    # Under -1 per step until success, states of successful demonstrations are worth more (closer to 0) than those
    # of failing ones (the failing MC return is -1/(1-0.9) = -10).
    assert q[successful].mean() > q[~successful].mean() + 3
    assert q[successful].mean() > -5 and q[~successful].mean() < -5
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 20 and all(r["phase"] == "critic_pretrain" and r["env_steps"] == 0 for r in rows)
    assert [r["critic_pretrain/step"] for r in rows] == list(range(20, 401, 20)) and summary["steps"] == 400
    assert {"critic/loss", "critic/cql_penalty", "critic/bound_rate"} <= rows[-1].keys()
    with pytest.raises(OGPOError, match="demonstrations"):
        pretrain_critic(algo, None, normalizer, steps=1, progress=False)


# --------------------------------------------------------------------------------------------------------------
# What each method keeps


def test_registered_with_presets_and_the_papers_verdict():
    for name, cls in (("calql", CalQL), ("wsrl", WSRL)):
        info = ALGORITHMS[name]
        assert info.cls is cls and "falls short at the offline-to-online transition" in info.description
        assert info.critic_pretrain_steps == "calql.critic_pretrain_steps"  # both pretrain by Cal-QL offline
        cfg = build_config("cpu", task="cube-single", algo=name)
        # The OGPO+ actor recipe with vanilla advantages: OGPO+CA differs only in the advantage (and the critic).
        ca = build_config("cpu", task="cube-single", algo="ogpo+ca")
        assert (cfg.actor.bc_weight, cfg.actor.critic_on_success) == (ca.actor.bc_weight, ca.actor.critic_on_success)
        assert cfg.actor.advantage == "vanilla" and ca.actor.advantage == "conservative"
    assert build_config("cpu", task="cube-single", algo="calql").train.demos_in_buffer
    wsrl = build_config("cpu", task="cube-single", algo="wsrl")
    assert not wsrl.train.demos_in_buffer and wsrl.train.warmup_env_steps == 5000 and wsrl.wsrl.utd == 4
    assert ALGORITHMS["calql"].switches["calql.num_actions"] == 2  # CPU-sized; Cal-QL's 10 is the dataclass default
    with pytest.raises(OGPOError, match="demos_in_buffer"):
        tiny_algo("calql", **{"train.demos_in_buffer": False})
    with pytest.raises(OGPOError, match="does not retain"):
        tiny_algo("wsrl", **{"train.demos_in_buffer": True})
    with pytest.raises(OGPOError, match="warm-up"):
        tiny_algo("wsrl", **{"train.env_steps": 5000})


def test_calql_mixes_demonstrations_into_critic_batches_and_wsrl_does_not():
    algo = tiny_algo("calql")
    replay = algo.make_replay(3, 96, 4, 2)
    online_rows(replay, 2, 30)
    demo_obs = torch.full((12, 4), 7.0)  # recognisable demonstration states in the last row
    replay.add_episodes(2, demo_obs, torch.zeros(12, 2), -torch.ones(12), torch.tensor([6, 12]),
                        torch.tensor([True, True]), torch.tensor([True, True]))
    for critic_on_success in (False, True):
        algo.cfg.actor.critic_on_success = critic_on_success
        batch, bound = algo.sample_mixed_batch(replay)
        from_demos = (batch.obs == 7.0).all(-1)
        assert len(batch.obs) == 32 and int(from_demos.sum()) == 16  # Cal-QL's 50/50
        assert torch.isfinite(bound[from_demos]).all()
        if critic_on_success:  # half of the online half from successful online episodes, not from the demos
            row, time = replay.last_starts
            assert replay.success[row, time % replay.row_capacity].all() and (row < 2).all()
    # WSRL: a plain buffer and the shared core's TD update, which never sees a demonstration.
    wsrl = tiny_algo("wsrl")
    plain = wsrl.make_replay(2, 64, 4, 2)
    assert type(plain) is ReplayBuffer and WSRL.update_critic is Algorithm.update_critic
    online_rows(plain, 2, 30)
    metrics = wsrl.update(plain)
    assert "critic/cql_penalty" not in metrics and wsrl.critic_updates == 4 and wsrl.actor_updates == 1
    wsrl.cfg.train.actor_update_every = 2
    wsrl.update(plain)
    wsrl.update(plain)
    assert wsrl.critic_updates == 12 and wsrl.actor_updates == 2  # calls 0 and 2 update the actor


# --------------------------------------------------------------------------------------------------------------
# End to end


LOOP = {"pretrain.max_steps": 100, "pretrain.eval_every": 100, "pretrain.eval_episodes": 2,
        "pretrain.clip_threshold": 0.0, "train.env_steps": 600, "train.checkpoint_every": 200, "train.eval_every": 300,
        "train.eval_episodes": 2, "train.eval_envs": 2, "train.log_every": 100, "train.num_envs": 2,
        "train.env_workers": 0, "train.buffer_capacity": 4000, "policy.hidden_dim": 32, "policy.num_layers": 2,
        "critic.hidden_dim": 32, "critic.num_layers": 2, "critic.num_critics": 3, "actor.num_states": 8,
        "actor.group_size": 4, "critic.batch_size": 32, "actor.bc_batch_size": 16, "calql.critic_pretrain_steps": 20,
        "calql.num_actions": 2}
WARMUP = {"calql": 100, "wsrl": 450}  # wsrl: the interrupted run's checkpoint (<= 400) is inside the warm-up


@pytest.fixture(scope="module")
def pointmaze_bc(tmp_path_factory):
    path = tmp_path_factory.mktemp("bc")
    demos = get_task("toy-pointmaze").expert(8, 0)
    cfg = build_config("cpu", task="toy-pointmaze", algo="calql", overrides=LOOP)
    pretrain(cfg, path, demos, progress=False)
    return path, demos


def _rows(path):
    return [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]


def _comparable(rows):
    return [{k: v for k, v in r.items() if k != "time_s" and not k.startswith("time/")} for r in rows]


@pytest.mark.parametrize("name", ["calql", "wsrl"])
def test_finetune_pretrains_the_critic_and_resumes_exactly(name, tmp_path, pointmaze_bc, monkeypatch):
    bc, demos = pointmaze_bc
    cfg = build_config("cpu", task="toy-pointmaze", algo=name,
                       overrides={**LOOP, "train.warmup_env_steps": WARMUP[name]})
    pretrained = []

    def recording(algo, *args, **kwargs):
        out = pretrain_critic(algo, *args, **kwargs)
        pretrained.append({k: v.clone() for k, v in algo.critic.state_dict().items()})
        return out

    monkeypatch.setattr(online, "pretrain_critic", recording)
    full = online.finetune(cfg, tmp_path / "full", init_checkpoint=bc, demos=demos, progress=False)
    cut = online.finetune(cfg, tmp_path / "cut", init_checkpoint=bc, demos=demos, progress=False,
                          stop_after_env_steps=200)
    assert 200 <= cut["interrupted_at"] <= 400 and len(pretrained) == 2  # the first episode boundary of both envs
    _, mid = load_checkpoint(tmp_path / "cut")
    if name == "wsrl":
        # The interrupted run's checkpoint is inside the warm-up: no update yet, the BC policy acted unchanged, and
        # the critic is exactly the pretrained one (the warm-up does not discard it).
        assert mid["algo"]["counters"] == {"critic_updates": 0, "actor_updates": 0}
        _, init = load_checkpoint(bc, groups=("policy",))
        for key, value in init["policy"].items():
            assert torch.equal(mid["policy_target"][key], value)
        for key, value in pretrained[1].items():
            assert torch.equal(mid["critic"][key], value)
    else:
        assert mid["algo"]["counters"]["critic_updates"] > 0
    resumed = online.finetune(None, tmp_path / "cut", resume=True, progress=False)
    assert len(pretrained) == 2  # the resumed run takes its critic from the checkpoint
    assert resumed["env_steps"] == full["env_steps"] == 600
    rows = _rows(tmp_path / "full")
    pre = [r for r in rows if r["phase"] == "critic_pretrain"]
    assert len(pre) == 20 and rows[:20] == pre  # before the evaluation at env step 0
    assert _comparable(_rows(tmp_path / "cut")) == _comparable(rows)
    _, a = load_checkpoint(tmp_path / "full")
    _, b = load_checkpoint(tmp_path / "cut")
    assert_groups_equal(a, b, ("policy", "policy_target", "critic", "critic_target", "algo", "buffer"))
    # No updates before the warm-up ends; every update after it.
    updates = {r["env_steps"]: r["train/updates"] for r in rows if "train/updates" in r}
    assert all(u == 0 for s, u in updates.items() if s < WARMUP[name]) and updates[600] > 0
    assert a["buffer"]["count"].numel() == (3 if name == "calql" else 2)  # calql's last row: the demonstrations
    if name == "wsrl":
        assert a["algo"]["counters"]["critic_updates"] == 4 * a["algo"]["counters"]["actor_updates"] > 0


def test_cli_loads_the_bc_runs_demonstrations_for_critic_pretraining(tmp_path, pointmaze_bc):
    bc, demos = pointmaze_bc
    task = get_task("toy-pointmaze")
    with pytest.raises(OGPOError, match="pretrains its critic offline"):
        cfg = build_config("cpu", task="toy-pointmaze", algo="wsrl", overrides={**LOOP, "train.warmup_env_steps": 100})
        online.finetune(cfg, tmp_path / "none", init_checkpoint=bc, demos=None, progress=False)
    # A BC run directory with its demonstration file next to the checkpoint, as `ogpo pretrain` leaves it.
    shutil.copytree(bc, tmp_path / "bc")
    write_demos(tmp_path / "bc" / task.demo_file, demos)
    flags = [f"--{k}={v}" for k, v in {**LOOP, "train.env_steps": 200, "train.warmup_env_steps": 100}.items()
             if not k.startswith(("pretrain.", "policy."))]
    assert main(["finetune", "--algo", "wsrl", "--policy", str(tmp_path / "bc"), "--run-dir", str(tmp_path / "ft"),
                 *flags]) == 0
    rows = _rows(tmp_path / "ft")
    assert sum(r["phase"] == "critic_pretrain" for r in rows) == 20
    assert json.loads((tmp_path / "ft" / "config.json").read_text())["train"]["demos_in_buffer"] is False
