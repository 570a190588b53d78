"""Behaviour cloning with clip-BC: train the generative loss on demonstrations and stop as soon as the
evaluated success reaches `pretrain.clip_threshold`, so fine-tuning starts from a weak policy as in the paper."""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm import trange

from ogpo.algos.base import check_finite
from ogpo.config import RunConfig
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import get_task
from ogpo.normalization import Normalizer
from ogpo.policies import make_policy
from ogpo.train.checkpoint import save_checkpoint
from ogpo.train.evaluate import evaluate, make_eval_envs
from ogpo.train.rundir import RunDir, plot_success
from ogpo.utils import seed_everything, task_metadata


def pretrain(cfg: RunConfig, run_path: Path | str, demos: DemoSet, progress: bool = True) -> dict:
    """Returns a summary with the checkpoint path, BC steps and the last evaluated success."""
    p, t = cfg.pretrain, cfg.train
    task = get_task(t.task).in_env(demos.env_meta)
    demos.check_matches(task.obs_dim, task.act_dim, task.name)
    seed_everything(t.seed, t.threads)
    device = torch.device(t.device)
    run = RunDir(run_path, cfg)
    normalizer = Normalizer.from_demos(demos, task.action_low, task.action_high)
    obs_raw, chunks_raw = demos.action_chunks(cfg.policy.horizon)
    obs = normalizer.obs(obs_raw, device)  # [N, O]
    chunks = normalizer.actions_from_env(chunks_raw, device).reshape(len(obs), -1)  # [N, H*A]
    policy = make_policy(task.obs_dim, task.act_dim, cfg.policy).to(device)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=p.lr)
    clip = 0 < p.clip_threshold <= 1
    meta = {"kind": "bc", "config": cfg.to_dict(), "normalizer": normalizer.to_dict(), "task": task_metadata(task),
            "demos": {"source": demos.source, "episodes": demos.num_episodes, "steps": len(demos.observations)},
            "acting_policy": "policy"}
    eval_envs = make_eval_envs(task, p.eval_episodes, t.eval_envs, t.seed + 1, t.env_workers)
    summary = {"bc_steps": 0, "bc_success": None, "clipped": False}
    running_loss = 0.0
    bar = trange(p.max_steps, desc=f"BC {task.name}", disable=not progress, mininterval=2)
    for step in bar:
        index = torch.randint(len(obs), (p.batch_size,), device=device)
        loss = policy.bc_loss(obs[index], chunks[index])
        check_finite("BC loss", loss)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        running_loss += loss.item()
        done = step + 1
        if done % p.eval_every == 0 or done == p.max_steps:
            policy.eval()
            result = evaluate(task, policy, normalizer, p.eval_episodes, t.eval_envs, t.seed + 1, t.eval_mode, device, eval_envs)
            policy.train()
            run.log("pretrain", 0, {"bc_step": done, "bc/loss": running_loss / p.eval_every, **result}, step=done)
            running_loss = 0.0
            summary.update(bc_steps=done, bc_success=result["eval/success_rate"])
            bar.set_postfix(loss=f"{loss.item():.3f}", success=f"{result['eval/success_rate']:.2f}")
            reached = clip and result["eval/success_rate"] >= p.clip_threshold
            save_checkpoint(run.checkpoints, "bc", {"policy": policy.state_dict()},
                            {**meta, "bc_steps": done, "bc_success": result["eval/success_rate"]})
            if reached:
                summary["clipped"] = True
                break
    eval_envs.close()
    plot_success(run.rows(), run.path / "bc_success_vs_steps.png", "bc_step", f"clip-BC on {task.name}")
    run.close()
    summary["checkpoint"] = str(run.checkpoints / "bc")
    return summary


__all__ = ["pretrain"]
