"""Behaviour cloning with clip-BC: train the generative loss on demonstrations and stop as soon as the
evaluated success reaches `pretrain.clip_threshold`, so fine-tuning starts from a weak policy as in the paper
(at most 50% success). Success can jump past the ceiling between two evaluations (lift: 0.24 -> 0.64 in 100
steps); then training resumes from the previous evaluation with evaluations twice as frequent, up to
`clip_rollbacks` times.

SIGTERM or SIGINT stops after the current gradient step with a checkpoint `checkpoints/stopped` (network,
optimiser, the rollback snapshot, RNG and counters) that `ogpo pretrain --resume RUN` continues exactly; until
then fine-tuning refuses the run."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import torch
from tqdm import tqdm

from ogpo import Interrupted, OGPOError
from ogpo.algos.base import check_finite
from ogpo.config import RunConfig
from ogpo.data.demoset import DemoSet
from ogpo.encoders import augment_frames
from ogpo.envs.frames import demo_frames
from ogpo.envs.registry import get_task
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.policies.base import set_hidden_precision
from ogpo.train.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from ogpo.train.evaluate import evaluate, make_eval_envs
from ogpo.train.rundir import RunDir, plot_success
from ogpo.utils import StopSignals, rng_state, seed_everything, set_rng_state, task_metadata


STOPPED = "stopped"
"""The checkpoint a graceful stop writes; `meta.json` kind `bc-stopped`."""


def pretrain(cfg: RunConfig | None, run_path: Path | str, demos: DemoSet, progress: bool = True,
             resume: bool = False, demo_file: str | None = None, demo_filter: str | None = None) -> dict:
    """Returns a summary with the checkpoint path, BC steps and the last evaluated success. `resume` continues a
    stopped run under its own config (`cfg` is then ignored); `demo_file` and `demo_filter` (where `demos` came
    from) are recorded so that a resume can read them again."""
    run_path = Path(run_path)
    stopped = load_checkpoint(run_path, resolved=find_checkpoint(run_path, STOPPED)) if resume else None
    if stopped is not None:
        run = RunDir.open_existing(run_path, purge_step=stopped[0]["loop"]["done"])
        run.truncate_rows(stopped[0]["metric_rows"])
        cfg = run.cfg
    p, t = cfg.pretrain, cfg.train
    if p.eval_episodes < 1:
        raise OGPOError(f"pretrain.eval_episodes is {p.eval_episodes}: clip-BC stops on evaluated success and the "
                        "checkpoint records it, so evaluate at least 1 episode (50 for a 2%-resolution estimate)")
    task = get_task(t.task).in_env(demos.env_meta).with_frame_stack(cfg.policy.frame_stack)
    demos.check_matches(task.obs_dim, task.act_dim, task.name)
    demos.check_action_bounds(task.action_low, task.action_high, task.name)
    seed_everything(t.seed, t.threads)
    device = torch.device(t.device)
    if stopped is None:
        run = RunDir(run_path, cfg)
    normalizer = Normalizer.from_demos(demos, task.action_low, task.action_high, cfg.policy.obs_norm,
                                       cfg.policy.obs_clip)
    obs_raw, chunks_raw = demos.action_chunks(cfg.policy.horizon)
    obs = normalizer.obs(obs_raw, device)  # [N, O]
    chunks = normalizer.actions_from_env(chunks_raw, device).reshape(len(obs), -1)  # [N, H*A]
    frames = None if task.frames is None else torch.as_tensor(demo_frames(demos, task.frames), device=device)  # [N, V, Hi, Wi, 3]
    policy = task_policy(task, cfg.policy).to(device)
    set_hidden_precision(policy, t.precision, device)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=p.lr)
    clip = 0 < p.clip_threshold <= 1
    meta = {"kind": "bc", "config": cfg.to_dict(), "normalizer": normalizer.to_dict(), "task": task_metadata(task),
            "demos": {"source": demos.source, "episodes": demos.num_episodes, "steps": len(demos.observations),
                      "file": demo_file, "filter": demo_filter},
            "acting_policy": "policy"}
    summary = {"policy_kind": cfg.policy.kind, "bc_steps": 0, "bc_success": None, "clipped": False,
               "bc_overshoot": False, "bc_rollbacks": 0}
    running_loss, done, interval, since_eval = 0.0, 0, p.eval_every, 0
    # (step, policy state, optimiser state) at the last evaluation below the clip threshold, or the start
    previous = (0, copy.deepcopy(policy.state_dict()), copy.deepcopy(optimizer.state_dict()))
    if stopped is not None:
        saved, states = stopped
        if saved["demos"]["steps"] != meta["demos"]["steps"] or saved["normalizer"] != json.loads(json.dumps(meta["normalizer"])):
            raise OGPOError(f"the demonstrations given to resume {run_path} are not the ones it was trained on "
                            f"({meta['demos']['steps']} steps, the run had {saved['demos']['steps']}); pass its own "
                            f"--demos ({saved['demos']['file'] or 'the file it was started with'})")
        policy.load_state_dict(states["policy"])
        optimizer.load_state_dict(states["optimizer"])
        loop = saved["loop"]
        running_loss, done, interval, since_eval, summary = (loop[k] for k in ("running_loss", "done", "interval",
                                                                                "since_eval", "summary"))
        previous = (loop["previous_step"], states["previous_policy"], states["previous_optimizer"])
        set_rng_state(states["rng"], saved["rng"])

    def save_stopped(signal_name: str) -> None:
        rng_tensors, rng_meta = rng_state()
        groups = {"policy": policy.state_dict(), "optimizer": optimizer.state_dict(), "previous_policy": previous[1],
                  "previous_optimizer": previous[2], "rng": rng_tensors}
        loop = {"running_loss": running_loss, "done": done, "interval": interval, "since_eval": since_eval,
                "summary": summary, "previous_step": previous[0]}
        save_checkpoint(run.checkpoints, STOPPED, groups, {**meta, "kind": "bc-stopped", "loop": loop,
                                                           "rng": rng_meta, "metric_rows": run.num_rows})
        raise Interrupted(f"stopped by {signal_name} at BC step {done}; checkpoint written: "
                          f"{run.checkpoints / STOPPED}. Resume with `ogpo pretrain --resume {run.path}`")

    eval_envs = make_eval_envs(task, p.eval_episodes, t.eval_envs, t.seed + 1, t.env_workers, t.env_fault_limit,
                               t.env_fault_window)
    bar = tqdm(total=p.max_steps, initial=done, desc=f"BC {task.name}", disable=not progress, mininterval=2)
    try:
        with StopSignals() as stop:
            while done < p.max_steps:
                if stop.requested:
                    save_stopped(stop.requested)
                index = torch.randint(len(obs), (p.batch_size,), device=device)
                loss = policy.bc_loss(obs[index], chunks[index],
                                      None if frames is None else augment_frames(frames[index], cfg.policy.image_shift))
                check_finite("BC loss", loss)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                running_loss += loss.item()
                done, since_eval = done + 1, since_eval + 1
                bar.update(1)
                if since_eval < interval and done < p.max_steps:
                    continue
                policy.eval()
                result = evaluate(task, policy, normalizer, p.eval_episodes, t.eval_envs, t.seed + 1, t.eval_mode,
                                  device, eval_envs)
                policy.train()
                success = result["eval/success_rate"]
                run.log("pretrain", 0, {"bc_step": done, "bc/loss": running_loss / since_eval, **result}, step=done)
                running_loss, since_eval = 0.0, 0
                bar.set_postfix(loss=f"{loss.item():.3f}", success=f"{success:.2f}")
                if clip and success > p.clip_ceiling and summary["bc_rollbacks"] < p.clip_rollbacks:
                    # Overshot the weak start between two evaluations: resume from the last one below the threshold
                    # and look twice as often, so the checkpoint lands in [threshold, ceiling].
                    done, policy_state, optimizer_state = previous
                    policy.load_state_dict(policy_state)
                    optimizer.load_state_dict(optimizer_state)
                    interval = max(1, interval // 2)
                    summary["bc_rollbacks"] += 1
                    bar.n = done
                    continue
                summary.update(bc_steps=done, bc_success=success)
                save_checkpoint(run.checkpoints, "bc", {"policy": policy.state_dict()},
                                {**meta, "bc_steps": done, "bc_success": success})
                if clip and success >= p.clip_threshold:
                    summary.update(clipped=True, bc_overshoot=success > p.clip_ceiling)
                    break
                previous = (done, copy.deepcopy(policy.state_dict()), copy.deepcopy(optimizer.state_dict()))
    finally:
        bar.close()
        eval_envs.close()
        run.close()
    shutil.rmtree(run.checkpoints / STOPPED, ignore_errors=True)  # done: `latest` names the final `bc`
    plot_success(run.rows(), run.path / "bc_success_vs_steps.png", "bc_step", f"clip-BC on {task.name}")
    summary["checkpoint"] = str(run.checkpoints / "bc")
    return summary


__all__ = ["pretrain"]
