"""The switches that make ogpo run the authors' recipe (README "where ogpo differs from the authors' code"):
each one changes what it should, checked on small hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ogpo.buffers import ReplayBuffer
from ogpo.config import build_config
from ogpo.critics import random_head_min
from ogpo.data.demoset import DemoSet
from ogpo.normalization import Normalizer
from ogpo.buffers import with_success_bonus
from ogpo.train.online import demo_rewards
from test_ogpo_math import tiny_algo


def two_episode_replay() -> ReplayBuffer:
    """One row: episode 0 (t < 10) fails by truncation, episode 1 (t = 10..19) succeeds; obs encodes t."""
    replay = ReplayBuffer(num_rows=1, capacity=64, obs_dim=1, act_dim=2)
    for t in range(20):
        end = t in (9, 19)
        replay.add(torch.tensor([0]), torch.tensor([[float(t)]]), torch.zeros(1, 2), -torch.ones(1),
                   torch.tensor([end and t == 19]), torch.tensor([end and t == 9]), torch.tensor([[t + 1.0]]),
                   torch.tensor([t == 19]))
    return replay


def test_random_head_min_draws_heads_per_candidate():
    q = torch.arange(4.0)[:, None, None].expand(4, 3, 1000).clone()  # head m has value m everywhere
    low = random_head_min(q, 2, torch.Generator().manual_seed(0))
    # min of two heads drawn with replacement from 4: P(min = m) = ((4-m)^2 - (3-m)^2) / 16
    freq = torch.stack([(low == m).float().mean() for m in range(4)])
    torch.testing.assert_close(freq, torch.tensor([7, 5, 3, 1]) / 16, atol=0.02, rtol=0)
    assert torch.equal(random_head_min(q, 0), torch.zeros(3, 1000))  # 0: min over all heads


class LinearCritic(nn.Module):
    """Q_m(s, a) = m * a[0]: every head prefers the largest first action coordinate."""

    def __init__(self, heads: int):
        super().__init__()
        self.heads = heads

    def forward(self, obs, actions):
        return torch.arange(1.0, self.heads + 1)[:, None] * actions[:, 0]


def test_best_of_n_acting_picks_the_highest_scored_sample():
    algo = tiny_algo(**{"actor.act_best_of_n": 16, "actor.act_heads": 2})
    algo.critic_target = LinearCritic(3)
    obs = torch.zeros(64, 1)
    single = tiny_algo(**{"actor.act_best_of_n": 1})
    single.policy_target.load_state_dict(algo.policy_target.state_dict())
    best = algo.act(obs, "sde", torch.Generator().manual_seed(0))
    plain = single.act(obs, "sde", torch.Generator().manual_seed(0))
    assert best.shape == plain.shape == (64, 2)
    # The best of 16 draws of the first coordinate is far above one draw's mean.
    assert best[:, 0].mean() > plain[:, 0].mean() + 2 * plain[:, 0].std() / 8 ** 0.5
    # The chosen chunk is one of the candidates: redraw them with the same generator and check membership.
    candidates = algo.policy_target.sample_chain(obs, 16, "sde", torch.Generator().manual_seed(0),
                                                 with_log_prob=False).actions
    assert torch.isclose(candidates, best[:, None]).all(-1).any(-1).all()


def test_success_buffer_waits_for_min_steps_then_feeds_cloning_and_critic():
    replay = two_episode_replay()  # 10 successful steps
    gated = tiny_algo(**{"actor.critic_on_success": True, "actor.success_min_steps": 11,
                         "critic.success_batch": "extra", "actor.bc_weight": 1.0})
    open_ = tiny_algo(**{"actor.critic_on_success": True, "actor.success_min_steps": 10,
                         "critic.success_batch": "extra", "actor.bc_weight": 1.0})
    assert not gated.success_ready(replay) and open_.success_ready(replay)
    seen: dict[str, list] = {"gated": [], "open": []}
    for name, algo in (("gated", gated), ("open", open_)):
        step = algo.td_step
        algo.td_step = lambda batch, step=step, name=name: seen[name].append(batch.obs[:, 0].clone()) or step(batch)
        algo.update_critic(replay)
    assert len(seen["gated"]) == 1 and len(seen["open"]) == 2  # extra: a second full TD step on success data
    assert (seen["open"][1] >= 10).all() and len(seen["open"][1]) == open_.cfg.critic.batch_size
    assert gated.critic_updates == open_.critic_updates == 1  # one critic update, as UTD counts it


def test_the_authors_gate_is_one_success_batch_per_update_round_and_never_less_than_one_batch():
    # Their rule, success_batch * UTD + H, with UTD a whole number of batches per round; a fractional UTD (the cpu
    # preset's 0.25) still draws a whole batch per update, so the gate stays at one batch plus a chunk.
    def gate(utd):
        return tiny_algo(**{"actor.bc_batch_size": 128, "train.utd": utd}).success_min_steps
    horizon = tiny_algo().policy.horizon
    assert gate(1.0) == 128 + horizon and gate(4.0) == 4 * 128 + horizon
    assert gate(0.25) == gate(0.05) == 128 + horizon  # was ceil(128 * 0.25) + H = 36: one 39-step success opened it


def test_half_success_batches_follow_the_gate():
    replay = two_episode_replay()
    algo = tiny_algo(**{"actor.critic_on_success": True, "critic.success_batch": "half", "critic.batch_size": 64,
                        "actor.success_min_steps": 100})
    torch.manual_seed(0)
    assert (algo.sample_critic_batch(replay).obs[:, 0] < 10).any()  # not ready: plain replay
    algo.cfg.actor.success_min_steps = 5
    assert (algo.sample_critic_batch(replay).obs[32:, 0] >= 10).all()


def test_success_bonus_lands_on_success_steps_online_and_in_demos():
    rewards = np.full((2, 3), -1.0)
    success = np.array([[False, False, True], [False, False, False]])
    terminated = success.copy()
    np.testing.assert_array_equal(with_success_bonus(rewards, success, terminated, 5.0),
                                  [[-1, -1, 4], [-1, -1, -1]])
    assert with_success_bonus(rewards.astype(np.float32), success, terminated, 5.0).dtype == np.float32  # as stored
    demos = DemoSet(np.zeros((5, 1)), np.zeros((5, 1)), np.array([-1, -1, 0, -1, -1.0]), np.array([3, 5]),
                    np.array([True, False]), source="test")
    np.testing.assert_array_equal(demo_rewards(demos, 5.0), [-1, -1, 5, -1, -1])


def test_robomimic_defaults_carry_the_authors_bonus_and_limits():
    from ogpo.envs.registry import get_task

    for preset in ("cpu", "paper"):
        assert build_config(preset, task="lift").train.success_bonus == 5.0
    assert build_config("cpu", task="cube-single").train.success_bonus == 0.0
    assert get_task("tool_hang").max_episode_steps == 1000
    assert get_task("square").datasets[0] == "square/mh/low_dim_v15.hdf5"


# (task, preset, algo) -> settings of the authors' scripts/ogpo/<task>.sh that the resolved config must carry.
SCRIPT_SETTINGS = {
    ("pusht-keypoints", "paper", "ogpo+"): {"critic.discount": 0.95, "actor.bc_weight": 0.1,
                                            "actor.critic_on_success": False, "policy.denoising_steps": 10},
    ("pusht-keypoints", "cpu", "ogpo+"): {"critic.discount": 0.95, "actor.bc_weight": 0.1,
                                          "actor.critic_on_success": False},
    ("pusht-keypoints", "cpu", "qc"): {"critic.discount": 0.95, "actor.bc_weight": 0.0},  # the task's, not OGPO's
    ("door", "paper", "ogpo+"): {"policy.denoising_steps": 3, "critic.discount": 0.95, "actor.tau": 0.05,
                                 "pretrain.max_steps": 50_000, "train.env_steps": 500_000, "train.utd": 1.0,
                                 "actor.advantage": "vanilla", "actor.critic_on_success": False},
    ("relocate", "cpu", "ogpo+"): {"policy.denoising_steps": 3, "critic.discount": 0.95, "actor.tau": 0.05},
    ("tool_hang", "paper", "ogpo+"): {"policy.horizon": 8, "critic.discount": 0.999, "policy.num_layers": 5,
                                      "critic.num_layers": 5, "train.warmup_env_steps": 40_000,
                                      "actor.advantage": "conservative", "actor.critic_on_success": False},
    ("tool_hang", "cpu", "ogpo+"): {"policy.horizon": 8, "critic.discount": 0.999, "critic.num_layers": 3},
    ("transport", "paper", "ogpo+"): {"policy.horizon": 8, "pretrain.max_steps": 1_000_000,
                                      "train.env_steps": 3_000_000, "actor.advantage": "conservative",
                                      "actor.critic_on_success": True},
    ("square", "paper", "ogpo+"): {"actor.advantage": "conservative", "actor.critic_on_success": True,
                                   "critic.lr": 4.5e-5},
    ("square", "cpu", "ogpo+"): {"actor.advantage": "conservative", "critic.lr": 3e-4, "pretrain.num_demos": 300,
                                 "pretrain.lr": 3e-4, "pretrain.max_steps": 80_000, "pretrain.eval_every": 2500},
    # ogpo's own, not the script's: square's cpu clip-BC, the same start for every method
    ("square", "cpu", "qc"): {"pretrain.num_demos": 300, "pretrain.lr": 3e-4},
    ("lift", "paper", "ogpo+"): {"actor.advantage": "vanilla", "policy.horizon": 4, "critic.discount": 0.99},
    ("kitchen-mixed", "paper", "ogpo+"): {"pretrain.clip_threshold": 0.0, "actor.advantage": "conservative",
                                          "actor.critic_on_success": False, "actor.bc_weight": 1.0},
    ("kitchen-complete", "cpu", "ogpo+"): {"pretrain.clip_threshold": 0.0, "actor.advantage": "conservative"},
    ("kitchen-partial", "cpu", "dsrl"): {"pretrain.clip_threshold": 0.0, "actor.advantage": "vanilla"},
}


@pytest.mark.parametrize("where", list(SCRIPT_SETTINGS), ids=lambda w: "-".join(w))
def test_task_defaults_carry_each_launch_script(where):
    task, preset, algo = where
    cfg = build_config(preset, task=task, algo=algo)
    resolved = {key: getattr(getattr(cfg, key.split(".")[0]), key.split(".")[1]) for key in SCRIPT_SETTINGS[where]}
    assert resolved == SCRIPT_SETTINGS[where]


def test_ogpo_tasks_shows_the_per_task_recipes(capsys):
    from ogpo.cli import main

    assert main(["tasks", "--show-defaults"]) == 0
    out = capsys.readouterr().out
    assert "--algo ogpo+ (paper): actor.bc_weight=0.1, actor.critic_on_success=False" in out  # pusht-keypoints
    assert "defaults (paper): policy.denoising_steps=3, critic.discount=0.95, actor.tau=0.05" in out  # Adroit


@pytest.mark.parametrize("mode", ["none", "std", "minmax"])
def test_observation_normalisations(mode):
    rng = np.random.default_rng(0)
    obs = np.stack([rng.uniform(2, 4, 500), np.full(500, 7.0), rng.normal(0.5, 1.5e-4, 500)], 1).astype(np.float32)
    demos = DemoSet(obs, np.zeros((500, 1), np.float32), np.zeros(500), np.array([500]), np.array([True]), source="t")
    norm = Normalizer.from_demos(demos, -1.0, 1.0, mode)
    out = norm.obs(obs).numpy()
    if mode == "none":
        np.testing.assert_array_equal(out, obs)
    elif mode == "std":
        np.testing.assert_allclose(out[:, 0].std(), 1.0, rtol=1e-3)
    else:
        np.testing.assert_allclose([out[:, 0].min(), out[:, 0].max()], [-1, 1], atol=1e-5)
    assert np.abs(out[:, 1]).max() < 1e-5 or mode == "none"  # a constant dim maps to 0 (no division by 0)
    restored = Normalizer.from_dict(norm.to_dict())
    np.testing.assert_array_equal(restored.obs(obs).numpy(), out)


def test_default_normalisation_bounds_states_far_outside_the_demos():
    """cube-single's dim 4 has std 1.5e-4 in the demos: an object pushed 0.1 off it would be a 700-sigma input
    under plain standardisation (100 with its 1e-3 floor); the cpu preset's normaliser keeps every input within +-obs_clip."""
    cfg = build_config("cpu", task="cube-single")
    rng = np.random.default_rng(0)
    obs = np.stack([rng.normal(0, 1, 500), rng.normal(0.5, 1.5e-4, 500)], 1).astype(np.float32)
    demos = DemoSet(obs, np.zeros((500, 1), np.float32), np.zeros(500), np.array([500]), np.array([True]), source="t")
    norm = Normalizer.from_demos(demos, -1.0, 1.0, cfg.policy.obs_norm, cfg.policy.obs_clip)
    far = norm.obs(np.array([[50.0, 0.6]], np.float32))
    assert cfg.policy.obs_clip > 0 and far.abs().max() <= cfg.policy.obs_clip
    legacy = Normalizer.from_demos(demos, -1.0, 1.0, "std")
    assert legacy.obs(np.array([[0.0, 0.6]], np.float32)).abs().max() > 50  # what the clip prevents


