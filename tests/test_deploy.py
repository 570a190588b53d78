"""`ogpo.load_policy` / `ogpo export`: a policy users take home acts in env units, round-trips through an export
with identical actions, loads with safetensors' own `load_model`, and refuses exports from a newer format. An
export holds only the networks acting reads, for every method; `Policy.step` keeps one chunk queue per env, so a
vector env that resets one env re-plans that env only; `ogpo eval --mode acting` evaluates the acting rule."""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_model, save_model
from torch import nn

import ogpo
from ogpo import OGPOError
from ogpo.algos import ALGORITHMS, make_algorithm
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.deploy import Policy, _from_checkpoint, acting_networks, build_networks, save_export
from ogpo.envs.registry import get_task
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain
from ogpo.utils import task_metadata
from test_pipeline import POINTMAZE_SMALL

RUN = {**POINTMAZE_SMALL, "train.env_steps": 600}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy")
    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides=RUN)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the tests run (conftest), so `ogpo eval` there reproduces the run's evaluations
    try:
        pretrain(cfg, root / "bc", get_task("toy-pointmaze").expert(20, 0), progress=False)
        finetune(cfg, root / "ft", init_checkpoint=root / "bc", progress=False)
    finally:
        torch.set_num_threads(threads)
    return root


def test_readme_example(runs, tmp_path):
    """The README's example, as written there (run directory -> export -> act in an env)."""
    run_dir, export_dir = runs / "ft", tmp_path / "policy"
    ogpo.export_policy(run_dir, export_dir)
    policy = ogpo.load_policy(export_dir)                  # or ogpo.load_policy(run_dir)
    env = get_task("toy-pointmaze").make_env()
    obs, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(policy.step(obs))
        if terminated:
            break
    assert policy.act(obs).shape == (4, 2)  # one chunk: H x A, env units


@pytest.mark.parametrize("name", ["bc", "ft"])
@pytest.mark.parametrize("how", ["eval", "acting"])
def test_export_round_trip_gives_identical_actions(runs, tmp_path, name, how):
    assert main(["export", "--checkpoint", str(runs / name), "--out", str(tmp_path / "out")]) == 0
    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    direct = ogpo.load_policy(runs / name, how=how, seed=3).act(obs)
    exported = ogpo.load_policy(tmp_path / "out", how=how, seed=3).act(obs)
    assert direct.shape == (16, 4, 2)
    np.testing.assert_array_equal(direct, exported)
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["config.json", "model.safetensors"]
    # safetensors' own loader takes the plain names into freshly built networks
    networks, algo = build_networks(ogpo.config.RunConfig.from_dict(config["config"]), config["task"], config["kind"],
                                    "cpu")
    held = nn.ModuleDict({k: networks[k] for k in config["networks"]})
    missing, unexpected = load_model(held, str(tmp_path / "out" / "model.safetensors"))
    assert not missing and not unexpected
    assert config["networks"] == (["policy"] if name == "bc" else ["policy", "policy_target", "critic_target"])


def test_slim_export_leaves_out_the_online_critic(runs, tmp_path):
    """OGPO+ acts by best-of-N EMA-actor chunks under the target critic and is evaluated with its online actor:
    the online critic only learns, so the export leaves it out (and a call to it says so)."""
    out = ogpo.export_policy(runs / "ft", tmp_path / "slim") / "model.safetensors"
    with safe_open(str(out), "pt") as f:
        keys = list(f.keys())
    assert not [k for k in keys if k.startswith("critic.")] and any(k.startswith("critic_target.") for k in keys)
    networks, *_ = _from_checkpoint(runs / "ft", "cpu")
    save_model(networks, str(tmp_path / "every_network.safetensors"))
    critic_bytes = sum(p.numel() * p.element_size() for p in networks["critic"].parameters())
    assert critic_bytes > 0 and out.stat().st_size <= (tmp_path / "every_network.safetensors").stat().st_size - critic_bytes
    policy = ogpo.load_policy(out.parent, how="acting")
    assert policy.act(np.zeros(4, np.float32)).shape == (4, 2)  # acts (both modes: the round-trip test)
    with pytest.raises(OGPOError, match="holds no 'critic' network"):
        policy.algorithm.critic(torch.zeros(1, 4), torch.zeros(1, 8))


# Each method, and the settings that change what it acts with.
EXPORT_CASES = [(name, {}) for name in ALGORITHMS] + [
    ("ogpo", {"actor.act_best_of_n": 1}), ("ogpo+", {"train.eval_policy": "ema"}), ("qc", {"qc.evaluate": "best_of_n"}),
    ("expo", {"expo.evaluate": "full"}), ("dsrl", {"dsrl.variant": "na"}),
    ("ogpo+", {"train.task": "toy-pointmaze-image", "critic.obs": "image"}),  # the critics' own encoders
    ("ogpo+", {"train.task": "toy-pointmaze-image", "critic.obs": "shared"})]  # the actors' encoders


