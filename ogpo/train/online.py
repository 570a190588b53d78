"""The online fine-tuning loop: act in chunks, store every env step, update after warm-up at the UTD ratio,
evaluate on a fixed cadence, checkpoint at episode boundaries, and resume exactly. Methods that warm-start their
critic offline (calql, wsrl) first run `train/critic_pretrain.py` on the demonstrations, before the evaluation
at env step 0; the warm-up then collects with the (frozen) BC policy and leaves that critic as it is.

Checkpoints are taken when every training env sits at an episode boundary: at the checkpoint cadence the envs
stop starting new episodes, finish their current ones (their steps still count and still train), and the
checkpoint is written once all are idle. The environments then hold no state that the checkpoint lacks, so a
resumed run continues exactly as an uninterrupted one (same env seeds, RNG, buffer, optimisers, metric rows).
The budget is exact: the last chunk stops at `train.env_steps`, mid-episode where it falls, and the final
evaluation and checkpoint follow (a finished run is not resumed, so it needs no episode boundary).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ogpo import Interrupted, OGPOError
from ogpo.algos import NonFiniteLossError, make_algorithm, pretrains_critic_offline
from ogpo.buffers import ReplayBuffer, with_success_bonus
from ogpo.config import RunConfig
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import task_from_metadata
from ogpo.envs.vector import ChunkSteps, VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.train.checkpoint import find_checkpoint, load_checkpoint, report_skipped, save_checkpoint
from ogpo.train.critic_pretrain import pretrain_critic
from ogpo.train.evaluate import ValueProbe, as_acting_metrics, evaluate, evaluate_acting_rule, make_eval_envs
from ogpo.critics import aggregate
from ogpo.train.rundir import RunDir, plot_q_vs_mc, plot_success, write_q_vs_mc
from ogpo.train.timing import shares
from ogpo.utils import StopSignals, rng_state, seed_everything, set_rng_state, task_metadata
from ogpo.video import VideoRequest, prepare_rendering


@dataclass
class LoopState:
    env_steps: int = 0
    update_credit: float = 0.0
    next_eval: int = 0
    next_checkpoint: int = 0
    next_log: int = 0
    episodes: int = 0
    time_s: float = 0.0
    last_eval_steps: int = -1
    next_video: int = 0
    next_acting_eval: int = 0
    complete: bool = False
    window: dict = field(default_factory=lambda: {"episodes": 0, "successes": 0, "return": 0.0})


def add_chunk(replay: ReplayBuffer, chunk: ChunkSteps, normalizer: Normalizer, device: torch.device,
              success_bonus: float = 0.0) -> None:
    rewards = with_success_bonus(chunk.rewards, chunk.success, chunk.terminated, success_bonus)
    for j in range(chunk.stepped.shape[0]):
        rows = np.flatnonzero(chunk.stepped[j])
        if len(rows) == 0:
            continue
        replay.add(torch.as_tensor(rows, device=device), normalizer.obs(chunk.obs[j, rows], device),
                   normalizer.actions_from_env(chunk.actions[j, rows], device),
                   torch.as_tensor(rewards[j, rows], device=device),
                   torch.as_tensor(chunk.terminated[j, rows], device=device),
                   torch.as_tensor(chunk.truncated[j, rows], device=device),
                   normalizer.obs(chunk.next_obs[j, rows], device),
                   torch.as_tensor(chunk.success[j, rows], device=device),
                   *(() if chunk.images is None else (torch.as_tensor(chunk.images[j, rows], device=device),
                                                      torch.as_tensor(chunk.next_images[j, rows], device=device))))
    if chunk.faulted:
        replay.close_episodes(torch.as_tensor(chunk.faulted, device=device))


def demo_rewards(demos: DemoSet, success_bonus: float) -> np.ndarray:
    """Demonstration rewards [N] with the success bonus on each successful episode's last step, as online."""
    last = np.zeros(len(demos.rewards), bool)
    last[np.asarray(demos.episode_ends) - 1] = True
    success = np.repeat(np.asarray(demos.success, bool), np.diff(np.concatenate([[0], demos.episode_ends])))
    return with_success_bonus(demos.rewards, success, last, success_bonus)


