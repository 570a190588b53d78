"""Several environments of one task stepped in lockstep, executing action chunks open-loop.

Env steps are counted exactly: an env whose episode ends inside a chunk drops the rest of that chunk, is reset
(if its episode budget allows) and waits for the next chunk.

The envs live in this process or, for slow simulators (`Task.env_workers`), are split over worker processes
that each run their share of a chunk in parallel. Either way a worker only executes commands (reset with a
seed, run a chunk); all episode bookkeeping stays here, so results do not depend on how envs are placed.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ogpo import OGPOError
from ogpo.envs.registry import Task, episode_seed


@dataclass
class EpisodeRecord:
    env_index: int
    episode_index: int
    success: bool
    ret: float
    length: int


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

    @property
    def num_steps(self) -> int:
        return int(self.stepped.sum())


def _execute(env, command: tuple) -> tuple:
    """Run one command on one env: `("reset", seed)` -> obs; `("chunk", actions [h, A], steps_left)` -> per-step
    (next_obs [h', O], rewards, terminated, truncated, success), stopping at the episode's end or step limit."""
    if command[0] == "reset":
        return env.reset(seed=command[1])[0]
    _, actions, steps_left = command
    steps = []
    for action in actions[:steps_left]:
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps.append((next_obs, float(reward), bool(terminated), bool(truncated), bool(info.get("success", False))))
        if terminated or truncated:
            break
    return tuple(np.asarray(column) for column in zip(*steps))


class _LocalEnvs:
    """Envs in this process; `submit` runs the commands at once."""

    def __init__(self, make_env: Callable, num_envs: int):
        self.envs = [make_env() for _ in range(num_envs)]
        self._results: list = []

    def submit(self, commands: dict[int, tuple]) -> None:
        self._results = [(i, _execute(self.envs[i], c)) for i, c in commands.items()]

    def results(self) -> list[tuple[int, tuple]]:
        return self._results

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _worker_main(connection, make_env: Callable, num_envs: int) -> None:
    # Workers stay single-threaded: they share the machine's cores with each other and with the learner.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = "1"
    try:
        envs = [make_env() for _ in range(num_envs)]
        connection.send(("ready", None))
    except Exception as error:  # noqa: BLE001  (reported to the parent, which raises it with context)
        connection.send(("error", repr(error)))
        return
    while True:
        commands = connection.recv()
        if commands is None:
            break
        try:
            connection.send(("ok", [(i, _execute(envs[i], c)) for i, c in commands.items()]))
        except Exception as error:  # noqa: BLE001
            connection.send(("error", repr(error)))
    for env in envs:
        env.close()


class _WorkerEnvs:
    """Envs in one worker process; `submit` sends the commands and returns at once, `results` waits for them."""

    def __init__(self, make_env: Callable, num_envs: int, context):
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_worker_main, args=(child, make_env, num_envs), daemon=True)
        self.process.start()
        child.close()

    def _receive(self):
        try:
            status, payload = self.connection.recv()
        except EOFError:
            raise OGPOError(f"env worker process {self.process.pid} died (exit code {self.process.exitcode}); "
                            "rerun with `--train.env_workers 0` to step the envs in this process and see the error")
        if status == "error":
            raise OGPOError(f"env worker process {self.process.pid} failed: {payload}")
        return payload

    def wait_ready(self) -> None:
        self._receive()

    def submit(self, commands: dict[int, tuple]) -> None:
        self.connection.send(commands)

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
    def __init__(self, task: Task, num_envs: int, seed: int, workers: int = -1):
        """`workers`: -1 auto (`default_env_workers`), 0 all envs in this process, N > 0 that many processes."""
        self.task, self.num_envs, self.seed = task, num_envs, seed
        workers = default_env_workers(task, num_envs) if workers < 0 else min(workers, num_envs)
        if workers == 0:
            self._groups = [_LocalEnvs(task.make_env, num_envs)]
            self._members = [list(range(num_envs))]
        else:
            # spawn, not fork: the parent has torch (and its thread pools) loaded, which fork does not survive.
            context = multiprocessing.get_context("spawn")
            self._members = [m.tolist() for m in np.array_split(np.arange(num_envs), workers)]
            self._groups = [_WorkerEnvs(task.make_env, len(m), context) for m in self._members]
            for group in self._groups:
                group.wait_ready()
        self._slots = [(g, local) for g, m in enumerate(self._members) for local in range(len(m))]  # by env index
        self.num_workers = workers
        self.obs = np.zeros((num_envs, task.obs_dim), dtype=np.float32)
        self.running = np.zeros(num_envs, dtype=bool)
        self.episodes_started = np.zeros(num_envs, dtype=np.int64)
        self.budget = np.zeros(num_envs, dtype=np.float64)  # episodes each env may still start
        self._elapsed = np.zeros(num_envs, dtype=np.int64)
        self._return = np.zeros(num_envs, dtype=np.float64)
        self._success = np.zeros(num_envs, dtype=bool)

    def _run(self, commands: dict[int, tuple]) -> dict[int, tuple]:
        """Execute per-env commands on every group in parallel; returns results by env index."""
        per_group: list[dict[int, tuple]] = [{} for _ in self._groups]
        for env_index, command in commands.items():
            group, local = self._slots[env_index]
            per_group[group][local] = command
        busy = [g for g, group_commands in enumerate(per_group) if group_commands]
        for g in busy:
            self._groups[g].submit(per_group[g])
        return {self._members[g][local]: result for g in busy for local, result in self._groups[g].results()}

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

    def _reset(self, indices: np.ndarray) -> None:
        """Reset the given idle envs that still have episode budget; the others stay idle."""
        self.running[indices] = False
        indices = [int(i) for i in indices if self.budget[i] >= 1]
        seeds = {i: ("reset", episode_seed(self.seed, i, int(self.episodes_started[i]))) for i in indices}
        for i, obs in self._run(seeds).items():
            self.budget[i] -= 1
            self.episodes_started[i] += 1
            self.obs[i] = obs
            self.running[i] = True
            self._elapsed[i], self._return[i], self._success[i] = 0, 0.0, False

    def step_chunk(self, actions: np.ndarray) -> ChunkSteps:
        """Execute `actions: [n, H, A]` (env units) open-loop in every running env."""
        n, horizon, _ = actions.shape
        obs_dim = self.task.obs_dim
        out = ChunkSteps(
            obs=np.zeros((horizon, n, obs_dim), np.float32), actions=np.zeros((horizon, n, actions.shape[2]), np.float32),
            rewards=np.zeros((horizon, n), np.float32), terminated=np.zeros((horizon, n), bool),
            truncated=np.zeros((horizon, n), bool), next_obs=np.zeros((horizon, n, obs_dim), np.float32),
            stepped=np.zeros((horizon, n), bool), success=np.zeros((horizon, n), bool), finished=[],
        )
        running = np.flatnonzero(self.running)
        limit = self.task.max_episode_steps
        results = self._run({int(i): ("chunk", actions[i], int(limit - self._elapsed[i])) for i in running})
        ended = []
        for i, (next_obs, rewards, terminated, truncated, success) in results.items():
            h = len(rewards)
            elapsed = self._elapsed[i] + np.arange(1, h + 1)
            truncated = (truncated | (elapsed >= limit)) & ~terminated
            reached = self._success[i] | np.logical_or.accumulate(success)
            before = np.concatenate([self.obs[i][None], next_obs[:-1]])
            out.obs[:h, i], out.actions[:h, i], out.rewards[:h, i] = before, actions[i, :h], rewards
            out.terminated[:h, i], out.truncated[:h, i] = terminated, truncated
            out.next_obs[:h, i], out.stepped[:h, i], out.success[:h, i] = next_obs, True, reached
            self.obs[i] = next_obs[-1]
            self._elapsed[i] += h
            self._return[i] += float(rewards.sum(dtype=np.float64))
            self._success[i] = reached[-1]
            if terminated[-1] or truncated[-1]:
                out.finished.append(EpisodeRecord(
                    i, int(self.episodes_started[i]) - 1, bool(self._success[i]), float(self._return[i]),
                    int(self._elapsed[i]),
                ))
                ended.append(i)
        self._reset(np.asarray(ended, dtype=np.int64))
        return out

    def state_dict(self) -> dict:
        return {"episodes_started": self.episodes_started.tolist()}

    def load_state_dict(self, state: dict) -> None:
        self.episodes_started = np.asarray(state["episodes_started"], dtype=np.int64)

    def close(self) -> None:
        for group in self._groups:
            group.close()