def test_old_checkpoint_normalisers_load_as_unclipped_standardisation():
    old = {"obs_mean": [1.0], "obs_std": [2.0], "act_low": [-1.0], "act_high": [1.0]}
    norm = Normalizer.from_dict(old)
    assert norm.obs_clip == 0.0 and norm.obs_norm == "std"
    assert norm.obs(np.array([[101.0]], np.float32)).item() == 50.0


def test_evaluation_policy_follows_eval_policy():
    online = tiny_algo(**{"train.eval_policy": "online"})
    ema = tiny_algo(**{"train.eval_policy": "ema"})
    assert online.evaluation_policy() is online.policy and ema.evaluation_policy() is ema.policy_target


def test_bf16_hidden_layers_match_fp32_within_tolerance():
    """`train.precision bf16` runs hidden layers in bfloat16; outputs, log-probs and gradients stay close to fp32,
    and the PPO ratio of the same network in both precisions stays well inside the clip (0.01)."""
    fp32 = tiny_algo(**{"policy.hidden_dim": 128, "critic.hidden_dim": 128})
    bf16 = tiny_algo(**{"policy.hidden_dim": 128, "critic.hidden_dim": 128, "train.precision": "bf16"})
    for name, module in fp32.modules().items():
        bf16.modules()[name].load_state_dict(module.state_dict())
    torch.manual_seed(0)
    obs = torch.randn(32, 1)
    chain = fp32.policy.sample_chain(obs, 8, "sde", torch.Generator().manual_seed(0))
    log_prob = {name: algo.policy.chain_log_prob(obs, chain.latents) for name, algo in (("fp32", fp32), ("bf16", bf16))}
    ratio = (log_prob["bf16"] - chain.log_prob).exp()
    assert (ratio - 1).abs().max() < 2e-3
    q32, q16 = fp32.critic(obs, chain.actions[:, 0]), bf16.critic(obs, chain.actions[:, 0])
    assert q16.dtype == torch.float32
    torch.testing.assert_close(q16, q32, atol=2e-2, rtol=2e-2)
    grads = {}
    for name, lp in log_prob.items():
        algo = fp32 if name == "fp32" else bf16
        algo.policy.zero_grad()
        lp.mean().backward()
        grads[name] = torch.cat([p.grad.flatten() for p in algo.policy.parameters()])
    assert torch.nn.functional.cosine_similarity(grads["fp32"], grads["bf16"], dim=0) > 0.99


