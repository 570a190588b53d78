"""The one evaluation code path, used by clip-BC, by fine-tuning and by `ogpo eval`.

Protocol: `episodes` episodes spread over `num_envs` parallel envs, each episode reset with a fixed seed
derived from `seed`, so every evaluation of a run sees the same initial states; the policy samples with its
own generator, so evaluating never changes the training RNG. success_rate = successful episodes / episodes.
"""

from __future__ import annotations

import numpy as np
import torch

from ogpo import OGPOError
from ogpo.algos import Algorithm, make_algorithm
from ogpo.config import RunConfig
from ogpo.envs.registry import Task, task_from_metadata
from ogpo.envs.vector import VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import GenerativePolicy, make_policy
from ogpo.train.checkpoint import load_checkpoint


@torch.no_grad()
def evaluate(task: Task, policy: GenerativePolicy | Algorithm, normalizer: Normalizer, episodes: int, num_envs: int,
             seed: int, mode: str = "ode", device: torch.device | str = "cpu", envs: VecEnv | None = None) -> dict[str, float]:
    """`policy` is anything with `sample(obs, mode, generator)` and `horizon`: a GCP, or an Algorithm that acts
    with more than its GCP. Pass `envs` (from `make_eval_envs`) to reuse simulators; they are reset to the same
    seeds."""
    owned = envs is None
    envs = envs or make_eval_envs(task, episodes, num_envs, seed)
    num_envs = envs.num_envs
    envs.rewind()
    quota = np.full(num_envs, episodes // num_envs) + (np.arange(num_envs) < episodes % num_envs)
    envs.start(quota)
    generator = torch.Generator(device).manual_seed(seed)
    records = []
    while not envs.all_idle:
        running = np.flatnonzero(envs.running)
        chunks = policy.sample(normalizer.obs(envs.obs[running], device), mode, generator)
        actions = np.zeros((num_envs, policy.horizon, task.act_dim), np.float32)
        actions[running] = normalizer.actions_to_env(chunks)
        records += envs.step_chunk(actions).finished
    if owned:
        envs.close()
    return {
        "eval/success_rate": float(np.mean([r.success for r in records])),
        "eval/episodes": len(records),
        "eval/return": float(np.mean([r.ret for r in records])),
        "eval/length": float(np.mean([r.length for r in records])),
    }


def make_eval_envs(task: Task, episodes: int, num_envs: int, seed: int, workers: int = -1) -> VecEnv:
    return VecEnv(task, max(1, min(num_envs, episodes)), seed, workers)


def load_acting_policy(path, device: torch.device | str = "cpu") -> tuple[GenerativePolicy | Algorithm, Normalizer, dict]:
    """Rebuild the policy that acts (EMA target after fine-tuning, the BC net after pretraining) from any
    checkpoint, with its normaliser and metadata; no extra flags needed."""
    meta, _ = load_checkpoint(path, groups=())
    acting = meta.get("acting_policy", "policy")
    cfg = RunConfig.from_dict(meta["config"])
    task = task_from_metadata(meta["task"])
    if (task.obs_dim, task.act_dim) != (meta["task"]["obs_dim"], meta["task"]["act_dim"]):
        raise OGPOError(f"checkpoint {path} was saved for {meta['task']['name']} with observation/action sizes "
                        f"{meta['task']['obs_dim']}/{meta['task']['act_dim']}, the registered task now has "
                        f"{task.obs_dim}/{task.act_dim}")
    policy = make_policy(task.obs_dim, task.act_dim, cfg.policy).to(device)
    normalizer = Normalizer.from_dict(meta["normalizer"])
    if acting == "algorithm":  # the method acts with more than its policy (best-of-N under Q, noise/edit policies)
        algo = make_algorithm(policy, cfg, device)
        _, states = load_checkpoint(path, groups=tuple(algo.modules()))
        for name, module in algo.modules().items():
            module.load_state_dict(states[name])
            module.eval()
        return algo, normalizer, meta
    _, states = load_checkpoint(path, groups=(acting,))
    policy.load_state_dict(states[acting])
    return policy.eval(), normalizer, meta
