"""Small builders shared by the algorithm tests."""

from __future__ import annotations

import torch
from torch import nn

from ogpo.buffers import ReplayBuffer


def filled_replay(num_steps: int = 40, seed: int = 0, capacity: int = 128, random_ends: bool = False) -> ReplayBuffer:
    """Two rows of random toy-bimodal-sized steps (obs 1, action 2) with random success flags.

    Default: every step terminates and next_obs = obs (one-step episodes). `random_ends`: 30% of steps terminate
    and next observations are fresh draws, so most steps bootstrap.
    """
    gen = torch.Generator().manual_seed(seed)
    replay = ReplayBuffer(num_rows=2, capacity=capacity, obs_dim=1, act_dim=2)
    rows = torch.arange(2)
    for _ in range(num_steps):
        obs = torch.randn(2, 1, generator=gen)
        actions = torch.rand(2, 2, generator=gen) * 2 - 1
        rewards = torch.rand(2, generator=gen)
        if random_ends:
            terminated = torch.rand(2, generator=gen) > 0.7
            next_obs = torch.randn(2, 1, generator=gen)
        else:
            terminated, next_obs = torch.ones(2, dtype=torch.bool), obs.clone()
        success = torch.rand(2, generator=gen) > 0.5
        replay.add(rows, obs, actions, rewards, terminated, torch.zeros(2, dtype=torch.bool), next_obs, success)
    return replay


def fill_noise_chunks(algo, n: int = 32, seed: int = 100) -> None:
    """`n` random executed chunks of toy-bimodal (obs 1) in DSRL's noise-space buffer, which its noise variant learns
    from instead of the replay buffer (`DSRL.observe` fills it in the online loop)."""
    gen = torch.Generator().manual_seed(seed)
    dim = algo.policy.chunk_dim
    chunks = {"obs": torch.randn(n, 1, generator=gen), "noise": torch.rand(n, dim, generator=gen) * 3 - 1.5,
              "reward": torch.rand(n, generator=gen), "bootstrap": (torch.rand(n, generator=gen) > 0.3) * 0.9,
              "next_obs": torch.randn(n, 1, generator=gen)}
    for k, v in chunks.items():
        algo.chunks[k][:n] = v
    algo.num_chunks = n


def snapshot(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(module: nn.Module, snap: list[torch.Tensor]) -> bool:
    return all(torch.equal(p, s) for p, s in zip(module.parameters(), snap))


def assert_groups_equal(a: dict, b: dict, groups) -> None:
    """Two loaded checkpoints hold bit-identical tensors in every one of `groups` (none of them empty)."""
    from ogpo.train.checkpoint import flatten_state

    for group in groups:
        flat_a, flat_b = {}, {}
        flatten_state(a[group], flat_a)
        flatten_state(b[group], flat_b)
        assert flat_a.keys() == flat_b.keys() and flat_a, group
        for key, value in flat_a.items():
            assert torch.equal(value, flat_b[key]), f"{group}{key} differs after resume"
