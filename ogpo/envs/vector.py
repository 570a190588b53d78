"""Several environments of one task stepped in lockstep, executing action chunks open-loop.

Env steps are counted exactly: an env whose episode ends inside a chunk drops the rest of that chunk, is reset
(if its episode budget allows) and waits for the next chunk.

The envs live in this process or, for slow simulators (`Task.env_workers`), are split over worker processes
that each run their share of a chunk in parallel. Either way a worker only executes commands (reset with a
seed, run a chunk, rebuild an env); all episode bookkeeping stays here, so results do not depend on how envs are
placed.

Simulator faults end only the episode they happen in. A step that raises (MuJoCo/dm_control `PhysicsError`, a
robosuite error) or returns a non-finite observation or reward is not recorded; the episode ends at its last good
step as a failed, truncated episode (`EpisodeRecord.fault`, `ChunkSteps.faulted`), the env is rebuilt, and the
next episode starts as usual. A worker process that dies is restarted, and every episode it held ends the same
way. More than `fault_limit` faults among the last `fault_window` episodes (and failed resets) stop the run with
an error, since a simulator that keeps faulting is a bug to fix, not noise to train through.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ogpo import OGPOError
from ogpo.envs.frames import stacked_env
from ogpo.envs.registry import Task, episode_seed


@dataclass
class EpisodeRecord:
    env_index: int
    episode_index: int
    success: bool
    ret: float
    length: int
    fault: str | None = None
    """The simulator fault that ended the episode (then it counts as failed), or None."""
    score: float | None = None
    """The best `info["score"]` of the episode's steps, for tasks that report one (Push-T: coverage), else None."""
    frames: list | None = field(default=None, repr=False, compare=False)
    """Rendered frames [H, W, 3] uint8, from the reset on, if `VecEnv.film_episodes` chose this episode."""


@dataclass
class ChunkSteps:
    """Per-step arrays of one executed chunk, `[H, n, ...]`; `stepped[j, i]` says env i really took step j."""

    obs: np.ndarray  # [H, n, O]
    actions: np.ndarray  # [H, n, A]
    rewards: np.ndarray  # [H, n]
    terminated: np.ndarray  # [H, n]
    truncated: np.ndarray  # [H, n]
    next_obs: np.ndarray  # [H, n, O]
    stepped: np.ndarray  # [H, n] bool
    success: np.ndarray  # [H, n] bool, the episode has reached success at or before this step
    finished: list[EpisodeRecord]
    faulted: list[int] = field(default_factory=list)
    """Envs whose episode a simulator fault ended in this chunk: its last good step (possibly stored with an
    earlier chunk) is the episode's end (`ReplayBuffer.close_episodes`)."""
    images: np.ndarray | None = None  # [H, n, V, Hi, Wi, 3] uint8 frames of obs (image tasks), else None
    next_images: np.ndarray | None = None  # [H, n, V, Hi, Wi, 3] uint8 frames of next_obs

    @property
    def num_steps(self) -> int:
        return int(self.stepped.sum())


def _fault(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


def _finite(*values) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=np.float64))) for v in values)


def _observed_frames(env) -> np.ndarray | None:
    """The uint8 frames [V, H, W, 3] of the env's current state for image tasks (`observation_frames()`), else None."""
    frames = getattr(env, "observation_frames", None)
    return None if frames is None else frames()


def _execute(env, command: tuple) -> tuple:
    """Run one command on one env; returns `(payload, fault)`, where `fault` describes a simulator fault (or is
    None). `("reset", seed, film)` -> (obs, frame, frames); `("chunk", actions [h, A], steps_left, film)` -> the
    steps taken, as tuples (next_obs, reward, terminated, truncated, success, score, frame, frames), stopping at the
    episode's end, its step limit or a fault, whose step is not returned. `frame` is `env.render()` with `film`,
    else None; `frames` the observed camera frames of image tasks (`_observed_frames`). ogpo's own errors (a
    misconfigured env) are not faults and propagate."""
    try:
        if command[0] == "reset":
            _, seed, film = command
            obs = env.reset(seed=seed)[0]
            if not _finite(obs):
                return None, "non-finite observation after reset"
            return (obs, env.render() if film else None, _observed_frames(env)), None
        _, actions, steps_left, film = command
        steps = []
        for action in actions[:steps_left]:
            try:
                next_obs, reward, terminated, truncated, info = env.step(action)
            except OGPOError:
                raise
            except Exception as error:  # noqa: BLE001  (any simulator error ends only this episode)
                return steps, _fault(error)
            if not _finite(next_obs, reward):
                return steps, "non-finite observation or reward"
            steps.append((next_obs, float(reward), bool(terminated), bool(truncated), bool(info.get("success", False)),
                          info.get("score"), env.render() if film else None, _observed_frames(env)))
            if terminated or truncated:
                break
        return steps, None
    except OGPOError:
        raise
    except Exception as error:  # noqa: BLE001
        return None, _fault(error)