def add_demos(replay: ReplayBuffer, row: int, demos: DemoSet, normalizer: Normalizer, device: torch.device,
              success_bonus: float = 0.0) -> None:
    ends = torch.as_tensor(demos.episode_ends, device=device)
    replay.add_episodes(row, normalizer.obs(demos.observations, device), normalizer.actions_from_env(demos.actions, device),
                        torch.as_tensor(demo_rewards(demos, success_bonus), device=device), ends, torch.as_tensor(demos.success, device=device),
                        torch.as_tensor(demos.success, device=device))


def acting_policy_name(algo) -> str:
    """The checkpoint group `ogpo eval` rebuilds: the evaluated GCP, or the whole method."""
    evaluated = algo.evaluation_policy()
    if evaluated is algo:
        return "algorithm"
    return "policy" if evaluated is algo.policy else "policy_target"


def finetune(cfg: RunConfig, run_path: Path | str, init_checkpoint: Path | str | None = None, resume: bool = False,
             demos: DemoSet | None = None, progress: bool = True, stop_after_env_steps: int | None = None,
             checkpoint: str | None = None) -> dict:
    """Fine-tune from a BC checkpoint (or resume `run_path` from its newest intact checkpoint, or from the one
    named `checkpoint`). `stop_after_env_steps` simulates an interruption."""
    if resume:
        resolved = find_checkpoint(run_path, checkpoint)
        report_skipped(resolved, "resuming from")
        meta, states = load_checkpoint(run_path, resolved=resolved)
        run = RunDir.open_existing(run_path, purge_step=meta["loop"]["env_steps"])
        cfg = run.cfg  # a resumed run always continues under its own resolved config
        run.truncate_rows(meta["metric_rows"])
        normalizer = Normalizer.from_dict(meta["normalizer"])
        task = task_from_metadata(meta["task"])
    t = cfg.train
    device = torch.device(t.device)
    seed_everything(t.seed, t.threads)
    if not resume:
        if init_checkpoint is None:
            raise OGPOError("fine-tuning needs a BC checkpoint: pass --policy RUN_DIR (from `ogpo pretrain`) or --resume")
        init_meta, init_states = load_checkpoint(init_checkpoint, groups=("policy",))
        if init_meta["kind"] == "bc-stopped":
            raise OGPOError(f"the BC run {init_checkpoint} was stopped before clip-BC finished (at BC step "
                            f"{init_meta['loop']['done']}); finish it with `ogpo pretrain --resume {init_checkpoint}`")
        if init_meta["task"]["name"] != t.task:
            raise OGPOError(f"the BC checkpoint {init_checkpoint} was trained on {init_meta['task']['name']!r}, "
                            f"not {t.task!r}; pass --task {init_meta['task']['name']} or a matching checkpoint")
        task = task_from_metadata(init_meta["task"])  # the BC data's environment (robomimic env_args) if recorded
        normalizer = Normalizer.from_dict(init_meta["normalizer"])
        run = RunDir(run_path, cfg)
    policy = task_policy(task, cfg.policy)
    if not resume:
        try:
            policy.load_state_dict(init_states["policy"])
        except RuntimeError as err:
            raise OGPOError(f"the BC checkpoint {init_checkpoint} holds a different network than policy config "
                            f"{cfg.policy}; fine-tune with the checkpoint's own policy settings ({err})") from err
    algo = make_algorithm(policy, cfg, device)
    rows = t.num_envs + (1 if t.demos_in_buffer else 0)  # the demonstrations, if kept, are the last row
    if hasattr(algo, "make_replay"):  # a method whose buffer keeps more per step (Cal-QL: Monte-Carlo returns)
        replay = algo.make_replay(rows, t.buffer_capacity, task.obs_dim, task.act_dim)
    else:
        replay = ReplayBuffer(rows, t.buffer_capacity, task.obs_dim, task.act_dim, device, frame_shape=task.frame_shape)
    offline_critic = pretrains_critic_offline(cfg)  # calql, wsrl, qc: train/critic_pretrain.py
    if not resume and offline_critic:
        if demos is None:
            raise OGPOError(f"{t.algo} pretrains its critic offline on the demonstrations, but none were given (pass "
                            f"--demos; default: the BC run's own demonstration file)")
        demos.check_matches(task.obs_dim, task.act_dim, task.name)
    if t.video_every > 0:
        prepare_rendering(task)  # before this process imports the simulator and before env workers spawn
    timer = algo.timer  # where the wall time goes (train/timing.py)
    with timer("setup"):
        envs = VecEnv(task, t.num_envs, t.seed, t.env_workers, t.env_fault_limit, t.env_fault_window)
    state = LoopState(next_eval=0, next_checkpoint=t.checkpoint_every, next_log=t.log_every)
    if resume:
        algo.load_state_dict({**states["algo"], **{k: states[k] for k in algo.modules()}})
        replay.load_state_dict(states["buffer"])
        envs.load_state_dict(meta["envs"])
        state = LoopState(**meta["loop"])
        set_rng_state(states["rng"], meta["rng"])
    elif t.demos_in_buffer:
        if task.frames is not None:
            raise OGPOError(f"train.demos_in_buffer is not available for image tasks ({task.name}) yet: the replay "
                            "buffer takes their frames online only; fine-tune without it (the paper's setting)")
        if demos is None:
            raise OGPOError("train.demos_in_buffer is set but no demonstrations were given (pass --demos)")
        demos.check_matches(task.obs_dim, task.act_dim, task.name)
        add_demos(replay, t.num_envs, demos, normalizer, device, t.success_bonus)

    meta_base = {"kind": "finetune", "config": cfg.to_dict(), "normalizer": normalizer.to_dict(),
                 "task": task_metadata(task),
                 "init_checkpoint": meta.get("init_checkpoint") if resume else str(Path(init_checkpoint).resolve()),
                 "acting_policy": acting_policy_name(algo)}

    with timer("setup"):
        eval_envs = make_eval_envs(task, max(t.eval_episodes, t.endpoint_eval_episodes), t.eval_envs, t.seed + 1,
                                   t.env_workers, t.env_fault_limit, t.env_fault_window, render=t.video_every > 0)

    def run_eval(final: bool = False) -> dict:
        probe = None
        if hasattr(algo, "critic") and algo.scores_action_chunks:  # Q vs Monte Carlo (DPPO has no Q; DSRL's is Q(s, w))
            how = cfg.critic.target_aggregation
            probe = ValueProbe(lambda obs, chunks, frames=None: aggregate(algo.critic_target(obs, chunks, frames), how),
                               cfg.critic.discount, t.success_bonus)
        video = None
        if t.video_every > 0 and state.env_steps >= state.next_video:  # film this evaluation's first episodes
            video = VideoRequest(run.path / "videos" / str(state.env_steps), t.video_episodes,
                                 (run.writer, "video/eval", state.env_steps))
            state.next_video = state.env_steps + t.video_every
        endpoint = final or state.env_steps == 0
        episodes = t.endpoint_eval_episodes if endpoint and t.endpoint_eval_episodes > 0 else t.eval_episodes
        tick = time.perf_counter()
        result = evaluate(task, algo.evaluation_policy(), normalizer, episodes, t.eval_envs, t.seed + 1,
                          t.eval_mode, device, eval_envs, probe, video, timer, "eval/online")
        result["time/eval_online_s"] = time.perf_counter() - tick
        if probe is not None:
            write_q_vs_mc(run.path, state.env_steps, probe.pairs)
        if (t.eval_acting and algo.evaluation_policy() is not algo  # the rollout rule itself (e.g. best-of-N)
                and (final or state.env_steps >= state.next_acting_eval)):
            state.next_acting_eval = state.env_steps + t.eval_acting_every
            tick = time.perf_counter()
            acting = evaluate_acting_rule(task, algo, normalizer, episodes, t.eval_envs, t.seed + 1, device, eval_envs,
                                          timer=timer)
            result.update(as_acting_metrics(acting), **{"time/eval_acting_s": time.perf_counter() - tick})
        state.last_eval_steps = state.env_steps
        return run.log("online", state.env_steps, result, time_offset=state.time_s)

    def checkpoint() -> None:
        rng_tensors, rng_meta = rng_state()
        algo_state = algo.state_dict()
        groups = {**{k: algo_state.pop(k) for k in algo.modules()}, "algo": algo_state, "buffer": replay.state_dict(),
                  "rng": rng_tensors}
        loop = {**asdict(state), "time_s": state.time_s + run.elapsed()}  # wall time summed over resumed segments
        save_checkpoint(run.checkpoints, str(state.env_steps), groups,
                        {**meta_base, "loop": loop, "envs": envs.state_dict(), "rng": rng_meta,
                         "metric_rows": run.num_rows}, keep=t.keep_checkpoints)

    # Per-metric sums and counts over a log window: some updates report a metric and others not (actor metrics
    # every `actor_update_every` updates, DPPO's once per rollout), so each is averaged over its own reports.
    sums: dict[str, torch.Tensor] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    # Each log window's share of the wall time per phase, beside the process's totals on `timer`.
    window = {"split": timer.split(), "steps": 0}

    def log_train() -> None:
        nonlocal sums, counts
        w = state.window
        values = {k: v / counts[k] for k, v in sums.items()}
        now = timer.split()
        spent = {phase: s - window["split"].get(phase, 0.0) for phase, s in now.items() if "/" not in phase}
        if window["steps"] and spent["wall"] > 0:
            values["time/env_steps_per_s"] = window["steps"] / spent["wall"]
            values.update({f"time/{phase}_fraction": f for phase, f in shares(spent).items()})
        window.update(split=now, steps=0)
        if w["episodes"]:
            values.update({"train/success_rate": w["successes"] / w["episodes"], "train/return": w["return"] / w["episodes"]})
        values.update({"train/episodes": state.episodes, "train/updates": algo.critic_updates,
                       "train/success_buffer": replay.num_successful, "train/env_faults": envs.faults})
        run.log("online", state.env_steps, values, time_offset=state.time_s)
        sums, counts = defaultdict(float), defaultdict(int)
        state.window = {"episodes": 0, "successes": 0, "return": 0.0}

    if not resume:
        if offline_critic:  # a resumed run's checkpoint already holds the pretrained critic
            steps = init_meta.get("bc_steps") if algo.critic_pretrain_steps < 0 else None  # as long as its BC (QC)
            pretrain_critic(algo, demos, normalizer, run, steps=steps, progress=progress)
        with timer("eval"):
            run_eval()  # the BC start, at env step 0
        state.next_eval = t.eval_every
    obs_running = envs.start()
    bar = tqdm(total=t.env_steps, initial=min(state.env_steps, t.env_steps), desc=f"{t.algo} {task.name}",
               disable=not progress, mininterval=2, unit="step")
    draining = False
    drain = {"env_steps": 0, "idle_env_steps": 0}  # steps taken while draining, and the slots idle envs left
    stop = StopSignals()
    try:
        stop.__enter__()
        while not state.complete and state.env_steps < t.env_steps:
            if stop.requested and not draining:  # SIGTERM / SIGINT: checkpoint at the next episode boundaries
                envs.drain()
                draining = True
            if draining and envs.all_idle:
                with timer("log"):
                    log_train()
                if not stop.requested:  # the checkpoint records the cadence it resumes with
                    state.next_checkpoint += t.checkpoint_every
                with timer("checkpoint"):
                    checkpoint()
                if stop.requested:
                    raise Interrupted(
                        f"stopped by {stop.requested} at env step {state.env_steps}; checkpoint written: "
                        f"{run.checkpoints / str(state.env_steps)}. Resume with `ogpo finetune --resume {run.path}`")
                draining = False
                envs.start()
                if stop_after_env_steps is not None and state.env_steps >= stop_after_env_steps:
                    return {"interrupted_at": state.env_steps}
                continue
            with timer("act"), torch.no_grad():
                obs = normalizer.obs(obs_running, device)
                chunks = (algo.act(obs, "sde") if envs.frames is None else
                          algo.act(obs, "sde", frames=torch.as_tensor(envs.frames, device=device)))
                actions = normalizer.actions_to_env(chunks)
            if draining:  # env steps the idle envs of a draining loop do not take
                drain["idle_env_steps"] += int((~envs.running).sum()) * algo.horizon
            with timer("sim"):  # never past the budget: the last chunk stops at exactly train.env_steps
                chunk = envs.step_chunk(actions, max_steps=t.env_steps - state.env_steps)
            with timer("replay"):
                add_chunk(replay, chunk, normalizer, device, t.success_bonus)
                algo.observe(chunk, replay)
            steps = chunk.num_steps
            window["steps"] += steps
            drain["env_steps"] += steps if draining else 0
            state.env_steps += steps
            bar.update(steps)
            for record in chunk.finished:
                state.episodes += 1
                state.window["episodes"] += 1
                state.window["successes"] += int(record.success)
                state.window["return"] += record.ret
            if state.env_steps >= t.warmup_env_steps:
                state.update_credit += steps * t.utd
                with timer("update"):
                    while state.update_credit >= 1:
                        state.update_credit -= 1
                        metrics = algo.update(replay)
                        for k, v in metrics.items():
                            sums[k] = sums[k] + v
                            counts[k] += 1
            if state.env_steps >= state.next_log:
                with timer("log"):
                    log_train()
                state.next_log += t.log_every
            if state.env_steps >= state.next_eval:
                with timer("eval"):
                    row = run_eval(final=state.env_steps >= t.env_steps)
                state.next_eval += t.eval_every
                bar.set_postfix(success=f"{row['eval/success_rate']:.2f}")
            if not draining and state.next_checkpoint <= state.env_steps < t.env_steps:
                envs.drain()
                draining = True
        if not state.complete:
            if state.last_eval_steps < t.env_steps:  # unless the cadence already evaluated past the budget
                with timer("eval"):
                    run_eval(final=True)
            with timer("log"):
                log_train()
            state.complete = True
            with timer("checkpoint"):
                checkpoint()
    except NonFiniteLossError as err:
        latest = run.checkpoints / "latest"
        where = f"last checkpoint: {run.checkpoints / latest.read_text()}" if latest.exists() else "no checkpoint yet"
        raise NonFiniteLossError(f"{err} (at env step {state.env_steps}; {where}; resume with "
                                 f"`ogpo finetune --resume {run.path}`)") from err
    finally:
        stop.__exit__()
        bar.close()
        envs.close()
        eval_envs.close()
        run.close()
    rows_all = run.rows()
    plot_success([r for r in rows_all if r["phase"] == "online"], run.path / "success_vs_env_steps.png", "env_steps",
                 f"{t.algo} on {task.name}")
    plot_q_vs_mc(run.path, f"{t.algo} on {task.name}")
    evals = [r for r in rows_all if "eval/success_rate" in r and r["phase"] == "online"]
    return {"env_steps": state.env_steps, "start_success": evals[0]["eval/success_rate"],
            "final_success": evals[-1]["eval/success_rate"], "eval_episodes": evals[-1]["eval/episodes"],
            "checkpoint": str(run.checkpoints / str(state.env_steps)), "updates": algo.critic_updates,
            "timing": timer.split(), "draining": dict(drain)}