@pytest.mark.parametrize("name, overrides", EXPORT_CASES,
                         ids=[f"{n}-{'-'.join(f'{k}={v}' for k, v in o.items())}".rstrip("-") for n, o in EXPORT_CASES])
def test_every_method_exports_only_the_networks_it_acts_with(name, overrides, tmp_path):
    """An export of each method acts exactly as the method does, in both modes, from fewer networks than it trains
    with; a network it left out would raise if acting called it (QC ranks by its online critic, so QC keeps it)."""
    small = {**POINTMAZE_SMALL, "policy.kind": ALGORITHMS[name].policies[0], "critic.num_critics": 2,
             "dppo.ft_steps": 2, **overrides}
    cfg = build_config("cpu", task=small.pop("train.task", "toy-pointmaze"), algo=name, overrides=small)
    task = get_task(cfg.train.task)
    torch.manual_seed(0)
    algo = make_algorithm(task_policy(task, cfg.policy), cfg, training=False)
    networks = nn.ModuleDict(algo.modules())
    normalizer = Normalizer.from_demos(task.expert(4, 0), -1.0, 1.0)
    meta = {"task": task_metadata(task), "kind": "finetune"}
    out = save_export(acting_networks(networks, algo), cfg, normalizer, meta, tmp_path / "export")
    held = json.loads((out / "config.json").read_text())["networks"]
    assert set(held) < set(networks)
    if name == "qc":
        assert "critic" in held and "critic_target" not in held
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(6, 4)).astype(np.float32)
    frames = None if task.frames is None else rng.integers(0, 256, (6, *task.frame_shape), dtype=np.uint8)
    for how in ("eval", "acting"):
        direct = Policy(algo.policy, algo, cfg, normalizer, meta, how, seed=3).act(obs, frames)
        np.testing.assert_array_equal(ogpo.load_policy(out, how=how, seed=3).act(obs, frames), direct)


def test_step_executes_chunks_action_by_action(runs):
    policy = ogpo.load_policy(runs / "ft", seed=1)
    obs = np.zeros(4, np.float32)
    chunk = ogpo.load_policy(runs / "ft", seed=1).act(obs)
    steps = [policy.step(obs) for _ in range(4)]
    np.testing.assert_array_equal(np.stack(steps), chunk)  # the first chunk, one action per call
    policy.reset()
    assert policy._queue is None
    batch = policy.step(np.zeros((3, 4), np.float32))
    assert batch.shape == (3, 2)


def test_step_replans_only_the_envs_whose_episode_starts(runs):
    """episode_start drops an env's queued actions and re-plans it from this observation; the other envs go on
    with their chunks and re-plan when theirs are used up, each at its own pace."""
    policy, reference = ogpo.load_policy(runs / "bc", seed=1), ogpo.load_policy(runs / "bc", seed=1)
    horizon = policy.horizon
    obs = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    restarted = obs.copy()
    restarted[1] += 1.0  # env 1's new episode
    first = reference.act(obs)  # [3, H, A]: what step's first call plans, in the same sampling calls
    second = reference.act(restarted[[1]])[0]  # env 1's chunk at its new start
    third = reference.act(obs[[0, 2]])  # envs 0 and 2, once their first chunks are used up
    np.testing.assert_array_equal(policy.step(obs), first[:, 0])
    step = policy.step(restarted, episode_start=np.array([False, True, False]))
    np.testing.assert_array_equal(step, [first[0, 1], second[0], first[2, 1]])
    for k in range(2, horizon):
        np.testing.assert_array_equal(policy.step(obs), [first[0, k], second[k - 1], first[2, k]])
    step = policy.step(obs, episode_start=np.zeros(3, bool))  # nobody starts: envs 0 and 2 run out, env 1 not
    np.testing.assert_array_equal(step, [third[0, 0], second[horizon - 1], third[1, 0]])
    with pytest.raises(OGPOError, match="one bool per env"):
        policy.step(obs, episode_start=[True])
    with pytest.raises(OGPOError, match="call reset\\(\\) when the number of envs changes"):
        policy.step(obs[:2])