def _run_commands(envs: list, make_env: Callable, commands: dict[int, tuple]) -> list[tuple[int, tuple]]:
    """Execute commands on a group's envs; `("rebuild",)` replaces an env (after a fault) by a fresh one."""
    results = []
    for i, command in commands.items():
        if command[0] == "rebuild":
            try:
                envs[i].close()
            except Exception:  # noqa: BLE001  (a faulted simulator may not close cleanly; it is dropped anyway)
                pass
            envs[i] = make_env()
            results.append((i, (None, None)))
        else:
            results.append((i, _execute(envs[i], command)))
    return results


class WorkerDied(Exception):
    """An env worker process exited; `VecEnv` restarts it and ends the episodes it held."""


class _LocalEnvs:
    """Envs in this process; `submit` runs the commands at once."""

    def __init__(self, make_env: Callable, num_envs: int):
        self.make_env = make_env
        self.envs = [make_env() for _ in range(num_envs)]
        self._results: list = []

    def submit(self, commands: dict[int, tuple]) -> None:
        self._results = _run_commands(self.envs, self.make_env, commands)

    def results(self) -> list[tuple[int, tuple]]:
        return self._results

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _worker_main(connection, make_env: Callable, num_envs: int) -> None:
    # Workers stay single-threaded: they share the machine's cores with each other and with the learner.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = "1"
    # A terminal's Ctrl-C reaches the whole process group: the learner decides when to stop, and needs its workers
    # to step every env to an episode boundary before its checkpoint. (SIGTERM stays fatal: multiprocessing ends
    # daemon workers with it at exit.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        envs = [make_env() for _ in range(num_envs)]
    except Exception as error:  # noqa: BLE001  (reported to the parent, which raises it with context)
        _reply(connection, ("error", repr(error)))
        return
    running = _reply(connection, ("ready", None))
    while running:
        try:
            commands = connection.recv()
        except (EOFError, ConnectionError):  # the learner is gone
            break
        if commands is None:
            break
        try:
            reply = ("ok", _run_commands(envs, make_env, commands))
        except Exception as error:  # noqa: BLE001  (ogpo's own errors: raised again in the parent)
            reply = ("error", repr(error))
        running = _reply(connection, reply)
    for env in envs:
        env.close()


def _reply(connection, message: tuple) -> bool:
    """Send `message` to the learner; False if it is gone (killed, or stopped while this worker was starting), which
    leaves nothing to report to: the worker then exits without a traceback."""
    try:
        connection.send(message)
    except (ConnectionError, EOFError):
        return False
    return True


class _WorkerEnvs:
    """Envs in one worker process; `submit` sends the commands and returns at once, `results` waits for them."""

    def __init__(self, make_env: Callable, num_envs: int, context):
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, make_env, num_envs), daemon=True)
        self.process.start()
        child.close()
        self._sent = True

    def _receive(self):
        try:
            if not self._sent:
                raise EOFError
            status, payload = self.connection.recv()
        except (EOFError, ConnectionError):
            self.process.join(timeout=5)
            raise WorkerDied(f"env worker process {self.process.pid} died (exit code {self.process.exitcode})")
        if status == "error":
            raise OGPOError(f"env worker process {self.process.pid} failed: {payload}")
        return payload

    def wait_ready(self) -> None:
        self._receive()

    def submit(self, commands: dict[int, tuple]) -> None:
        try:
            self.connection.send(commands)
            self._sent = True
        except (BrokenPipeError, ConnectionError, OSError):  # it died since the last command
            self._sent = False

    def results(self) -> list[tuple[int, tuple]]:
        return self._receive()

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.connection.send(None)
            except (BrokenPipeError, OSError):
                pass
            self.process.join(timeout=10)
            if self.process.is_alive():
                self.process.terminate()


