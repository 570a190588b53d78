"""End-to-end checks of the training pipeline: learning on toy tasks, resume, clip-BC, and bad input."""

import json

import numpy as np
import pytest
import torch

from ogpo import OGPOError
from ogpo.algos import NonFiniteLossError
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.deploy import load_policy
from ogpo.envs.registry import get_task
from ogpo.envs.toy import SUCCESS_REWARD, bimodal_reward
from ogpo.train.checkpoint import load_checkpoint
from ogpo.train.evaluate import evaluate, load_acting_policy
from ogpo.sweep import BCResult, bc_finished, bc_line
from ogpo.train.online import finetune
from ogpo.train.pretrain import CONFIRM_SEED_OFFSET, pretrain
from ogpo.train.rundir import SUCCESS_CURVES, RunDir, success_curves

POINTMAZE_SMALL = {
    "pretrain.max_steps": 300, "pretrain.eval_every": 150, "pretrain.eval_episodes": 8, "pretrain.clip_threshold": 0.0,
    "train.env_steps": 1200, "train.warmup_env_steps": 200, "train.checkpoint_every": 400, "train.eval_every": 400,
    "train.eval_episodes": 8, "train.eval_envs": 4, "train.log_every": 200, "train.num_envs": 4,
    "policy.hidden_dim": 32, "policy.num_layers": 2, "critic.hidden_dim": 32, "critic.num_layers": 2,
    "actor.num_states": 8, "actor.group_size": 4, "critic.batch_size": 32, "actor.bc_batch_size": 16,
}


def pointmaze_bc_start(tmp_path_factory, overrides: dict) -> tuple:
    """A small clip-BC start on toy-pointmaze (20 expert demos): (its config, its run directory)."""
    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides=overrides)
    path = tmp_path_factory.mktemp("bc")
    pretrain(cfg, path, get_task("toy-pointmaze").expert(20, 0), progress=False)
    return cfg, path


@pytest.fixture(scope="module")
def pointmaze_bc(tmp_path_factory):
    return pointmaze_bc_start(tmp_path_factory, POINTMAZE_SMALL)


def test_ogpo_plus_reaches_both_optimal_modes_on_bimodal(tmp_path):
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo+")
    pretrain(cfg, tmp_path / "bc", get_task("toy-bimodal").expert(cfg.pretrain.num_demos, 0), progress=False)
    summary = finetune(cfg, tmp_path / "ft", init_checkpoint=tmp_path / "bc", progress=False)
    values = {}
    for name in ("bc", "ft"):
        policy, normalizer, _ = load_acting_policy(tmp_path / name)
        actions = policy.sample(normalizer.obs(np.ones((4000, 1))), "ode", torch.Generator().manual_seed(0)).numpy()
        reward = bimodal_reward(actions)
        values[name] = (reward.mean(), ((actions[:, 0] < 0) & (reward >= SUCCESS_REWARD)).mean(),
                        ((actions[:, 0] > 0) & (reward >= SUCCESS_REWARD)).mean())
    bc_value, bc_left, bc_right = values["bc"]
    value, left, right = values["ft"]
    assert bc_value < 0.5 and bc_left + bc_right < 0.1  # the weak start
    assert value > 0.85  # near-optimal (the optimum is 1, the corridor 0.7)
    assert left > 0.15 and right > 0.15  # mass stays on both optimal modes
    assert summary["final_success"] > 0.7


