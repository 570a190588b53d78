"""Offline critic pretraining on the demonstrations, for methods that warm-start their critic (calql, wsrl, qc).

`finetune` calls `pretrain_critic` once, before the first evaluation, for a method whose registry entry names a
`critic_pretrain_steps` key (and that count is not 0: `registry.critic_pretrain_steps`); a resumed run skips it
(its checkpoint already holds the critic). The method supplies the update (`algo.pretrain_critic_update(buffer)`:
a TD step, or Cal-QL's calibrated CQL step), the loop its length; this module owns the data and the logging. The
demonstrations are sampled as the online loop samples its replay buffer (H-step sequences, chunked TD), from a
buffer that also knows every step's Monte-Carlo return-to-go. Only the critic (and its EMA target) change; the
actor stays the clip-BC policy. Twenty rows of mean metrics go to metrics.jsonl with phase "critic_pretrain" at env step 0.
"""

from __future__ import annotations

from collections import defaultdict

import torch
from tqdm import tqdm

from ogpo import OGPOError
from ogpo.algos.base import Method
from ogpo.algos.calql import CalibratedReplayBuffer
from ogpo.data.demoset import DemoSet
from ogpo.normalization import Normalizer
from ogpo.train.rundir import RunDir

NUM_LOG_ROWS = 20


def demo_buffer(demos: DemoSet, normalizer: Normalizer, gamma: float, device: torch.device | str = "cpu"
                ) -> CalibratedReplayBuffer:
    """All demonstrations in one row, normalised as the policy sees them; an episode ends in termination when it
    succeeded (as `add_demos` puts them into the online buffer) and is truncated otherwise."""
    buffer = CalibratedReplayBuffer(1, len(demos.observations), demos.obs_dim, demos.act_dim, gamma, device)
    success = torch.as_tensor(demos.success, device=device)
    obs, actions = normalizer.obs(demos.observations, device), normalizer.actions_from_env(demos.actions, device)
    buffer.add_episodes(0, obs, actions, torch.as_tensor(demos.rewards, device=device),
                        torch.as_tensor(demos.episode_ends, device=device), success, success)
    return buffer


def pretrain_critic(algo: Method, demos: DemoSet | None, normalizer: Normalizer, run: RunDir | None = None, *,
                    steps: int, progress: bool = True) -> dict:
    """Run `steps` offline critic updates on `demos`; returns the last logged means (and `steps`)."""
    name = algo.cfg.train.algo
    if demos is None or demos.num_episodes == 0:
        raise OGPOError(f"{name} pretrains its critic offline on the demonstrations, but none were given: pass "
                        f"--demos (default: the BC run's own demonstration file)")
    if steps <= 0:
        return {"steps": 0}
    buffer = demo_buffer(demos, normalizer, algo.cfg.critic.discount, algo.device)
    every = max(1, steps // NUM_LOG_ROWS)
    sums: dict[str, torch.Tensor] = defaultdict(float)
    count, last = 0, {}
    for step in tqdm(range(1, steps + 1), desc=f"{name} critic pretraining", disable=not progress, mininterval=2,
                     unit="update"):
        for k, v in algo.pretrain_critic_update(buffer).items():
            sums[k] = sums[k] + v
        count += 1
        if step % every == 0 or step == steps:
            last = {"critic_pretrain/step": step, **{k: float(v / count) for k, v in sums.items()}}
            if run is not None:
                run.log("critic_pretrain", 0, last, step=step)
            sums, count = defaultdict(float), 0
    return {"steps": steps, **last}