def test_step_drives_a_gymnasium_vector_env_that_resets_envs_one_at_a_time(runs):
    """The docs' loop: envs with different episode limits auto-reset (SAME_STEP) at different steps; each env
    re-plans exactly at its episode starts and every horizon steps after them, from its own observation."""
    limits = (5, 7, 9)
    envs = gymnasium.vector.SyncVectorEnv(
        [lambda n=n: gymnasium.wrappers.TimeLimit(get_task("toy-pointmaze").make_env(), n) for n in limits],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)
    policy = ogpo.load_policy(runs / "ft", seed=0)
    planned = []
    act = policy.act
    policy.act = lambda o, f=None: planned.append(o) or act(o, f)  # records each re-planning call's observations
    obs, _ = envs.reset(seed=0)
    since_start, starting, replans = np.zeros(3, int), np.ones(3, bool), 0
    for _ in range(20):
        planned.clear()
        actions = policy.step(obs, episode_start=starting)
        due = since_start % policy.horizon == 0
        assert [o.tolist() for o in planned] == ([obs[due].tolist()] if due.any() else [])  # those due, in one call
        replans += due.sum()
        next_obs, _, terminated, truncated, _ = envs.step(actions)
        starting = terminated | truncated
        since_start = np.where(starting, 0, since_start + 1)
        obs = next_obs
    envs.close()
    assert replans > 20 * len(limits) / policy.horizon  # episode starts re-planned envs off the chunk cadence


def test_to_moves_the_policy_and_returns_it(runs, device):
    policy, twin = ogpo.load_policy(runs / "ft", how="acting", seed=2), ogpo.load_policy(runs / "ft", how="acting", seed=2)
    assert policy.to(device) is policy and twin.to(device) is twin and policy.device == torch.device(device)
    assert {p.device.type for m in policy._networks for p in m.parameters()} == {torch.device(device).type}
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    chunk = policy.act(obs)
    assert isinstance(chunk, np.ndarray) and chunk.shape == (5, 4, 2)
    np.testing.assert_allclose(chunk, twin.act(obs))  # reproducible after the move: the same seed, the same draws
    policy.step(obs)
    assert policy.to("cpu").step(obs).shape == (5, 2)  # the queue survives a move


