"""`ogpo.load_policy` / `ogpo export`: a policy users take home acts in env units, round-trips through an export
with identical actions, loads with safetensors' own `load_model`, and refuses exports from a newer format."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.torch import load_model

import ogpo
from ogpo import OGPOError
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.deploy import build_networks
from ogpo.envs.registry import get_task
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain
from test_pipeline import POINTMAZE_SMALL


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy")
    cfg = build_config("cpu", task="toy-pointmaze", algo="ogpo+", overrides={**POINTMAZE_SMALL, "train.env_steps": 600})
    pretrain(cfg, root / "bc", get_task("toy-pointmaze").expert(20, 0), progress=False)
    finetune(cfg, root / "ft", init_checkpoint=root / "bc", progress=False)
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
    networks, _ = build_networks(ogpo.config.RunConfig.from_dict(config["config"]), config["task"], config["kind"], "cpu")
    missing, unexpected = load_model(networks, str(tmp_path / "out" / "model.safetensors"))
    assert not missing and not unexpected
    assert config["networks"] == (["policy"] if name == "bc" else list(networks.keys()))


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