def test_clip_bc_stops_at_threshold(tmp_path):
    overrides = {**POINTMAZE_SMALL, "pretrain.max_steps": 3000, "pretrain.eval_every": 100,
                 "pretrain.eval_episodes": 10, "pretrain.clip_threshold": 0.3}
    cfg = build_config("cpu", task="toy-pointmaze", overrides=overrides)
    summary = pretrain(cfg, tmp_path, get_task("toy-pointmaze").expert(40, 0), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    successes = [r["eval/success_rate"] for r in rows]
    assert summary["clipped"] and successes[-1] >= 0.3 and summary["policy_kind"] == "flow"
    assert all(s < 0.3 for s in successes[:-1])  # stopped at the first evaluation that reached it
    assert summary["bc_steps"] < 3000 and rows[-1]["bc_step"] == summary["bc_steps"]
    meta, _ = load_checkpoint(tmp_path)
    assert meta["bc_success"] == successes[-1]


def test_clip_bc_rolls_back_when_success_overshoots_the_ceiling(tmp_path):
    overrides = {**POINTMAZE_SMALL, "pretrain.max_steps": 3000, "pretrain.eval_every": 400,
                 "pretrain.eval_episodes": 10, "pretrain.clip_threshold": 0.55, "pretrain.clip_ceiling": 0.65,
                 # the BC trajectory this test was laid out on (0.3, 0.5, 0.8 at steps 400, 800, 1200)
                 "policy.obs_norm": "std", "policy.obs_clip": 0.0, "policy.clip_ode": True}
    cfg = build_config("cpu", task="toy-pointmaze", overrides=overrides)
    summary = pretrain(cfg, tmp_path, get_task("toy-pointmaze").expert(40, 0), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r["bc_step"] for r in rows]
    # 0.3 and 0.5 are below the threshold, 0.8 at step 1200 overshoots: each rollback returns to step 800 and
    # halves the evaluation interval.
    assert steps[:3] == [400, 800, 1200] and summary["bc_rollbacks"] >= 1
    assert steps[3:] == [800 + 400 // 2**k for k in range(1, summary["bc_rollbacks"] + 1)][: len(steps) - 3]
    assert summary["clipped"] and summary["bc_success"] <= 0.65  # never above the ceiling
    if not summary["bc_overshoot"]:
        assert 0.55 <= summary["bc_success"] <= 0.65
    meta, _ = load_checkpoint(tmp_path)
    assert meta["bc_success"] == summary["bc_success"] and meta["bc_steps"] == summary["bc_steps"]


def test_clip_bc_short_of_its_threshold_warns_with_the_best_check_and_the_fix(tmp_path):
    overrides = {**POINTMAZE_SMALL, "pretrain.max_steps": 200, "pretrain.eval_every": 100,
                 "pretrain.clip_threshold": 1.0}  # out of reach in 200 BC steps
    cfg = build_config("cpu", task="toy-pointmaze", overrides=overrides)
    summary = pretrain(cfg, tmp_path, get_task("toy-pointmaze").expert(20, 0), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    checks = [(r["bc_step"], r["eval/success_rate"]) for r in rows]
    best_step, best = max(checks, key=lambda check: check[1])
    assert not summary["clipped"] and best < 1.0 and summary["bc_steps"] == 200
    warning = summary["warning"]
    assert "never reached its 1.0 threshold in 200 BC steps" in warning
    assert f"best check {best:.2f} at BC step {best_step:.0f}, last {checks[-1][1]:.2f}" in warning
    assert all(f"--pretrain.{key}" in warning for key in ("max_steps", "num_demos", "lr"))
    meta, _ = load_checkpoint(tmp_path)
    assert meta["warning"] == warning  # a sweep reusing the start still knows it
    assert warning in bc_line(BCResult("toy-pointmaze", tmp_path, summary=summary))


@pytest.mark.parametrize("accept", [False, True])
def test_an_overshoot_after_the_last_rollback_falls_back_to_the_previous_start(tmp_path, accept):
    overrides = {**POINTMAZE_SMALL, "pretrain.max_steps": 3000, "pretrain.eval_every": 400,
                 "pretrain.eval_episodes": 10, "pretrain.clip_threshold": 0.55, "pretrain.clip_ceiling": 0.65,
                 "pretrain.clip_rollbacks": 0, "pretrain.accept_overshoot": accept,
                 # the trajectory of the test above: 0.3, 0.5, 0.8 at steps 400, 800, 1200
                 "policy.obs_norm": "std", "policy.obs_clip": 0.0, "policy.clip_ode": True}
    cfg = build_config("cpu", task="toy-pointmaze", overrides=overrides)
    summary = pretrain(cfg, tmp_path, get_task("toy-pointmaze").expert(40, 0), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["bc_step"] for r in rows] == [400, 800, 1200] and rows[-1]["eval/success_rate"] > 0.65
    start = rows[-1] if accept else rows[-2]  # the overshoot itself, or the evaluation before it
    assert (summary["bc_steps"], summary["bc_success"]) == (start["bc_step"], start["eval/success_rate"])
    assert summary["clipped"] and summary["bc_overshoot"] and summary["bc_rollbacks"] == 0
    meta, _ = load_checkpoint(tmp_path)
    assert (meta["bc_steps"], meta["bc_success"]) == (summary["bc_steps"], summary["bc_success"])
    assert bc_finished(tmp_path)  # a sweep reuses the start below the threshold instead of rebuilding it


def test_a_start_above_the_ceiling_on_fresh_episodes_steps_back_to_an_earlier_check(tmp_path):
    overrides = {**POINTMAZE_SMALL, "pretrain.max_steps": 3000, "pretrain.eval_every": 400,
                 "pretrain.eval_episodes": 10, "pretrain.clip_threshold": 0.55, "pretrain.clip_ceiling": 0.65,
                 "pretrain.clip_rollbacks": 0, "pretrain.accept_overshoot": True, "pretrain.confirm_episodes": 20,
                 # the trajectory of the tests above: 0.3, 0.5, 0.8 at steps 400, 800, 1200, the overshoot kept
                 "policy.obs_norm": "std", "policy.obs_clip": 0.0, "policy.clip_ode": True}
    cfg = build_config("cpu", task="toy-pointmaze", overrides=overrides)
    summary = pretrain(cfg, tmp_path, get_task("toy-pointmaze").expert(40, 0), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    checks = {r["bc_step"]: r["eval/success_rate"] for r in rows if "eval/success_rate" in r}
    confirmations = [(r["bc_step"], r["confirm/success_rate"]) for r in rows if "confirm/success_rate" in r]
    assert list(checks) == [400, 800, 1200] and checks[1200] > 0.65
    assert all(r["confirm/episodes"] == 20 for r in rows if "confirm/episodes" in r)
    # newest first: the kept overshoot, then each check below the threshold before it, until one passes
    assert [step for step, _ in confirmations] == [1200, 800, 400][: len(confirmations)] and len(confirmations) >= 2
    assert all(success > 0.65 for _, success in confirmations[:-1])
    step, success = confirmations[-1]
    assert summary["bc_confirmed"] == (success <= 0.65) and summary["clipped"]
    assert (summary["bc_steps"], summary["bc_success"], summary["bc_check_success"]) == (step, success, checks[step])
    policy, normalizer, meta = load_acting_policy(tmp_path)
    assert (meta["bc_steps"], meta["bc_success"], meta["finished"]) == (step, success, True)
    rerun = evaluate(get_task("toy-pointmaze"), policy, normalizer, 20, cfg.train.eval_envs,
                     cfg.train.seed + CONFIRM_SEED_OFFSET, cfg.train.eval_mode)
    assert rerun["eval/success_rate"] == success  # the checkpoint holds the network that was confirmed


def _comparable(rows):
    return [{k: v for k, v in r.items() if k != "time_s" and not k.startswith("time/")} for r in rows]


def test_resume_equals_uninterrupted_run(tmp_path, pointmaze_bc):
    cfg, bc = pointmaze_bc
    full = finetune(cfg, tmp_path / "full", init_checkpoint=bc, progress=False)
    out = finetune(cfg, tmp_path / "cut", init_checkpoint=bc, progress=False, stop_after_env_steps=500)
    assert 400 <= out["interrupted_at"] < full["env_steps"]
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as f:  # a row written after the checkpoint, then a crash
        f.write(json.dumps({"phase": "online", "env_steps": 10**6}) + "\n")
    resumed = finetune(None, tmp_path / "cut", resume=True, progress=False)
    assert resumed["env_steps"] == full["env_steps"]
    # every evaluation wrote its Q-vs-Monte-Carlo pairs, and the run its plot of the first and last
    assert len(list((tmp_path / "full" / "q_vs_mc").glob("*.json"))) == sum(
        "eval/success_rate" in r for r in _comparable(RunDir.open_existing(tmp_path / "full").rows()) if r["phase"] == "online")
    assert (tmp_path / "full" / "q_vs_mc.png").exists()
    rows_full = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    rows_cut = [json.loads(x) for x in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert _comparable(rows_cut) == _comparable(rows_full)
    steps = [r["env_steps"] for r in rows_cut]
    assert steps == sorted(steps)
    _, a = load_checkpoint(tmp_path / "full")
    _, b = load_checkpoint(tmp_path / "cut")
    for group in ("policy", "policy_target", "critic", "critic_target"):
        for key in a[group]:
            assert torch.equal(a[group][key], b[group][key]), f"{group}.{key} differs after resume"
    assert torch.equal(a["buffer"]["obs"], b["buffer"]["obs"])


def test_the_budget_is_exact_the_acting_rule_keeps_its_cadence_and_the_time_split_adds_up(tmp_path, pointmaze_bc):
    cfg, bc = pointmaze_bc
    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides={
        **POINTMAZE_SMALL, "train.env_steps": 800, "train.checkpoint_every": 400, "train.eval_every": 200,
        "train.eval_acting_every": 400, "train.endpoint_eval_episodes": 12})
    summary = finetune(cfg, tmp_path, init_checkpoint=bc, progress=False)
    # Before, the envs drained to episode ends at the budget too: this run took 1,384 env steps.
    assert summary["env_steps"] == 800
    meta, _ = load_checkpoint(tmp_path)
    assert meta["loop"]["env_steps"] == 800 and meta["loop"]["complete"]
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert max(r["env_steps"] for r in rows) == 800
    online = [r["env_steps"] for r in rows if "eval/success_rate" in r]
    acting = [r["env_steps"] for r in rows if "eval_acting/success_rate" in r]
    assert len(online) == 5 and online[0] == 0 and online[-1] == 800  # evaluations fall at chunk ends
    # the acting rule: at the start, at the first evaluation 400 steps after it, and at the final one
    assert acting == [0, next(s for s in online if s >= 400), 800]
    episodes = [r["eval/episodes"] for r in rows if "eval/success_rate" in r]
    assert episodes == [12, 8, 8, 8, 12]  # the start and the final figure on more episodes
    split = summary["timing"]
    top = {phase: s for phase, s in split.items() if "/" not in phase and phase != "wall"}
    assert {"setup", "act", "sim", "replay", "update", "eval", "checkpoint", "log", "other"} <= set(top)
    assert all(s >= 0 for s in top.values()) and sum(top.values()) == pytest.approx(split["wall"], rel=1e-6)
    parts = ("update/critic", "update/critic_success", "update/actor")
    assert sum(split.get(p, 0.0) for p in parts) <= split["update"] and split["update/critic"] > 0
    assert split["update/actor"] > 0
    assert split["eval/online/sim"] + split["eval/online/policy"] + split["eval/acting/sim"] <= split["eval"]
    # the intermediate checkpoint at 400 drained: its steps and the slots of envs that idled are counted
    assert summary["draining"]["env_steps"] > 0
    windows = [r for r in rows if "time/env_steps_per_s" in r]
    assert windows and all(0 <= r["time/sim_fraction"] <= 1 for r in windows)


def test_run_directory_is_self_describing(tmp_path, pointmaze_bc):
    cfg, bc = pointmaze_bc
    finetune(cfg, tmp_path, init_checkpoint=bc, progress=False)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["train"]["task"] == "toy-pointmaze" and config["actor"]["bc_weight"] == 1.0
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all("env_steps" in r and r["phase"] == "online" for r in rows)
    evals = [r for r in rows if "eval/success_rate" in r]
    assert evals[0]["env_steps"] == 0 and all(r["eval/episodes"] == 8 for r in evals)
    assert any(k.startswith("actor/") for r in rows for k in r) and any(k.startswith("critic/") for r in rows for k in r)
    assert list(tmp_path.glob("events.out.tfevents.*"))
    assert (tmp_path / "success_vs_env_steps.png").stat().st_size > 1000
    assert set(success_curves(rows, "env_steps")) == {label for _, label in SUCCESS_CURVES}  # both rules, labelled
    latest = tmp_path / "checkpoints" / (tmp_path / "checkpoints" / "latest").read_text()
    assert {"policy.safetensors", "critic.safetensors", "algo.safetensors", "buffer.safetensors", "meta.json"} <= {
        p.name for p in latest.iterdir()}
    meta = json.loads((latest / "meta.json").read_text())
    assert meta["task"]["obs_dim"] == 4 and len(meta["normalizer"]["obs_mean"]) == 4
    assert len(list((tmp_path / "checkpoints").glob("[0-9]*"))) <= cfg.train.keep_checkpoints


def test_non_finite_loss_stops_with_message_and_keeps_checkpoint(tmp_path, pointmaze_bc, monkeypatch):
    import ogpo.algos.base as base

    cfg, bc = pointmaze_bc
    calls = {"n": 0}
    real_loss = base.critic_loss

    def poisoned(q, target):
        calls["n"] += 1
        loss = real_loss(q, target)
        return loss * float("nan") if calls["n"] > 300 else loss  # after the first checkpoint (1-2 TD steps per update)

    monkeypatch.setattr(base, "critic_loss", poisoned)
    with pytest.raises(NonFiniteLossError, match="critic loss became nan.*last checkpoint"):
        finetune(cfg, tmp_path, init_checkpoint=bc, progress=False)
    meta, states = load_checkpoint(tmp_path)
    assert meta["loop"]["env_steps"] >= 400
    assert all(torch.isfinite(v).all() for v in states["policy"].values())
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) >= meta["metric_rows"]


def test_cube_single_through_every_cli_command(tmp_path, capsys):
    small = ["--policy.hidden_dim", "32", "--policy.num_layers", "2", "--pretrain.max_steps", "40",
             "--pretrain.eval_every", "20", "--pretrain.eval_episodes", "2", "--train.eval_envs", "2"]
    assert main(["tasks"]) == 0 and "cube-single" in capsys.readouterr().out
    assert main(["algos"]) == 0 and "ogpo+ca" in capsys.readouterr().out
    demos = tmp_path / "demos.npz"
    assert main(["demos", "--task", "cube-single", "--episodes", "3", "--out", str(demos)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["expert_success_rate"] > 0.6
    assert main(["pretrain", "--task", "cube-single", "--demos", str(demos), "--run-dir", str(tmp_path / "bc"), *small]) == 0
    capsys.readouterr()
    finetune_args = ["--critic.hidden_dim", "32", "--critic.num_layers", "2", "--critic.num_critics", "2",
                     "--actor.num_states", "8", "--actor.group_size", "4", "--critic.batch_size", "32",
                     "--train.num_envs", "2", "--train.env_steps", "240", "--train.warmup_env_steps", "80",
                     "--train.eval_every", "200", "--train.eval_episodes", "2", "--train.eval_envs", "2",
                     "--train.checkpoint_every", "200", "--train.utd", "0.1"]
    for algo in ("ogpo", "ogpo+ca"):
        assert main(["finetune", "--algo", algo, "--policy", str(tmp_path / "bc"), "--run-dir", str(tmp_path / algo),
                     *finetune_args]) == 0
        out = json.loads(capsys.readouterr().out.splitlines()[-1])
        assert out["env_steps"] >= 240
    assert json.loads((tmp_path / "ogpo+ca" / "config.json").read_text())["actor"]["advantage"] == "conservative"
    assert main(["eval", "--checkpoint", str(tmp_path / "ogpo+ca"), "--episodes", "3", "--envs", "3"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 3 and 0.0 <= result["success_rate"] <= 1.0
    assert main(["demo", "--task", "cube-single", "--run-dir", str(tmp_path / "demo"), "--final-episodes", "2",
                 "--pretrain.num_demos", "3", *small, *finetune_args]) == 0
    printed = capsys.readouterr().out
    closing, summary = printed[printed.index("[4/4]"):].split("\n", 2)[1:]
    summary = json.loads(summary)
    assert {"bc_success", "final_success_bc", "final_success_online", "final_success_acting", "env_steps",
            "wall_time_s"} <= set(summary)
    # the headline is the acting rule's figure, and the closing line names it, gives the other rule's and starts from
    # the BC start's figure on the same final episodes
    assert summary["final_rule"] == "acting" and summary["final_success"] == summary["final_success_acting"]
    assert "acting rule" in closing and f"the online actor: {summary['final_success_online']:.2f}" in closing
    assert closing.startswith(f"cube-single: BC start {summary['final_success_bc']:.2f} -> "
                              f"{summary['final_success']:.2f}")
    assert (tmp_path / "demo" / "ogpo+" / "success_vs_env_steps.png").exists()
    assert load_policy(summary["policy"]).act(np.zeros(get_task("cube-single").obs_dim)).ndim == 2  # the export


def test_demo_runs_lift_on_its_own_budget_in_fp32():
    from ogpo.pipeline import DEMO_TASK, demo_config

    cfg = demo_config()
    assert (DEMO_TASK, cfg.train.task, cfg.train.algo) == ("lift", "lift", "ogpo+")
    assert (cfg.train.env_steps, cfg.train.precision, cfg.train.success_bonus) == (15_000, "fp32", 5.0)
    assert (cfg.pretrain.eval_episodes, cfg.pretrain.confirm_episodes) == (25, 50)  # the start is confirmed
    assert build_config("paper", task="lift").pretrain.confirm_episodes == 0  # the authors' recipe has no such step
    assert demo_config("cube-single").train.env_steps == build_config("cpu", task="cube-single").train.env_steps
    mine = demo_config(overrides={"train.env_steps": 500, "train.precision": "bf16"}).train  # a user's flags win
    assert (mine.env_steps, mine.precision) == (500, "bf16")


def test_bad_inputs_get_clear_messages(tmp_path, capsys):
    maze = tmp_path / "maze.npz"
    assert main(["demos", "--task", "toy-pointmaze", "--episodes", "2", "--out", str(maze)]) == 0
    capsys.readouterr()
    cases = [
        (["pretrain", "--task", "cube-single", "--demos", str(maze)], r"observation size 4 and action size 2.*observation size 28 and action size 5"),
        (["pretrain", "--task", "cube-single", "--demos", str(tmp_path / "missing.npz")], "missing.npz"),
        (["pretrain", "--task", "nope"], "unknown task 'nope'"),
        (["finetune", "--algo", "nope", "--policy", str(tmp_path)], "unknown algorithm 'nope'|holds no checkpoint"),
        (["eval", "--checkpoint", str(tmp_path / "nothing")], "does not exist"),
    ]
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip file")
    cases.append((["pretrain", "--task", "cube-single", "--demos", str(corrupt)], "corrupt"))
    import re

    for argv, pattern in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert re.search(pattern, err, re.S), (argv, err)


def test_out_of_range_values_are_refused_where_they_are_parsed(capsys):
    for key, value, allowed in (("train.num_envs", "-4", "at least 1"), ("train.env_steps", "-100", "at least 1"),
                                ("critic.tau", "1.5", "between 0 and 1"), ("actor.group_size", "1", "at least 2")):
        with pytest.raises(OGPOError, match=rf"{key} must be {allowed}, got {value}"):
            build_config("cpu", task="lift", overrides={key: value})
        assert main(["config", "--task", "lift", f"--{key}", value]) == 2
        assert f"{key} must be {allowed}" in capsys.readouterr().err
    for episodes in ("-3", "0"):
        with pytest.raises(SystemExit) as stopped:
            main(["demos", "--task", "lift", "--episodes", episodes])
        assert stopped.value.code == 2
        assert f"--episodes: must be at least 1, got {episodes}" in capsys.readouterr().err


def test_unknown_algorithm_with_valid_policy(tmp_path, pointmaze_bc, capsys):
    _, bc = pointmaze_bc
    assert main(["finetune", "--algo", "nope", "--policy", str(bc)]) == 2
    assert "unknown algorithm 'nope'" in capsys.readouterr().err


def test_build_config_layers_and_rejects_unknown_keys():
    cfg = build_config("paper", task="cube-single", algo="ogpo+ca", overrides={"critic.lr": "1e-3"})
    assert cfg.critic.lr == 1e-3 and cfg.actor.advantage == "conservative" and cfg.critic.num_critics == 10
    assert build_config("cpu", task="cube-single").critic.hidden_dim == 256
    with pytest.raises(OGPOError, match="unknown config key"):
        build_config("cpu", overrides={"critic.nope": 1})
    with pytest.raises(OGPOError, match="choose one of"):
        build_config("cpu", overrides={"critic.target_aggregation": "max"})


def test_demos_enter_the_replay_buffer_only_when_asked(tmp_path, pointmaze_bc):
    cfg, bc = pointmaze_bc
    demos = get_task("toy-pointmaze").expert(5, 0)
    short = {"train.env_steps": 100, "train.warmup_env_steps": 100, "train.eval_every": 1000}
    plain = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides={**POINTMAZE_SMALL, **short})
    finetune(plain, tmp_path / "plain", init_checkpoint=bc, progress=False)
    _, states = load_checkpoint(tmp_path / "plain")
    assert len(states["buffer"]["count"]) == plain.train.num_envs  # one row per env, no demonstration row
    with_demos = build_config("cpu", task="toy-pointmaze", algo="ogpo+",
                              overrides={**POINTMAZE_SMALL, **short, "train.demos_in_buffer": True})
    finetune(with_demos, tmp_path / "demos", init_checkpoint=bc, demos=demos, progress=False)
    _, states = load_checkpoint(tmp_path / "demos")
    count = states["buffer"]["count"]
    assert len(count) == with_demos.train.num_envs + 1 and int(count[-1]) == len(demos.observations)
    demo_success_steps = int(states["buffer"]["success"][-1].sum())
    starts, ends = demos.episode_starts, demos.episode_ends
    assert demo_success_steps == int(sum(e - s for s, e, ok in zip(starts, ends, demos.success) if ok))


def test_pretrain_refuses_zero_evaluation_episodes(tmp_path, capsys):
    cfg = build_config("cpu", task="toy-pointmaze", overrides={**POINTMAZE_SMALL, "pretrain.eval_episodes": 0})
    with pytest.raises(OGPOError, match="pretrain.eval_episodes is 0.*evaluate at least 1 episode"):
        pretrain(cfg, tmp_path / "bc", get_task("toy-pointmaze").expert(2, 0), progress=False)
    assert not (tmp_path / "bc").exists()  # refused before anything is written
    assert main(["pretrain", "--task", "toy-pointmaze", "--pretrain.eval_episodes", "0", "--run-dir",
                 str(tmp_path / "cli")]) != 0
    assert "pretrain.eval_episodes is 0" in capsys.readouterr().err


def test_help_shows_the_defaults_that_apply_for_the_given_task_and_algo():
    import subprocess
    import sys

    def help_text(*args):
        out = subprocess.run([sys.executable, "-m", "ogpo.cli", "finetune", *args, "--help"], capture_output=True,
                             text=True, check=True).stdout
        return " ".join(out.split())  # argparse wraps lines

    plain = help_text()
    assert "(default paper: 2000000, cpu: 40000 for task cube-single, algo ogpo+)" in plain
    assert "qc, dsrl, expo, dppo, calql, wsrl" in plain  # --algo lists every method
    lift = help_text("--task", "lift", "--algo", "dppo")
    assert "(default paper: 5.0, cpu: 5.0 for task lift, algo dppo)" in lift  # the task's success bonus
    assert "Critic updates per environment step. (default paper: 1.0, cpu: 1.0 for task lift, algo dppo)" in lift


def test_method_lists_in_the_help_come_from_the_registry(monkeypatch, capsys):
    """`--algo`, `--train.algo`, `ogpo algos` and what configs accept are the registry's (ogpo/algos/registry.py): a
    method registered there appears in each; reading it imports no torch, so building the parser does not either."""
    import subprocess
    import sys

    from ogpo.algos import ALGORITHMS, MethodSpec
    from ogpo.config import choices

    assert choices("train.algo") == tuple(ALGORITHMS)  # what configs accept
    monkeypatch.setitem(ALGORITHMS, "mine", MethodSpec("ogpo.algos.ogpo:OGPO", "a method registered by a user",
                                                        {"actor.bc_weight": 0.5}))
    for command in ("finetune", "config"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = "".join(capsys.readouterr().out.split())  # argparse wraps lines, even inside words
        assert "--train.algoSTRFine-tuningmethod(`ogpoalgos`describeseach).{" + ",".join(ALGORITHMS) + "}" in text
        assert "describesthem):" + ",".join(ALGORITHMS) in text  # --algo
    assert main(["algos"]) == 0 and "mine       [flow|diffusion] [state] a method registered by a user" in \
        capsys.readouterr().out
    assert build_config("cpu", task="toy-pointmaze", algo="mine").actor.bc_weight == 0.5  # its switches
    code = ("import sys; from ogpo.cli import build_parser; build_parser(['finetune']); "
            "assert 'torch' not in sys.modules and 'ogpo.algos.base' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_config_prints_resolved_toml_that_config_reads_back(tmp_path, capsys):
    assert main(["config", "--task", "lift", "--preset", "paper", "--train.env_steps", "500"]) == 0
    text = capsys.readouterr().out
    assert 'preset = "paper"' in text and "env_steps = 500" in text and "success_bonus = 5.0" in text
    path = tmp_path / "run.toml"
    path.write_text(text)
    assert main(["config", "--config", str(path)]) == 0
    assert capsys.readouterr().out == text  # the same config, preset included
    assert main(["config", "--config", str(path), "--train.seed", "7"]) == 0
    assert "seed = 7" in capsys.readouterr().out  # flags win over the file
    path.write_text("[trian]\nseed = 1\n")
    assert main(["config", "--config", str(path)]) == 2
    assert "unknown top-level key 'trian'" in capsys.readouterr().err