@pytest.mark.parametrize("mode, metric", [("acting", "eval_acting"), ("ode", "eval")])
def test_eval_reproduces_the_runs_final_evaluation_of_each_rule(runs, capsys, mode, metric):
    """`ogpo eval --mode acting` is the evaluation fine-tuning logs as eval_acting/* (the rollout acting rule),
    `--mode ode` the one it logs as eval/*: at the run's own seed and episodes they give its final numbers."""
    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides=RUN)
    final = [r for r in map(json.loads, (runs / "ft" / "metrics.jsonl").read_text().splitlines())
             if f"{metric}/success_rate" in r][-1]
    assert main(["eval", "--checkpoint", str(runs / "ft"), "--mode", mode, "--episodes", str(cfg.train.eval_episodes),
                 "--envs", str(cfg.train.eval_envs), "--seed", str(cfg.train.seed + 1)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == mode and out["checkpoint"].endswith(str(final["env_steps"]))
    assert (out["success_rate"], out["episodes"], out["return"], out["length"]) == tuple(
        final[f"{metric}/{k}"] for k in ("success_rate", "episodes", "return", "length"))


def test_eval_q_vs_mc_reproduces_the_runs_own_final_pairs(runs, capsys, tmp_path):
    """`ogpo eval --q-vs-mc DIR` at the run's seed and episodes writes exactly the (Q, return) pairs the run's
    final evaluation wrote, and prints their summary; a BC checkpoint has no critic to score with."""
    from ogpo.train.rundir import read_q_vs_mc

    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides=RUN)
    assert main(["eval", "--checkpoint", str(runs / "ft"), "--episodes", str(cfg.train.eval_episodes),
                 "--envs", str(cfg.train.eval_envs), "--seed", str(cfg.train.seed + 1), "--q-vs-mc", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    own, again = read_q_vs_mc(runs / "ft")[-1], read_q_vs_mc(tmp_path)
    assert len(again) == 1 and again[0] == own and len(own["q"]) > 0
    assert out["q_vs_mc"]["bias"] == pytest.approx(np.mean(own["q"]) - np.mean(own["mc"]), abs=1e-3)
    assert out["q_vs_mc_file"] == str(tmp_path / "q_vs_mc" / f"{own['env_steps']}.json")
    assert main(["eval", "--checkpoint", str(runs / "ft"), "--episodes", "2", "--q-vs-mc", str(runs / "ft")]) == 2
    assert "already holds Q-vs-Monte-Carlo pairs" in capsys.readouterr().err  # the run's own file is kept
    assert read_q_vs_mc(runs / "ft")[-1] == own
    assert main(["eval", "--checkpoint", str(runs / "bc"), "--episodes", "2", "--q-vs-mc", str(tmp_path)]) == 2
    assert "has no acting rule" in capsys.readouterr().err


def test_eval_set_changes_how_a_checkpoint_acts_and_refuses_a_new_network_shape(runs, capsys):
    from ogpo.train.evaluate import load_acting_policy

    algo, _, _ = load_acting_policy(runs / "ft", rule=True, overrides={"actor.act_best_of_n": 3})
    default, _, _ = load_acting_policy(runs / "ft", rule=True)
    assert algo.cfg.actor.act_best_of_n == 3 and default.cfg.actor.act_best_of_n not in (1, 3)
    obs = torch.zeros(2, 4)
    scored = []  # how many candidates the acting rule ranks per state
    real_score = ogpo.algos.base.score_candidates
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ogpo.algos.base, "score_candidates",
                   lambda critic, o, candidates, *a, **k: scored.append(candidates.shape[1]) or real_score(
                       critic, o, candidates, *a, **k))
        algo.act(obs)
    assert scored == [3]
    assert main(["eval", "--checkpoint", str(runs / "ft"), "--mode", "acting", "--episodes", "2", "--envs", "2",
                 "--set", "actor.act_best_of_n=3"]) == 0
    assert json.loads(capsys.readouterr().out)["overrides"] == {"actor.act_best_of_n": "3"}
    assert main(["eval", "--checkpoint", str(runs / "ft"), "--episodes", "2", "--set", "policy.hidden_dim=8"]) == 2
    err = capsys.readouterr().err
    assert "no longer fits after the overrides" in err and "policy.hidden_dim" in err


def test_eval_acting_refuses_a_bc_checkpoint(runs, capsys):
    assert main(["eval", "--checkpoint", str(runs / "bc"), "--mode", "acting", "--episodes", "2"]) == 2
    assert "has no acting rule" in capsys.readouterr().err


def test_bad_inputs_name_the_problem(runs, tmp_path):
    ogpo.export_policy(runs / "ft", tmp_path / "out")
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    config["format_version"] = 99
    (tmp_path / "out" / "config.json").write_text(json.dumps(config))
    with pytest.raises(OGPOError, match="format version 99, newer than this ogpo reads"):
        ogpo.load_policy(tmp_path / "out")
    policy = ogpo.load_policy(runs / "ft")
    with pytest.raises(OGPOError, match=r"observations must be \[4\] or \[B, 4\]"):
        policy.act(np.zeros(5))


def test_training_entry_points_as_functions(tmp_path):
    """ogpo.pretrain / ogpo.finetune return what `ogpo pretrain` / `ogpo finetune` print, run_dir included."""
    small = POINTMAZE_SMALL
    bc = ogpo.pretrain("toy-pointmaze", tmp_path / "bc", overrides={**small, "pretrain.num_demos": 10}, progress=False)
    assert bc["run_dir"] == str(tmp_path / "bc") and bc["bc_steps"] > 0 and (tmp_path / "bc" / "demos.npz").exists()
    ft = ogpo.finetune(tmp_path / "bc", tmp_path / "ft", algo="ogpo+", overrides={**small, "train.env_steps": 400},
                       progress=False)
    assert ft["run_dir"] == str(tmp_path / "ft") and ft["env_steps"] >= 400 and 0 <= ft["final_success"] <= 1
    again = ogpo.finetune(resume=tmp_path / "ft", progress=False)  # a finished run: nothing left to do
    assert again["env_steps"] == ft["env_steps"]
    with pytest.raises(OGPOError, match="pass --policy BC_RUN_DIR"):
        ogpo.finetune()


def test_wandb_tracking_in_offline_mode(tmp_path, monkeypatch):
    """train.wandb mirrors the run directory's rows and config to an offline W&B run kept in the run directory
    (its id in RUN/wandb_id, which a resumed run reuses). No network is touched (offline, no credentials)."""
    pytest.importorskip("wandb")
    for key, value in {"WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_ERROR_REPORTING": "false",
                       "WANDB_DISABLE_GIT": "true"}.items():
        monkeypatch.setenv(key, value)
    overrides = {**POINTMAZE_SMALL, "pretrain.num_demos": 10, "train.env_steps": 400, "train.wandb": "ogpo-test"}
    ogpo.pretrain("toy-pointmaze", tmp_path / "bc", overrides=overrides, progress=False)
    ogpo.finetune(tmp_path / "bc", tmp_path / "ft", overrides=overrides, progress=False)
    run_id = (tmp_path / "ft" / "wandb_id").read_text()
    [log] = (tmp_path / "ft" / "wandb").glob(f"offline-run-*-{run_id}/run-{run_id}.wandb")
    data = log.read_bytes()
    assert b"online/eval/success_rate" in data and b"online/critic/loss" in data and b"toy-pointmaze" in data
    from ogpo.train.rundir import wandb_mode

    monkeypatch.delenv("WANDB_MODE")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    assert wandb_mode() == "offline"  # no credentials: offline, decided without a connection