def test_discounted_returns_to_go_closed_form():
    from ogpo.train.value_probe import discounted_returns_to_go

    np.testing.assert_allclose(discounted_returns_to_go(np.array([-1.0, -1.0, 4.0]), 0.5), [-1 - 0.5 + 1, -1 + 2, 4])


def test_chunk_returns_to_go_closed_form_and_the_per_step_return_for_summed_chunks():
    from ogpo.train.value_probe import chunk_returns_to_go, discounted_returns_to_go

    rewards, starts = np.array([0.0, 0.0, 1.0, 0.0, 2.0]), np.array([0, 2, 4])
    # max: R = (0, 1, 2); G2 = 2, G1 = 1 + 0.5^2 * 2, G0 = 0 + 0.5^2 * G1
    np.testing.assert_allclose(chunk_returns_to_go(rewards, starts, 0.5, "max"), [0.375, 1.5, 2.0])
    rewards = np.random.default_rng(0).normal(size=23)
    starts = np.array([0, 4, 8, 12, 16, 20])  # the last chunk cut short by the episode's end
    np.testing.assert_allclose(chunk_returns_to_go(rewards, starts, 0.9, "sum"),
                               discounted_returns_to_go(rewards, 0.9)[starts])
    with pytest.raises(ValueError, match="unknown chunk reward"):
        chunk_returns_to_go(rewards, starts, 0.9, "mean")


