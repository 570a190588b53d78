"""The Q-vs-Monte-Carlo diagnostic (the authors' plot_q_vs_mc): the target critic's value of every decision an
evaluation executes, paired after its episode with the return actually collected from that decision on.

A method builds its probe (`Method.value_probe`): what its critic scores (an action chunk; DSRL's noise critic, the
noise it drew) and how its critic's reward reads a chunk (per step, or per chunk as DSRL's `dsrl.chunk_reward`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from torch import Tensor


def discounted_returns_to_go(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_{k >= t} gamma^(k-t) r_k for one episode's rewards [T] (no bootstrap past its end)."""
    returns = np.zeros(len(rewards) + 1)
    for t in range(len(rewards) - 1, -1, -1):
        returns[t] = rewards[t] + gamma * returns[t + 1]
    return returns[:-1]


def chunk_returns_to_go(rewards: np.ndarray, starts: np.ndarray, gamma: float, reduce: str) -> np.ndarray:
    """The return of each decision [n] of one episode, for a critic whose transitions are whole chunks (DSRL's
    noise critic): decision i spans steps starts[i] .. starts[i+1] - 1 of the step rewards [T] (the last one to T);
    its reward R_i is the max of its steps' rewards ("max") or their discounted sum ("sum"), and
    G_i = R_i + gamma^(its steps) G_(i+1), the TD target's recursion with no bootstrap past the episode's end."""
    bounds = np.append(starts, len(rewards))
    returns = np.zeros(len(starts) + 1)
    for i in range(len(starts) - 1, -1, -1):
        steps = rewards[bounds[i]:bounds[i + 1]]
        if reduce == "max":
            reward = steps.max()
        elif reduce == "sum":
            reward = float(steps @ gamma ** np.arange(len(steps)))
        else:
            raise ValueError(f"unknown chunk reward {reduce!r}: max or sum")
        returns[i] = reward + gamma ** len(steps) * returns[i + 1]
    return returns[:-1]


@dataclass
class ValueProbe:
    """`q(obs, chunks, frames)` scores each executed decision (normalised obs [n, O], the chunks just sampled [n, D],
    image tasks' frames or None -> [n]); after its episode ends each is paired with its Monte-Carlo return in the
    training reward (success bonus included)."""

    q: Callable[[Tensor, Tensor, Tensor | None], Tensor]
    gamma: float
    success_bonus: float = 0.0
    chunk_reward: str | None = None
    """How the critic's reward reads a chunk: None, per step (the return from each decision's first step); "max" or
    "sum", per chunk (`chunk_returns_to_go`)."""
    pairs: list[tuple[float, float]] = field(default_factory=list)
    """(Q, Monte-Carlo return) of every decision point of the evaluation's episodes that no simulator fault cut short."""

    def returns(self, rewards: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """The Monte-Carlo return [n] of each decision starting at step `starts` [n] of one episode's rewards [T]."""
        if self.chunk_reward is None:
            return discounted_returns_to_go(rewards, self.gamma)[starts]
        return chunk_returns_to_go(rewards, starts, self.gamma, self.chunk_reward)

    def summary(self) -> dict[str, float]:
        q, mc = np.asarray(self.pairs, dtype=np.float64).reshape(-1, 2).T
        if len(q) < 2:
            return {}
        corr = float(np.corrcoef(q, mc)[0, 1]) if q.std() > 0 and mc.std() > 0 else 0.0
        return {"q_vs_mc/q_mean": float(q.mean()), "q_vs_mc/mc_mean": float(mc.mean()),
                "q_vs_mc/bias": float((q - mc).mean()), "q_vs_mc/abs_error": float(np.abs(q - mc).mean()),
                "q_vs_mc/corr": corr}
