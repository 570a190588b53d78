"""The online fine-tuning loop: act in chunks, store every env step, update after warm-up at the UTD ratio,
evaluate on a fixed cadence, checkpoint at episode boundaries, and resume exactly. Methods that warm-start their
critic offline (calql, wsrl, qc) first run `train/critic_pretrain.py` on the demonstrations, before the evaluation
at env step 0; the warm-up then collects with the (frozen) BC policy and leaves that critic as it is.

Checkpoints are taken when every training env sits at an episode boundary: at the checkpoint cadence the envs
stop starting new episodes, finish their current ones (their steps still count and still train), and the
checkpoint is written once all are idle. The environments then hold no state that the checkpoint lacks, so a
resumed run continues exactly as an uninterrupted one (same env seeds, RNG, buffer, optimisers, metric rows).
The budget is exact: the last chunk stops at `train.env_steps`, mid-episode where it falls, and the final
evaluation and checkpoint follow (a finished run is not resumed, so it needs no episode boundary).

`finetune` builds a `Trainer` (`Trainer.start` from a BC checkpoint, `Trainer.resume` from the run's own) and
runs it; `Trainer.loop` is the paper's Algorithm 1, each of its steps a method below it.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ogpo import Interrupted, OGPOError
from ogpo.algos import critic_pretrain_steps, method_spec, pretrains_critic_offline
from ogpo.algos.base import Method, NonFiniteLossError, load_state_groups, make_algorithm, state_groups
from ogpo.buffers import ReplayBuffer, with_success_bonus
from ogpo.config import RunConfig
from ogpo.data.demoset import DemoSet
from ogpo.encoders import frames_tensor
from ogpo.envs.registry import Task, task_from_metadata
from ogpo.envs.vector import ChunkSteps, VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.train import evaluate as evaluation
from ogpo.train.checkpoint import find_checkpoint, group_sha256, load_checkpoint, report_skipped, save_checkpoint
from ogpo.train.critic_pretrain import pretrain_critic
from ogpo.train.rundir import RunDir, plot_q_vs_mc, plot_success, write_q_vs_mc
from ogpo.train.timing import shares
from ogpo.utils import StopSignals, rng_state, seed_everything, set_rng_state, task_metadata
from ogpo.video import VideoRequest, prepare_rendering


@dataclass
class LoopState:
    """The loop's counters and cadences; a checkpoint records them (`meta.json` "loop") and a resume restores them."""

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
    """Training episodes ended since the last training-metric row: count, successes, summed return."""