def test_value_probe_pairs_each_decision_with_its_monte_carlo_return():
    """toy-pointmaze with an untrained policy (every episode fails, 100 steps of -1): one pair per executed chunk,
    each with the discounted return of the steps left in its episode."""
    from ogpo.envs.registry import get_task
    from ogpo.policies import make_policy
    from ogpo.train.evaluate import evaluate
    from ogpo.train.value_probe import ValueProbe

    cfg = build_config("cpu", task="toy-pointmaze", overrides={"policy.hidden_dim": 16, "policy.num_layers": 1})
    task = get_task("toy-pointmaze")
    policy = make_policy(task.obs_dim, task.act_dim, cfg.policy)
    norm = Normalizer(np.zeros(task.obs_dim, np.float32), np.ones(task.obs_dim, np.float32), -np.ones(2, np.float32),
                      np.ones(2, np.float32))
    probe = ValueProbe(lambda obs, chunks, frames: torch.full((len(obs),), -3.0), gamma=0.9, success_bonus=5.0)
    result = evaluate(task, policy, norm, 6, 3, seed=0, probe=probe)
    assert result["eval/success_rate"] == 0 and result["eval/length"] == task.max_episode_steps
    horizon, steps = policy.horizon, task.max_episode_steps
    per_episode = [-(1 - 0.9 ** (steps - start)) / (1 - 0.9) for start in range(0, steps, horizon)]
    assert len(probe.pairs) == 6 * len(per_episode)
    np.testing.assert_allclose(sorted(m for _, m in probe.pairs), sorted(per_episode * 6), rtol=1e-6)
    assert result["q_vs_mc/bias"] == pytest.approx(-3.0 - np.mean(per_episode))


