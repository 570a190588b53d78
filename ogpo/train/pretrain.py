"""Behaviour cloning with clip-BC: train the generative loss on demonstrations and stop as soon as the
evaluated success reaches `pretrain.clip_threshold`, so fine-tuning starts from a weak policy as in the paper
(at most 50% success). Success can jump past the ceiling between two evaluations (lift: 0.24 -> 0.64 in 100
steps); then training resumes from the previous evaluation with evaluations twice as frequent, up to
`clip_rollbacks` times. An overshoot after those falls back to the previous evaluation's checkpoint, just under
the threshold (`pretrain.accept_overshoot false`), so the start never exceeds the ceiling on its own check.
The start chosen is the check that read low among many near the jump, so with `pretrain.confirm_episodes` it is
evaluated again on fresh episodes before it is handed over, stepping back to earlier checks while that figure
exceeds the ceiling.

SIGTERM or SIGINT stops after the current gradient step with a checkpoint `checkpoints/stopped` (network,
optimiser, the rollback snapshot, RNG and counters) that `ogpo pretrain --resume RUN` continues exactly; until
then fine-tuning refuses the run."""

from __future__ import annotations

import copy
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from ogpo import Interrupted, OGPOError
from ogpo.algos.base import check_finite
from ogpo.config import PretrainConfig, RunConfig
from ogpo.data.demoset import DemoSet
from ogpo.encoders import augment_frames
from ogpo.envs.frames import demo_frames
from ogpo.envs.registry import Task, get_task
from ogpo.envs.vector import VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.policies.base import set_hidden_precision
from ogpo.train.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint
from ogpo.train.evaluate import evaluate, make_eval_envs
from ogpo.train.rundir import RunDir, plot_success
from ogpo.utils import StopSignals, rng_state, seed_everything, set_rng_state, task_metadata


STOPPED = "stopped"
"""The checkpoint a graceful stop writes; `meta.json` kind `bc-stopped`."""
CONFIRM_FALLBACKS = 3
"""Checks below the threshold kept (with their networks) for a start that fails its confirmation to step back to."""
CONFIRM_SEED_OFFSET = 500
"""The confirmation's episodes are seeded `train.seed` + this: initial states apart from the checks' (seed + 1),
fine-tuning's and the demo's final evaluation's."""


@dataclass
class Progress:
    """How far clip-BC is: what a graceful stop's checkpoint records (its `loop`) and a resume continues from."""

    interval: int
    """BC steps between evaluations (`pretrain.eval_every`, halved by each rollback)."""
    summary: dict
    """What `pretrain` returns: the accepted checkpoint's BC steps and success, whether it clipped, rollbacks."""
    done: int = 0
    """BC gradient steps that count (a rollback returns to the previous evaluation's)."""
    since_eval: int = 0
    running_loss: float = 0.0
    """Summed BC loss since the last evaluation."""
    previous_step: int = 0
    """The step of the last evaluation below the clip threshold (or 0): where a rollback returns to."""
    previous_success: float | None = None
    """That evaluation's success (None before the first): the start an overshoot falls back to."""
    below: list = field(default_factory=list)
    """[BC step, success] of the newest `CONFIRM_FALLBACKS` checks below the threshold, oldest first: where a start
    that fails its confirmation steps back to (their networks are `ClipBC.below_states`)."""


