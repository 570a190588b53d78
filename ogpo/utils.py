"""Small helpers shared by the training entry points."""

from __future__ import annotations

import random
import signal
import threading

import numpy as np
import torch

from ogpo.envs.registry import Task


def seed_everything(seed: int, threads: int = 0) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if threads > 0:
        torch.set_num_threads(threads)


def task_metadata(task: Task) -> dict:
    """What a checkpoint records about its environment so loading can rebuild and check it."""
    return {"name": task.name, "suite": task.suite, "obs_dim": task.obs_dim, "act_dim": task.act_dim,
            "max_episode_steps": task.max_episode_steps, "reward": task.reward,
            "action_low": task.action_low, "action_high": task.action_high, "env_meta": task.env_meta,
            **({"frames": list(task.frame_shape), "frame_stack": task.frames.stack} if task.frames else {})}


def rng_state() -> tuple[dict, dict]:
    """The torch (CUDA), numpy and python RNG states, as (tensors, JSON) for a checkpoint."""
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        tensors["cuda"] = torch.cuda.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    return tensors, {"numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]], "python": [py_state[0], list(py_state[1]), py_state[2]]}


def set_rng_state(tensors: dict, meta: dict) -> None:
    torch.set_rng_state(tensors["torch"])
    if "cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["cuda"])
    name, keys, *rest = meta["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


def interrupt_on_sigterm() -> None:
    """Make SIGTERM unwind like Ctrl-C (KeyboardInterrupt) where no `StopSignals` loop is polling for it, so a
    stop during set-up or an evaluation still closes env workers and files instead of killing the process."""

    def interrupt(signum, frame) -> None:
        raise KeyboardInterrupt("SIGTERM")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, interrupt)


class StopSignals:
    """SIGTERM and SIGINT (cluster preemption, `ray cancel`, Ctrl-C) ask a long loop to stop at its next safe
    point: the first sets `requested` to the signal's name, which the loop polls; a second raises
    KeyboardInterrupt at once. Handlers are installed only in the main thread and restored on exit."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopping at once")
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