@dataclass
class MetricWindow:
    """What one training-metric row averages: each update metric over the updates that reported it since the last
    row (actor metrics come every `actor_update_every` updates, DPPO's once per rollout), and the env steps and
    the timer's split since then (each row's share of the wall time per phase; the run's totals are the timer's)."""

    split: dict[str, float]
    steps: int = 0
    sums: dict[str, torch.Tensor | float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add(self, metrics: dict[str, torch.Tensor | float]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums[key] + value
            self.counts[key] += 1

    def means(self) -> dict[str, torch.Tensor | float]:
        return {key: value / self.counts[key] for key, value in self.sums.items()}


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


def acting_policy_name(algo: Method) -> str:
    """The checkpoint group `ogpo eval` rebuilds: the evaluated GCP, or the whole method."""
    evaluated = algo.evaluation_policy()
    if evaluated is algo:
        return "algorithm"
    return "policy" if evaluated is algo.policy else "policy_target"


def check_demos(cfg: RunConfig, task: Task, demos: DemoSet | None) -> None:
    """A new run has the demonstrations it needs, of the task's sizes: for the method's offline critic pretraining
    (calql, wsrl, qc) and for `train.demos_in_buffer`."""
    t = cfg.train
    if pretrains_critic_offline(cfg):
        if demos is None:
            raise OGPOError(f"{t.algo} pretrains its critic offline on the demonstrations, but none were given (pass "
                            f"--demos; default: the BC run's own demonstration file)")
        demos.check_matches(task.obs_dim, task.act_dim, task.name)
    if t.demos_in_buffer:
        if task.frames is not None:
            raise OGPOError(f"train.demos_in_buffer is not available for image tasks ({task.name}) yet: the replay "
                            "buffer takes their frames online only; fine-tune without it (the paper's setting)")
        if demos is None:
            raise OGPOError("train.demos_in_buffer is set but no demonstrations were given (pass --demos)")
        demos.check_matches(task.obs_dim, task.act_dim, task.name)


class Trainer:
    """One fine-tuning run: the method, its replay buffer, the training and evaluation envs and the loop's state.

    Set up by `start` (a new run from a BC checkpoint) or `resume` (a run from its own checkpoint); both build
    the same things in the same order, so a resumed run draws the random numbers an uninterrupted one does.
    `run` then fine-tunes to the budget: `loop` is the paper's Algorithm 1.
    """

    def __init__(self, cfg: RunConfig, run: RunDir, task: Task, normalizer: Normalizer, init_checkpoint: str | None, *,
                 bc_policy: dict | None = None, bc_steps: int | None = None, saved: tuple[dict, dict] | None = None,
                 demos: DemoSet | None = None):
        """A new run gets the BC start's network `bc_policy` (and its length `bc_steps`, QC's critic pretraining
        length) and `demos`; a resumed one the (meta, states) of its checkpoint as `saved`."""
        t = self.t = cfg.train
        self.cfg, self.run_dir, self.task, self.normalizer = cfg, run, task, normalizer
        self.fresh, self.bc_steps, self.demos = saved is None, bc_steps, demos
        self.device = torch.device(t.device)
        self.spec = method_spec(t.algo)
        with ExitStack() as resources:  # on a failed setup, closes what was opened so far
            resources.callback(run.close)
            seed_everything(t.seed, t.threads)
            policy = task_policy(task, cfg.policy)
            if bc_policy is not None:
                try:
                    policy.load_state_dict(bc_policy)
                except RuntimeError as err:
                    raise OGPOError(f"the BC checkpoint {init_checkpoint} holds a different network than policy "
                                    f"config {cfg.policy}; fine-tune with the checkpoint's own policy settings "
                                    f"({err})") from err
            self.algo: Method = make_algorithm(policy, cfg, self.device)
            self.timer = self.algo.timer  # where the wall time goes (train/timing.py)
            rows = t.num_envs + (1 if t.demos_in_buffer else 0)  # the demonstrations, if kept, are the last row
            self.replay = self.algo.make_replay(rows, t.buffer_capacity, task.obs_dim, task.act_dim, task.frame_shape)
            if t.video_every > 0:
                prepare_rendering(task)  # before this process imports the simulator and before env workers spawn
            with self.timer("setup"):
                self.envs = VecEnv(task, t.num_envs, t.seed, t.env_workers, t.env_fault_limit, t.env_fault_window)
            resources.callback(self.envs.close)
            self.state = LoopState(next_eval=0, next_checkpoint=t.checkpoint_every, next_log=t.log_every)
            if saved is not None:
                self.restore(*saved)
            elif t.demos_in_buffer:
                add_demos(self.replay, t.num_envs, demos, normalizer, self.device, t.success_bonus)
            self.meta = {"kind": "finetune", "config": cfg.to_dict(), "normalizer": normalizer.to_dict(),
                         "task": task_metadata(task), "init_checkpoint": init_checkpoint,
                         "acting_policy": acting_policy_name(self.algo)}
            """What every checkpoint's meta.json records besides the loop's state."""
            with self.timer("setup"):
                self.eval_envs = evaluation.make_eval_envs(
                    task, max(t.eval_episodes, t.endpoint_eval_episodes), t.eval_envs, t.seed + 1, t.env_workers,
                    t.env_fault_limit, t.env_fault_window, render=t.video_every > 0)
            resources.callback(self.eval_envs.close)
            self.resources = resources.pop_all()
        self.window = MetricWindow(split=self.timer.split())
        self.draining = False
        """Set between a due checkpoint (or a stop signal) and the episode boundaries of every env."""
        self.drain_steps = {"env_steps": 0, "idle_env_steps": 0}
        """Env steps taken while draining, and the slots that envs idle while draining left."""
        self.bar: tqdm | None = None

    # ------------------------------------------------------------------------------------------------ set up or resume

    @classmethod
    def start(cls, cfg: RunConfig, run_path: Path | str, init_checkpoint: Path | str | None,
              demos: DemoSet | None = None) -> Trainer:
        """A new run in `run_path` from the BC checkpoint `init_checkpoint` (its network, task and normalisation)."""
        if init_checkpoint is None:
            raise OGPOError("fine-tuning needs a BC checkpoint: pass --policy RUN_DIR (from `ogpo pretrain`) or "
                            "--resume")
        init_meta, init_states = load_checkpoint(init_checkpoint, groups=("policy",))
        if init_meta["kind"] == "bc-stopped":
            raise OGPOError(f"the BC run {init_checkpoint} was stopped before clip-BC finished (at BC step "
                            f"{init_meta['loop']['done']}); finish it with `ogpo pretrain --resume {init_checkpoint}`")
        if init_meta["task"]["name"] != cfg.train.task:
            raise OGPOError(f"the BC checkpoint {init_checkpoint} was trained on {init_meta['task']['name']!r}, "
                            f"not {cfg.train.task!r}; pass --task {init_meta['task']['name']} or a matching checkpoint")
        task = task_from_metadata(init_meta["task"])  # the BC data's environment (robomimic env_args) if recorded
        check_demos(cfg, task, demos)
        start = {"policy_sha256": group_sha256(init_checkpoint, "policy")}
        return cls(cfg, RunDir(run_path, cfg, start=start), task, Normalizer.from_dict(init_meta["normalizer"]),
                   str(Path(init_checkpoint).resolve()), bc_policy=init_states["policy"],
                   bc_steps=init_meta.get("bc_steps"), demos=demos)

    @classmethod
    def resume(cls, run_path: Path | str, checkpoint: str | None = None) -> Trainer:
        """The run in `run_path` again, under its own config, from its newest intact checkpoint (or the one named
        `checkpoint`); metric rows written after that checkpoint are dropped."""
        resolved = find_checkpoint(run_path, checkpoint)
        report_skipped(resolved, "resuming from")
        meta, states = load_checkpoint(run_path, resolved=resolved)
        task = task_from_metadata(meta["task"])
        run = RunDir.open_existing(run_path, purge_step=meta["loop"]["env_steps"])
        run.truncate_rows(meta["metric_rows"])
        return cls(run.cfg, run, task, Normalizer.from_dict(meta["normalizer"]), meta.get("init_checkpoint"),
                   saved=(meta, states))

    def restore(self, meta: dict, states: dict) -> None:
        """Put the method, replay buffer, envs, loop state and RNG back as the checkpoint recorded them."""
        load_state_groups(self.algo, states)
        self.replay.load_state_dict(states["buffer"])
        self.envs.load_state_dict(meta["envs"])
        self.state = LoopState(**meta["loop"])
        set_rng_state(states["rng"], meta["rng"])

    # ------------------------------------------------------------------------------------------------ the loop

    def run(self, progress: bool = True, stop_after_env_steps: int | None = None) -> dict:
        """Fine-tune to `train.env_steps` and return the run's summary. `stop_after_env_steps` simulates an
        interruption: the run stops after the first checkpoint from then on ({"interrupted_at": env step})."""
        try:
            if self.fresh:
                self.begin(progress)
            interrupted = self.loop(progress, stop_after_env_steps)
        finally:
            self.resources.close()
        return interrupted or self.summary()

    def begin(self, progress: bool) -> None:
        """A new run's start: the method's offline critic pretraining, then the evaluation of the BC start."""
        steps = critic_pretrain_steps(self.cfg)
        if steps != 0:  # -1: as long as the BC start trained (QC)
            pretrain_critic(self.algo, self.demos, self.normalizer, self.run_dir,
                            steps=(self.bc_steps or 0) if steps < 0 else steps, progress=progress)
        with self.timer("eval"):
            self.evaluate()  # the BC start, at env step 0
        self.state.next_eval = self.t.eval_every

    def loop(self, progress: bool, stop_after_env_steps: int | None) -> dict | None:
        """Algorithm 1: act a chunk in every env and store its steps; after the warm-up, update at the UTD ratio;
        log, evaluate and checkpoint on their cadences. A checkpoint first lets every env end its episode
        (`drain`): only there does a resumed run continue exactly. A stop signal checkpoints so, then raises."""
        t, state = self.t, self.state
        self.envs.start()
        with tqdm(total=t.env_steps, initial=min(state.env_steps, t.env_steps), desc=f"{t.algo} {self.task.name}",
                  disable=not progress, mininterval=2, unit="step") as self.bar, StopSignals() as stop:
            try:
                while not state.complete and state.env_steps < t.env_steps:
                    if stop.requested and not self.draining:  # SIGTERM / SIGINT: checkpoint at the next boundaries
                        self.drain()
                    if self.draining and self.envs.all_idle:
                        self.checkpoint_at_episode_boundaries(stop.requested)
                        if stop_after_env_steps is not None and state.env_steps >= stop_after_env_steps:
                            return {"interrupted_at": state.env_steps}
                        continue
                    steps = self.collect_chunk()
                    if state.env_steps >= t.warmup_env_steps:
                        self.update(steps)
                    self.on_cadence()
                if not state.complete:
                    self.finish()
            except NonFiniteLossError as err:
                raise self.with_where_to_resume(err) from err
        return None

    # ------------------------------------------------------------------------------------------------ its steps

    def collect_chunk(self) -> int:
        """Act with the method's rollout rule in every running env, step them one chunk (never past the budget:
        the last chunk stops at exactly `train.env_steps`), store its steps; returns how many env steps it took."""
        t, state, envs, timer = self.t, self.state, self.envs, self.timer
        with timer("act"), torch.no_grad():
            obs = self.normalizer.obs(envs.obs, self.device)  # [n, O]
            chunks = self.algo.act(obs, "sde", frames=frames_tensor(envs.frames, self.device))  # [n, D]
            actions = self.normalizer.actions_to_env(chunks)  # [n, H, A]
        if self.draining:  # env steps the idle envs of a draining loop do not take
            self.drain_steps["idle_env_steps"] += int((~envs.running).sum()) * self.algo.horizon
        with timer("sim"):
            chunk = envs.step_chunk(actions, max_steps=t.env_steps - state.env_steps)
        with timer("replay"):
            add_chunk(self.replay, chunk, self.normalizer, self.device, t.success_bonus)
            self.algo.observe(chunk, self.replay)
        steps = chunk.num_steps
        self.window.steps += steps
        self.drain_steps["env_steps"] += steps if self.draining else 0
        state.env_steps += steps
        self.bar.update(steps)
        for record in chunk.finished:
            state.episodes += 1
            state.window["episodes"] += 1
            state.window["successes"] += int(record.success)
            state.window["return"] += record.ret
        return steps

    def update(self, steps: int) -> None:
        """`train.utd` method updates per env step taken; the fraction left over carries to the next chunk."""
        state = self.state
        state.update_credit += steps * self.t.utd
        with self.timer("update"):
            while state.update_credit >= 1:
                state.update_credit -= 1
                self.window.add(self.algo.update(self.replay))

    def on_cadence(self) -> None:
        """After a chunk: a training-metric row, an evaluation, the start of a checkpoint's drain, each when due."""
        t, state = self.t, self.state
        if state.env_steps >= state.next_log:
            with self.timer("log"):
                self.log_training()
            state.next_log += t.log_every
        if state.env_steps >= state.next_eval:
            with self.timer("eval"):
                row = self.evaluate(final=state.env_steps >= t.env_steps)
            state.next_eval += t.eval_every
            self.bar.set_postfix(success=f"{row['eval/success_rate']:.2f}")
        if not self.draining and state.next_checkpoint <= state.env_steps < t.env_steps:
            self.drain()

    def drain(self) -> None:
        """Let the envs end their current episodes without starting new ones; the checkpoint follows."""
        self.envs.drain()
        self.draining = True

    def checkpoint_at_episode_boundaries(self, stop_signal: str | None) -> None:
        """Every env is idle: log, checkpoint, and go on (or, after a stop signal, raise `Interrupted`)."""
        state = self.state
        with self.timer("log"):
            self.log_training()
        if not stop_signal:  # the checkpoint records the cadence it resumes with
            state.next_checkpoint += self.t.checkpoint_every
        with self.timer("checkpoint"):
            self.checkpoint()
        if stop_signal:
            raise Interrupted(f"stopped by {stop_signal} at env step {state.env_steps}; checkpoint written: "
                              f"{self.run_dir.checkpoints / str(state.env_steps)}. Resume with `ogpo finetune "
                              f"--resume {self.run_dir.path}`")
        self.draining = False
        self.envs.start()

    def finish(self) -> None:
        """The budget is spent: the final evaluation (unless the cadence already made it), row and checkpoint."""
        state = self.state
        if state.last_eval_steps < self.t.env_steps:
            with self.timer("eval"):
                self.evaluate(final=True)
        with self.timer("log"):
            self.log_training()
        state.complete = True
        with self.timer("checkpoint"):
            self.checkpoint()

    def evaluate(self, final: bool = False) -> dict:
        """Evaluate the method's evaluation policy (`eval/*`, with the Q-vs-Monte-Carlo pairs where its critic
        scores action chunks) and, on its own cadence, its rollout acting rule (`eval_acting/*`); one metric row.
        The start and the final evaluation run `train.endpoint_eval_episodes` if set, and always the acting rule."""
        t, state, algo = self.t, self.state, self.algo
        probe = algo.value_probe()
        video = self.video_request()
        endpoint = final or state.env_steps == 0
        episodes = t.endpoint_eval_episodes if endpoint and t.endpoint_eval_episodes > 0 else t.eval_episodes
        tick = time.perf_counter()
        result = evaluation.evaluate(self.task, algo.evaluation_policy(), self.normalizer, episodes, t.eval_envs,
                                     t.seed + 1, t.eval_mode, self.device, self.eval_envs, probe, video, self.timer,
                                     "eval/online")
        result["time/eval_online_s"] = time.perf_counter() - tick
        if probe is not None:
            write_q_vs_mc(self.run_dir.path, state.env_steps, probe.pairs)
        if (t.eval_acting and algo.evaluation_policy() is not algo  # the rollout rule itself (e.g. best-of-N)
                and (final or state.env_steps >= state.next_acting_eval)):
            state.next_acting_eval = state.env_steps + t.eval_acting_every
            tick = time.perf_counter()
            acting = evaluation.evaluate_acting_rule(self.task, algo, self.normalizer, episodes, t.eval_envs,
                                                     t.seed + 1, self.device, self.eval_envs, timer=self.timer)
            result.update(evaluation.as_acting_metrics(acting), **{"time/eval_acting_s": time.perf_counter() - tick})
        state.last_eval_steps = state.env_steps
        return self.run_dir.log("online", state.env_steps, result, time_offset=state.time_s)

    def video_request(self) -> VideoRequest | None:
        """Film this evaluation's first episodes, every `train.video_every` env steps."""
        t, state = self.t, self.state
        if t.video_every <= 0 or state.env_steps < state.next_video:
            return None
        state.next_video = state.env_steps + t.video_every
        return VideoRequest(self.run_dir.path / "videos" / str(state.env_steps), t.video_episodes,
                            (self.run_dir.writer, "video/eval", state.env_steps))

    def log_training(self) -> None:
        """One training-metric row: the window's mean update metrics, throughput and time split, and episodes."""
        state, window = self.state, self.window
        values = window.means()
        now = self.timer.split()
        spent = {phase: s - window.split.get(phase, 0.0) for phase, s in now.items() if "/" not in phase}
        if window.steps and spent["wall"] > 0:
            values["time/env_steps_per_s"] = window.steps / spent["wall"]
            values.update({f"time/{phase}_fraction": f for phase, f in shares(spent).items()})
        episodes = state.window
        if episodes["episodes"]:
            values.update({"train/success_rate": episodes["successes"] / episodes["episodes"],
                           "train/return": episodes["return"] / episodes["episodes"]})
        values.update({"train/episodes": state.episodes, "train/updates": self.algo.critic_updates,
                       "train/success_buffer": self.replay.num_successful, "train/env_faults": self.envs.faults})
        self.run_dir.log("online", state.env_steps, values, time_offset=state.time_s)
        self.window = MetricWindow(split=now)
        state.window = {"episodes": 0, "successes": 0, "return": 0.0}

    def checkpoint(self) -> None:
        """Write everything a resume continues from: the method's groups, the replay buffer, the RNG, and in the
        metadata the loop's state, the envs' episode counters and how many metric rows the run has."""
        rng_tensors, rng_meta = rng_state()
        groups = {**state_groups(self.algo), "buffer": self.replay.state_dict(), "rng": rng_tensors}
        loop = {**asdict(self.state), "time_s": self.state.time_s + self.run_dir.elapsed()}  # summed over resumed segments
        save_checkpoint(self.run_dir.checkpoints, str(self.state.env_steps), groups,
                        {**self.meta, "loop": loop, "envs": self.envs.state_dict(), "rng": rng_meta,
                         "metric_rows": self.run_dir.num_rows}, keep=self.t.keep_checkpoints)

    # ------------------------------------------------------------------------------------------------ the end

    def with_where_to_resume(self, err: NonFiniteLossError) -> NonFiniteLossError:
        latest = self.run_dir.checkpoints / "latest"
        where = f"last checkpoint: {self.run_dir.checkpoints / latest.read_text()}" if latest.exists() else "no checkpoint yet"
        return NonFiniteLossError(f"{err} (at env step {self.state.env_steps}; {where}; resume with "
                                  f"`ogpo finetune --resume {self.run_dir.path}`)")

    def summary(self) -> dict:
        """After the run: its success plot and Q-vs-Monte-Carlo plot, and what `finetune` returns."""
        rows = self.run_dir.rows()
        title = f"{self.t.algo} on {self.task.name}"
        plot_success([r for r in rows if r["phase"] == "online"], self.run_dir.path / "success_vs_env_steps.png",
                     "env_steps", title)
        plot_q_vs_mc(self.run_dir.path, title)
        evals = [r for r in rows if "eval/success_rate" in r and r["phase"] == "online"]
        return {"env_steps": self.state.env_steps, "start_success": evals[0]["eval/success_rate"],
                "final_success": evals[-1]["eval/success_rate"], "eval_episodes": evals[-1]["eval/episodes"],
                "checkpoint": str(self.run_dir.checkpoints / str(self.state.env_steps)),
                "updates": self.algo.critic_updates, "timing": self.timer.split(), "draining": dict(self.drain_steps)}


def finetune(cfg: RunConfig, run_path: Path | str, init_checkpoint: Path | str | None = None, resume: bool = False,
             demos: DemoSet | None = None, progress: bool = True, stop_after_env_steps: int | None = None,
             checkpoint: str | None = None) -> dict:
    """Fine-tune from a BC checkpoint (or resume `run_path` from its newest intact checkpoint, or from the one
    named `checkpoint`). `stop_after_env_steps` simulates an interruption."""
    trainer = Trainer.resume(run_path, checkpoint) if resume else Trainer.start(cfg, run_path, init_checkpoint, demos)
    return trainer.run(progress, stop_after_env_steps)
