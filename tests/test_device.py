"""Device-sensitive paths, on the device `OGPO_TEST_DEVICE` names (cpu in `make test`; `OGPO_TEST_DEVICE=cuda
pytest -m device` on a GPU, as benchmarks/cuda_paper_preset.sh runs them): buffers, every method's update and
acting, bf16 hidden layers, and a fine-tuning run that resumes exactly."""

from __future__ import annotations

import json

import pytest
import torch

from ogpo.algos import make_algorithm
from ogpo.buffers import ReplayBuffer
from ogpo.config import build_config
from ogpo.envs.registry import get_task
from ogpo.policies import make_policy
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain

pytestmark = pytest.mark.device

TINY = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.denoising_steps": 4, "critic.hidden_dim": 32,
        "critic.num_layers": 2, "critic.num_critics": 3, "critic.batch_size": 16, "actor.num_states": 8,
        "actor.group_size": 4, "actor.bc_batch_size": 16, "qc.best_of_n": 4, "expo.num_samples": 2,
        "critic.discount": 0.9, "train.buffer_capacity": 4096}


def device_replay(device: str, steps: int = 40) -> ReplayBuffer:
    gen = torch.Generator().manual_seed(0)
    replay = ReplayBuffer(2, 256, 1, 2, device)
    rows = torch.arange(2, device=device)
    for _ in range(steps):
        obs = torch.randn(2, 1, generator=gen).to(device)
        replay.add(rows, obs, (torch.rand(2, 2, generator=gen) * 2 - 1).to(device), torch.rand(2, generator=gen).to(device),
                   (torch.rand(2, generator=gen) > 0.7).to(device), torch.zeros(2, dtype=torch.bool, device=device),
                   torch.randn(2, 1, generator=gen).to(device), (torch.rand(2, generator=gen) > 0.5).to(device))
    return replay


def test_replay_sequences_stay_on_the_device(device):
    batch = device_replay(device).sample(32, 4, 0.9)
    for name in ("obs", "actions", "reward_sum", "bootstrap", "next_obs", "length"):
        assert getattr(batch, name).device.type == torch.device(device).type, name
    assert device_replay(device).sample(8, 4, 0.9, successful_only=True).obs.shape == (8, 1)


@pytest.mark.parametrize("algo_name", ["ogpo+", "ogpo+ca", "awr", "fpo", "bptt", "qc", "dsrl", "expo", "calql"])
def test_every_method_updates_and_acts_on_the_device(algo_name, device):
    torch.manual_seed(0)
    cfg = build_config("cpu", task="toy-bimodal", algo=algo_name,
                       overrides={**TINY, "train.device": device, "dsrl.variant": "na"})
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg, device)
    replay = device_replay(device)
    if algo_name == "calql":  # Cal-QL's own buffer (`make_replay`) keeps Monte-Carlo returns: fill it the same way
        source, replay = replay, algo.make_replay(2, 256, 1, 2)
        for row in (0, 1):  # an online row and the demonstration row
            replay.add_episodes(row, source.obs[row, :20], source.actions[row, :20], source.rewards[row, :20],
                                torch.tensor([10, 20], device=device), torch.tensor([True, False], device=device),
                                torch.tensor([True, False], device=device))
    for _ in range(3):
        metrics = algo.update(replay)
    assert metrics and all(torch.isfinite(torch.as_tensor(v)).all() for v in metrics.values()), metrics
    actions = algo.act(torch.randn(5, 1, device=device), "sde")
    assert actions.device.type == torch.device(device).type and actions.abs().max() <= 1


def test_bf16_hidden_layers_match_fp32_within_tolerance(device):
    torch.manual_seed(0)
    cfg = build_config("cpu", task="toy-bimodal", overrides=TINY)
    policy = make_policy(1, 2, cfg.policy).to(device)
    obs, noise = torch.randn(64, 1, device=device), torch.randn(64, 2, device=device)
    fp32 = policy.denoise(obs, noise, "ode")
    from ogpo.policies.base import set_hidden_precision

    set_hidden_precision(policy, "bf16", torch.device(device))
    bf16 = policy.denoise(obs, noise, "ode")
    assert bf16.dtype == torch.float32 and (bf16 - fp32).abs().max() < 0.05


def test_a_fine_tuning_run_on_the_device_resumes_exactly(device, tmp_path):
    small = {**TINY, "train.device": device, "pretrain.max_steps": 60, "pretrain.eval_every": 60,
             "pretrain.eval_episodes": 8, "train.env_steps": 192, "train.warmup_env_steps": 32,
             "train.checkpoint_every": 96, "train.eval_every": 96, "train.eval_episodes": 8, "train.eval_envs": 8,
             "train.log_every": 48, "train.num_envs": 8}
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo+", overrides=small)
    pretrain(cfg, tmp_path / "bc", get_task("toy-bimodal").expert(200, 0), progress=False)
    finetune(cfg, tmp_path / "full", init_checkpoint=tmp_path / "bc", progress=False)
    finetune(cfg, tmp_path / "cut", init_checkpoint=tmp_path / "bc", progress=False, stop_after_env_steps=96)
    finetune(None, tmp_path / "cut", resume=True, progress=False)

    def rows(run):
        return [{k: v for k, v in json.loads(line).items() if k != "time_s" and not k.startswith("time/")}
                for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows(tmp_path / "cut") == rows(tmp_path / "full")
    assert json.loads((tmp_path / "full" / "config.json").read_text())["train"]["device"] == device