def default_env_workers(task: Task, num_envs: int) -> int:
    """Worker processes `env_workers=-1` means: one per core (up to one per env) where the task gains from
    them, else none (for cheap simulators the inter-process traffic costs more than it saves)."""
    if not task.env_workers or num_envs < 2:
        return 0
    return min(num_envs, len(os.sched_getaffinity(0)))


class VecEnv:
    def __init__(self, task: Task, num_envs: int, seed: int, workers: int = -1, fault_limit: int = 10,
                 fault_window: int = 100, render: bool = False):
        """`workers`: -1 auto (`default_env_workers`), 0 all envs in this process, N > 0 that many processes.
        More than `fault_limit` simulator faults among the last `fault_window` episodes raise an OGPOError.
        `render` builds the task's render envs, which can film episodes (`film_episodes`)."""
        self.task, self.num_envs, self.seed = task, num_envs, seed
        if render and task.make_render_env is None:
            raise OGPOError(f"task {task.name!r} cannot render (its Task has no make_render_env); videos are "
                            "available for the robomimic, OGBench, Kitchen, Adroit, Push-T and toy tasks")
        self._make_env, self.renders = (task.make_render_env if render else task.make_env), render
        if task.frames is not None:  # an image task draws every observation: choose the GL backend before workers start
            from ogpo.video import prepare_rendering

            prepare_rendering(task)
            if task.frames.stack > 1:
                self._make_env = functools.partial(stacked_env, self._make_env, task.frames.stack)
        workers = default_env_workers(task, num_envs) if workers < 0 else min(workers, num_envs)
        if workers == 0:
            self._groups = [_LocalEnvs(self._make_env, num_envs)]
            self._members = [list(range(num_envs))]
        else:
            # spawn, not fork: the parent has torch (and its thread pools) loaded, which fork does not survive.
            self._context = multiprocessing.get_context("spawn")
            self._members = [m.tolist() for m in np.array_split(np.arange(num_envs), workers)]
            self._groups = [self._start_worker(len(m)) for m in self._members]
        self._slots = [(g, local) for g, m in enumerate(self._members) for local in range(len(m))]  # by env index
        self.num_workers = workers
        self.obs = np.zeros((num_envs, task.obs_dim), dtype=np.float32)
        self.frames = None if task.frame_shape is None else np.zeros((num_envs, *task.frame_shape), np.uint8)
        """Image tasks: the frames [n, V, Hi, Wi, 3] of `obs`."""
        self.running = np.zeros(num_envs, dtype=bool)
        self.episodes_started = np.zeros(num_envs, dtype=np.int64)
        self.budget = np.zeros(num_envs, dtype=np.float64)  # episodes each env may still start
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._return = np.zeros(num_envs, dtype=np.float64)
        self._success = np.zeros(num_envs, dtype=bool)
        self._score = np.full(num_envs, np.nan)  # best info["score"] so far; NaN: the task reports none
        self.faults = 0
        """Simulator faults so far (episodes they ended and failed resets); `train/env_faults`."""
        self.fault_limit = fault_limit
        self._recent: deque[bool] = deque(maxlen=fault_window)  # per finished episode / failed reset: a fault?
        self._lost: dict[int, str] = {}  # running envs whose episode a worker restart ended, with why
        self.film_episodes = 0
        """Render the first this many episodes (numbered episode * num_envs + env since `rewind`), with render=True."""
        self._frames: dict[int, list] = {}  # frames of the filmed running episodes, by env

    def _start_worker(self, num_envs: int) -> _WorkerEnvs:
        group = _WorkerEnvs(self._make_env, num_envs, self._context)
        try:
            group.wait_ready()
        except WorkerDied as died:
            raise OGPOError(f"{died} while building {self.task.name} envs; rerun with `--train.env_workers 0` to "
                            "build them in this process and see the error") from None
        return group

    def _run(self, commands: dict[int, tuple]) -> dict[int, tuple]:
        """Execute per-env commands on every group in parallel; returns `(payload, fault)` by env index. A worker
        that died is restarted: its commanded envs get a fault, its other running envs go to `_lost`."""
        per_group: list[dict[int, tuple]] = [{} for _ in self._groups]
        for env_index, command in commands.items():
            group, local = self._slots[env_index]
            per_group[group][local] = command
        busy = [g for g, group_commands in enumerate(per_group) if group_commands]
        for g in busy:
            self._groups[g].submit(per_group[g])
        results = {}
        for g in busy:
            try:
                group_results = self._groups[g].results()
            except WorkerDied as died:
                self._groups[g].close()
                self._groups[g] = self._start_worker(len(self._members[g]))
                group_results = [(local, (None, str(died))) for local in per_group[g]]
                for env in self._members[g]:
                    if self.running[env] and env not in commands:
                        self.running[env] = False
                        self._lost[env] = str(died)
            results.update({self._members[g][local]: result for local, result in group_results})
        return results

    def start(self, episodes_per_env: float | np.ndarray = np.inf) -> np.ndarray:
        """Give every env an episode budget and reset the idle ones; returns current observations [n, O]."""
        self.budget = np.broadcast_to(np.asarray(episodes_per_env, dtype=np.float64), (self.num_envs,)).copy()
        self._reset(np.flatnonzero(~self.running))
        return self.obs

    def rewind(self) -> None:
        """Replay the same reset seeds from each env's first episode on (evaluations reuse their initial states)."""
        self.episodes_started[:] = 0

    def drain(self) -> None:
        """Let running episodes finish but start no new ones (used before checkpoints)."""
        self.budget[:] = 0

    @property
    def all_idle(self) -> bool:
        return not self.running.any()

    def _count(self, fault: str | None) -> None:
        """Record an episode's end (or a failed reset) in the fault window; too many faults stop the run."""
        self._recent.append(fault is not None)
        if fault is None:
            return
        self.faults += 1
        recent = sum(self._recent)
        if recent > self.fault_limit:
            raise OGPOError(
                f"{recent} simulator faults in the last {len(self._recent)} episodes of {self.task.name} (more than "
                f"train.env_fault_limit={self.fault_limit}); the last: {fault}. A simulator that keeps faulting needs "
                "fixing (actions out of range, a bad model file, versions); checkpoints written so far are intact")

    def _reset(self, indices: np.ndarray, attempts: int = 3) -> None:
        """Reset the given idle envs that still have episode budget (the others stay idle). A reset that faults is
        retried on a rebuilt env, the same seed, up to `attempts` times."""
        self.running[indices] = False
        pending = [int(i) for i in indices if self.budget[i] >= 1]
        for _ in range(attempts):
            seeds = {i: ("reset", episode_seed(self.seed, i, int(self.episodes_started[i])),
                         self.renders and int(self.episodes_started[i]) * self.num_envs + i < self.film_episodes)
                     for i in pending}
            failed = {}
            for i, (payload, fault) in self._run(seeds).items():
                if fault is not None:
                    failed[i] = fault
                    continue
                obs, frame, observed = payload
                if frame is not None:
                    self._frames[i] = [frame]
                if self.frames is not None:
                    self.frames[i] = self._checked_frames(observed)
                self.budget[i] -= 1
                self.episodes_started[i] += 1
                self.obs[i] = obs
                self.running[i] = True
                self._elapsed[i], self._return[i], self._success[i], self._score[i] = 0, 0.0, False, np.nan
            for fault in failed.values():
                self._count(fault)
            if not failed:
                return
            self._run({i: ("rebuild",) for i in failed})
            pending = list(failed)
        raise OGPOError(f"env {pending[0]} of {self.task.name} failed to reset {attempts} times in a row (last: "
                        f"{failed[pending[0]]}); the simulator cannot start an episode")

    def _end(self, out: ChunkSteps, i: int, fault: str | None) -> None:
        out.finished.append(EpisodeRecord(
            i, int(self.episodes_started[i]) - 1, bool(self._success[i]) and fault is None, float(self._return[i]),
            int(self._elapsed[i]), fault, score=None if np.isnan(self._score[i]) else float(self._score[i]),
            frames=self._frames.pop(i, None),
        ))
        if fault is not None:
            out.faulted.append(i)
        self._count(fault)

    def step_chunk(self, actions: np.ndarray, max_steps: int | None = None) -> ChunkSteps:
        """Execute `actions: [n, H, A]` (env units) open-loop in every running env; with `max_steps`, at most that
        many env steps in all: the running envs in index order take their whole chunks while the allowance lasts,
        the next one takes the rest, and those after it do not step (they stay mid-episode)."""
        n, horizon, _ = actions.shape
        obs_dim = self.task.obs_dim
        out = ChunkSteps(
            obs=np.zeros((horizon, n, obs_dim), np.float32), actions=np.zeros((horizon, n, actions.shape[2]), np.float32),
            rewards=np.zeros((horizon, n), np.float32), terminated=np.zeros((horizon, n), bool),
            truncated=np.zeros((horizon, n), bool), next_obs=np.zeros((horizon, n, obs_dim), np.float32),
            stepped=np.zeros((horizon, n), bool), success=np.zeros((horizon, n), bool), finished=[],
        )
        if self.frames is not None:
            out.images = np.zeros((horizon, *self.frames.shape), np.uint8)
            out.next_images = np.zeros((horizon, *self.frames.shape), np.uint8)
        running = np.flatnonzero(self.running)
        limit = self.task.max_episode_steps
        allowance = np.full(len(running), horizon)
        if max_steps is not None:  # whole chunks first: an env's steps_left caps it below its allowance anyway
            allowance = np.clip(max_steps - horizon * np.arange(len(running)), 0, horizon)
        results = self._run({int(i): ("chunk", actions[i], int(min(limit - self._elapsed[i], allow)), int(i) in self._frames)
                             for i, allow in zip(running, allowance) if allow > 0})
        ended, faulted = [], self._end_lost(out)
        for i, (steps, fault) in results.items():
            h = len(steps or ())
            if h:
                next_obs, rewards, terminated, truncated, success, scores, frames, observed = zip(*steps)
                next_obs, rewards, terminated, truncated, success = map(np.asarray, (next_obs, rewards, terminated,
                                                                                    truncated, success))
                if i in self._frames:
                    self._frames[i] += frames
                elapsed = self._elapsed[i] + np.arange(1, h + 1)
                truncated = truncated | (elapsed >= limit)
                truncated[-1] |= fault is not None  # a fault ends the episode at its last good step
                truncated &= ~terminated
                reached = (self._success[i] | np.logical_or.accumulate(success)) & (fault is None)
                before = np.concatenate([self.obs[i][None], next_obs[:-1]])
                out.obs[:h, i], out.actions[:h, i], out.rewards[:h, i] = before, actions[i, :h], rewards
                out.terminated[:h, i], out.truncated[:h, i] = terminated, truncated
                out.next_obs[:h, i], out.stepped[:h, i], out.success[:h, i] = next_obs, True, reached
                self.obs[i] = next_obs[-1]
                if self.frames is not None:
                    observed = np.stack([self._checked_frames(f) for f in observed])  # [h, V, Hi, Wi, 3]
                    out.images[:h, i] = np.concatenate([self.frames[i][None], observed[:-1]])
                    out.next_images[:h, i] = observed
                    self.frames[i] = observed[-1]
                self._elapsed[i] += h
                self._return[i] += float(rewards.sum(dtype=np.float64))
                self._success[i] = reached[-1]
                if scores[0] is not None:
                    self._score[i] = np.fmax(self._score[i], max(scores))
            if fault is not None:
                self._end(out, i, fault)
                faulted.append(i)
            elif h and (terminated[-1] or truncated[-1]):
                self._end(out, i, None)
                ended.append(i)
        if faulted:
            self._run({i: ("rebuild",) for i in faulted})
        ended += faulted
        while ended:  # a worker that dies while resetting also ends the episodes of its other envs
            self._reset(np.asarray(ended, dtype=np.int64))
            ended = self._end_lost(out)
        return out

    def _checked_frames(self, frames: np.ndarray | None) -> np.ndarray:
        shape = self.task.frame_shape
        if frames is None or frames.shape != tuple(shape) or frames.dtype != np.uint8:
            got = "none (its env has no observation_frames())" if frames is None else f"{frames.dtype} {frames.shape}"
            raise OGPOError(f"task {self.task.name!r} observes uint8 frames of shape {tuple(shape)}, but its env "
                            f"returned {got}; make the env's observation_frames() match Task.frame_shape")
        return frames

    def _end_lost(self, out: ChunkSteps) -> list[int]:
        """End the episodes a worker restart lost; returns their envs (to reset)."""
        lost, self._lost = self._lost, {}
        for i, fault in lost.items():
            self._end(out, i, fault)
        return list(lost)

    def state_dict(self) -> dict:
        return {"episodes_started": self.episodes_started.tolist(), "faults": self.faults,
                "recent_faults": list(self._recent)}

    def load_state_dict(self, state: dict) -> None:
        self.episodes_started = np.asarray(state["episodes_started"], dtype=np.int64)
        self.faults = int(state.get("faults", 0))
        self._recent.extend(bool(f) for f in state.get("recent_faults", ()))

    def close(self) -> None:
        for group in self._groups:
            group.close()