def test_success_bonus_reaches_the_replay_buffer_through_the_loop(tmp_path):
    """A short toy-pointmaze fine-tuning with train.success_bonus 5: stored success steps carry 0 + 5."""
    from test_pipeline import POINTMAZE_SMALL

    from ogpo.envs.registry import get_task
    from ogpo.train.checkpoint import load_checkpoint
    from ogpo.train.online import finetune
    from ogpo.train.pretrain import pretrain

    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides={
        **POINTMAZE_SMALL, "train.env_steps": 600, "train.success_bonus": 5.0, "pretrain.max_steps": 1500,
        "pretrain.eval_every": 1500})
    pretrain(cfg, tmp_path / "bc", get_task("toy-pointmaze").expert(20, 0), progress=False)
    finetune(cfg, tmp_path / "ft", init_checkpoint=tmp_path / "bc", progress=False)
    _, states = load_checkpoint(tmp_path / "ft", groups=("buffer",))
    rewards, success, terminated, count = (states["buffer"][k] for k in ("rewards", "success", "terminated", "count"))
    written = torch.arange(rewards.shape[1]) < count[:, None]
    ends = success & terminated
    assert ends.any() and (rewards[ends] == 5.0).all() and (rewards[written & ~ends] == -1.0).all()


def test_auto_precision_is_bf16_only_where_the_device_has_it_natively():
    from ogpo.policies.base import native_bf16, resolve_precision

    assert resolve_precision("auto", "cpu") == ("bf16" if native_bf16("cpu") else "fp32")
    assert resolve_precision("fp32", "cpu") == "fp32" and resolve_precision("bf16", "cpu") == "bf16"
    algo = tiny_algo(**{"train.precision": "auto"})
    expected = torch.bfloat16 if native_bf16("cpu") else None
    assert algo.policy.velocity.hidden_dtype == expected and algo.critic_target.hidden_dtype == expected