class ClipBC:
    """Clip-BC of `policy` on the demonstration batches: gradient steps, and on the evaluation cadence the clip
    rule (stop at a weak start, roll back an overshoot); a stop signal checkpoints the whole state."""

    def __init__(self, cfg: RunConfig, run: RunDir, task: Task, normalizer: Normalizer, demos: DemoSet,
                 meta: dict, device: torch.device):
        p = self.p = cfg.pretrain
        self.cfg, self.run, self.task, self.normalizer, self.meta, self.device = cfg, run, task, normalizer, meta, device
        obs_raw, chunks_raw = demos.action_chunks(cfg.policy.horizon)
        self.obs = normalizer.obs(obs_raw, device)  # [N, O]
        self.chunks = normalizer.actions_from_env(chunks_raw, device).reshape(len(self.obs), -1)  # [N, H*A]
        self.frames = (None if task.frames is None else
                       torch.as_tensor(demo_frames(demos, task.frames), device=device))  # [N, V, Hi, Wi, 3]
        self.policy = task_policy(task, cfg.policy).to(device)
        set_hidden_precision(self.policy, cfg.train.precision, device)
        self.optimizer = torch.optim.AdamW(self.policy.parameters(), lr=p.lr)
        self.clip = 0 < p.clip_threshold <= 1
        self.progress = Progress(interval=p.eval_every, summary={
            "policy_kind": cfg.policy.kind, "bc_steps": 0, "bc_success": None, "clipped": False,
            "bc_overshoot": False, "bc_rollbacks": 0})
        self.previous = (copy.deepcopy(self.policy.state_dict()), copy.deepcopy(self.optimizer.state_dict()))
        """(policy state, optimiser state) at the last evaluation below the clip threshold, or the start."""
        self.below_states: list[dict] = []
        """The policy states of `progress.below`'s checks."""

    def restore(self, saved: dict, states: dict) -> None:
        """Continue the stopped run whose checkpoint is (`saved` meta, `states`), on the same demonstrations."""
        if (saved["demos"]["steps"] != self.meta["demos"]["steps"]
                or saved["normalizer"] != json.loads(json.dumps(self.meta["normalizer"]))):
            raise OGPOError(f"the demonstrations given to resume {self.run.path} are not the ones it was trained on "
                            f"({self.meta['demos']['steps']} steps, the run had {saved['demos']['steps']}); pass its "
                            f"own --demos ({saved['demos']['file'] or 'the file it was started with'})")
        self.policy.load_state_dict(states["policy"])
        self.optimizer.load_state_dict(states["optimizer"])
        self.progress = Progress(**saved["loop"])
        self.previous = (states["previous_policy"], states["previous_optimizer"])
        self.below_states = [states[f"below_policy_{i}"] for i in range(len(self.progress.below))]
        set_rng_state(states["rng"], saved["rng"])

    def save_stopped(self, signal_name: str) -> None:
        """Checkpoint everything as `checkpoints/stopped`, then raise `Interrupted`."""
        rng_tensors, rng_meta = rng_state()
        groups = {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                  "previous_policy": self.previous[0], "previous_optimizer": self.previous[1], "rng": rng_tensors,
                  **{f"below_policy_{i}": state for i, state in enumerate(self.below_states)}}
        save_checkpoint(self.run.checkpoints, STOPPED, groups, {**self.meta, "kind": "bc-stopped",
                                                                "loop": asdict(self.progress), "rng": rng_meta,
                                                                "metric_rows": self.run.num_rows})
        raise Interrupted(f"stopped by {signal_name} at BC step {self.progress.done}; checkpoint written: "
                          f"{self.run.checkpoints / STOPPED}. Resume with `ogpo pretrain --resume {self.run.path}`")

    def step(self) -> float:
        """One BC gradient step on a random batch of demonstration chunks (image tasks: DrQ-shifted frames)."""
        index = torch.randint(len(self.obs), (self.p.batch_size,), device=self.device)
        loss = self.policy.bc_loss(self.obs[index], self.chunks[index], None if self.frames is None else
                                   augment_frames(self.frames[index], self.cfg.policy.image_shift))
        check_finite("BC loss", loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        progress = self.progress
        progress.running_loss += loss.item()
        progress.done, progress.since_eval = progress.done + 1, progress.since_eval + 1
        return loss.item()

    def evaluate_and_clip(self, eval_envs: VecEnv, bar: tqdm, loss: float) -> bool:
        """Evaluate and log; then the clip rule: an overshoot past `clip_ceiling` rolls back to the previous
        evaluation (at most `clip_rollbacks` times) and evaluates twice as often, and after those the start is the
        previous evaluation's (`accept_overshoot` keeps the overshoot); otherwise the policy is the run's `bc`
        checkpoint. Returns whether BC is done (success reached `clip_threshold`, or the fallback)."""
        p, t, progress, summary = self.p, self.cfg.train, self.progress, self.progress.summary
        self.policy.eval()
        result = evaluate(self.task, self.policy, self.normalizer, p.eval_episodes, t.eval_envs, t.seed + 1,
                          t.eval_mode, self.device, eval_envs)
        self.policy.train()
        success = result["eval/success_rate"]
        self.run.log("pretrain", 0, {"bc_step": progress.done, "bc/loss": progress.running_loss / progress.since_eval,
                                     **result}, step=progress.done)
        progress.running_loss, progress.since_eval = 0.0, 0
        bar.set_postfix(loss=f"{loss:.3f}", success=f"{success:.2f}")
        if self.clip and success > p.clip_ceiling and summary["bc_rollbacks"] < p.clip_rollbacks:
            # Overshot the weak start between two evaluations: resume from the last one below the threshold and
            # look twice as often, so the checkpoint lands in [threshold, ceiling].
            progress.done = progress.previous_step
            self.policy.load_state_dict(self.previous[0])
            self.optimizer.load_state_dict(self.previous[1])
            progress.interval = max(1, progress.interval // 2)
            summary["bc_rollbacks"] += 1
            bar.n = progress.done
            return False
        if (self.clip and success > p.clip_ceiling and not p.accept_overshoot
                and progress.previous_success is not None):
            # Out of rollbacks: the weak start must stay under the ceiling, so it is the previous evaluation's
            # checkpoint (saved as `bc` then), just under the threshold.
            self.policy.load_state_dict(self.previous[0])
            summary.update(bc_steps=progress.previous_step, bc_success=progress.previous_success, clipped=True,
                           bc_overshoot=True)
            return True
        summary.update(bc_steps=progress.done, bc_success=success)
        save_checkpoint(self.run.checkpoints, "bc", {"policy": self.policy.state_dict()},
                        {**self.meta, "bc_steps": progress.done, "bc_success": success})
        if self.clip and success >= p.clip_threshold:
            summary.update(clipped=True, bc_overshoot=success > p.clip_ceiling)
            return True
        progress.previous_step, progress.previous_success = progress.done, success
        self.previous = (copy.deepcopy(self.policy.state_dict()), copy.deepcopy(self.optimizer.state_dict()))
        progress.below = (progress.below + [[progress.done, success]])[-CONFIRM_FALLBACKS:]
        self.below_states = (self.below_states + [self.previous[0]])[-CONFIRM_FALLBACKS:]
        return False

    def confirm(self) -> None:
        """Evaluate the clipped start on `confirm_episodes` fresh episodes and make that its `bc_success` (the
        check's figure becomes `bc_check_success`). Above the ceiling, the start steps back to the newest kept
        check below the threshold before it, which is confirmed in turn; `bc_confirmed` says whether one passed
        (if none did, the start is the earliest tried)."""
        p, t, summary = self.p, self.cfg.train, self.progress.summary
        chosen = [summary["bc_steps"], summary["bc_success"]], copy.deepcopy(self.policy.state_dict())
        earlier = [(check, state) for check, state in zip(self.progress.below, self.below_states)
                   if check[0] < summary["bc_steps"]]
        seed = t.seed + CONFIRM_SEED_OFFSET
        envs = make_eval_envs(self.task, p.confirm_episodes, t.eval_envs, seed, t.env_workers, t.env_fault_limit,
                              t.env_fault_window)
        self.policy.eval()
        try:
            for (step, check_success), state in [chosen, *reversed(earlier)]:
                self.policy.load_state_dict(state)
                result = evaluate(self.task, self.policy, self.normalizer, p.confirm_episodes, t.eval_envs, seed,
                                  t.eval_mode, self.device, envs)
                self.run.log("pretrain", 0, {"bc_step": step, **{key.replace("eval/", "confirm/", 1): value
                                                                  for key, value in result.items()}}, step=step)
                success = result["eval/success_rate"]
                summary.update(bc_steps=step, bc_success=success, bc_check_success=check_success,
                               bc_confirmed=success <= p.clip_ceiling)
                if summary["bc_confirmed"]:
                    break
        finally:
            envs.close()


def short_of_threshold(task_name: str, p: PretrainConfig, rows: list[dict]) -> str:
    """What a clip-BC run that ran out of BC steps below its threshold hands over, and how to reach the threshold."""
    checks = [(row["bc_step"], row["eval/success_rate"]) for row in rows
              if row.get("phase") == "pretrain" and "eval/success_rate" in row]
    best_step, best = max(checks, key=lambda check: check[1])
    return (f"clip-BC on {task_name} never reached its {p.clip_threshold} threshold in {p.max_steps} BC steps "
            f"(best check {best:.2f} at BC step {best_step:.0f}, last {checks[-1][1]:.2f}): the start is the last "
            "network, weaker than a clipped one. More BC steps (--pretrain.max_steps), demonstrations "
            "(--pretrain.num_demos) or a higher BC learning rate (--pretrain.lr) may reach it")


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
    meta = {"kind": "bc", "config": cfg.to_dict(), "normalizer": normalizer.to_dict(), "task": task_metadata(task),
            "demos": {"source": demos.source, "episodes": demos.num_episodes, "steps": len(demos.observations),
                      "file": demo_file, "filter": demo_filter},
            "acting_policy": "policy"}
    bc = ClipBC(cfg, run, task, normalizer, demos, meta, device)
    if stopped is not None:
        bc.restore(*stopped)
    eval_envs = make_eval_envs(task, p.eval_episodes, t.eval_envs, t.seed + 1, t.env_workers, t.env_fault_limit,
                               t.env_fault_window)
    bar = tqdm(total=p.max_steps, initial=bc.progress.done, desc=f"BC {task.name}", disable=not progress, mininterval=2)
    try:
        with StopSignals() as stop:
            while bc.progress.done < p.max_steps:
                if stop.requested:
                    bc.save_stopped(stop.requested)
                loss = bc.step()
                bar.update(1)
                if bc.progress.since_eval < bc.progress.interval and bc.progress.done < p.max_steps:
                    continue
                if bc.evaluate_and_clip(eval_envs, bar, loss):
                    break
            if bc.progress.summary["clipped"] and p.confirm_episodes > 0:
                bc.confirm()
            if bc.clip and not bc.progress.summary["clipped"]:
                bc.progress.summary["warning"] = short_of_threshold(task.name, p, run.rows())
                if progress:
                    tqdm.write(f"ogpo: warning: {bc.progress.summary['warning']}")
            # The start as handed over: its network and the whole summary (a sweep reads `finished`).
            save_checkpoint(run.checkpoints, "bc", {"policy": bc.policy.state_dict()},
                            {**meta, **bc.progress.summary, "finished": True})
    finally:
        bar.close()
        eval_envs.close()
        run.close()
    shutil.rmtree(run.checkpoints / STOPPED, ignore_errors=True)  # done: `latest` names the final `bc`
    plot_success(run.rows(), run.path / "bc_success_vs_steps.png", "bc_step", f"clip-BC on {task.name}")
    return {**bc.progress.summary, "checkpoint": str(run.checkpoints / "bc")}


__all__ = ["pretrain", "short_of_threshold"]
