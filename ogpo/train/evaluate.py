"""The one evaluation code path, used by clip-BC, by fine-tuning and by `ogpo eval`.

Protocol: `episodes` episodes spread over `num_envs` parallel envs, each episode reset with a fixed seed
derived from `seed`, so every evaluation of a run sees the same initial states; the policy samples with its
own generator, so evaluating never changes the training RNG. success_rate = successful episodes / episodes;
score (tasks that report `info["score"]`) = the mean over episodes of each episode's best score.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ogpo import OGPOError
from ogpo.algos.base import Method, make_algorithm
from ogpo.buffers import with_success_bonus
from ogpo.config import RunConfig, apply_overrides
from ogpo.encoders import frames_tensor
from ogpo.envs.registry import Task, task_from_metadata
from ogpo.envs.vector import VecEnv
from ogpo.normalization import Normalizer
from ogpo.policies import Actor, task_policy
from ogpo.train.checkpoint import load_checkpoint, load_intact
from ogpo.train.timing import PhaseTimer
from ogpo.train.value_probe import ValueProbe
from ogpo.video import VideoRequest


@torch.no_grad()
def evaluate(task: Task, policy: Actor, normalizer: Normalizer, episodes: int, num_envs: int,
             seed: int, mode: str = "ode", device: torch.device | str = "cpu", envs: VecEnv | None = None,
             probe: ValueProbe | None = None, video: VideoRequest | None = None, timer: PhaseTimer | None = None,
             phase: str = "eval") -> dict[str, float]:
    """`policy` is an `Actor` (`sample(obs, mode, generator, frames)` and `horizon`): a GCP, or a method that acts
    with more than its GCP. Pass `envs` (from `make_eval_envs`) to reuse simulators; they are reset to the same
    seeds. With `probe`, every executed chunk is also scored for the Q-vs-Monte-Carlo diagnostic; with `video`
    (and render envs), the first episodes are filmed. With `timer`, the seconds spent simulating and sampling
    (with the probe's scoring) add to its `<phase>/sim` and `<phase>/policy`."""
    timer = timer or PhaseTimer()
    owned = envs is None
    envs = envs or make_eval_envs(task, episodes, num_envs, seed, render=video is not None)
    num_envs = envs.num_envs
    if video is not None and not envs.renders:
        raise OGPOError("a video evaluation needs render envs: make_eval_envs(..., render=True)")
    envs.film_episodes = video.episodes if video is not None else 0
    envs.rewind()
    quota = np.full(num_envs, episodes // num_envs) + (np.arange(num_envs) < episodes % num_envs)
    envs.start(quota)
    generator = torch.Generator(device).manual_seed(seed)
    records = []
    decisions: list[list[tuple[float, int]]] = [[] for _ in range(num_envs)]  # (Q, step index) per running episode
    rewards: list[list[float]] = [[] for _ in range(num_envs)]
    while not envs.all_idle:
        running = np.flatnonzero(envs.running)
        with timer(f"{phase}/policy"):
            obs = normalizer.obs(envs.obs[running], device)
            frames = frames_tensor(envs.frames, device, running)  # image tasks: each observation's camera frames
            chunks = policy.sample(obs, mode, generator, frames=frames)
            if probe is not None:
                for env, q in zip(running, probe.q(obs, chunks, frames).tolist()):
                    decisions[env].append((q, len(rewards[env])))
            actions = np.zeros((num_envs, policy.horizon, task.act_dim), np.float32)
            actions[running] = normalizer.actions_to_env(chunks)
        with timer(f"{phase}/sim"):
            chunk = envs.step_chunk(actions)
        records += chunk.finished
        if probe is None:
            continue
        shaped = with_success_bonus(chunk.rewards, chunk.success, chunk.terminated, probe.success_bonus)
        for env in running:
            rewards[env] += shaped[chunk.stepped[:, env], env].tolist()
        for record in chunk.finished:
            env = record.env_index
            if record.fault is None:  # a fault cut the episode short: its returns are not the policy's
                values, starts = zip(*decisions[env])
                returns = probe.returns(np.asarray(rewards[env]), np.asarray(starts))
                probe.pairs += [(q, float(ret)) for q, ret in zip(values, returns)]
            decisions[env], rewards[env] = [], []
    envs.film_episodes = 0
    if owned:
        envs.close()
    if video is not None:
        video.save([(r.episode_index * num_envs + r.env_index, r.success, r.length, r.frames) for r in records
                    if r.frames is not None])
    return {
        "eval/success_rate": float(np.mean([r.success for r in records])),
        "eval/episodes": len(records),
        "eval/return": float(np.mean([r.ret for r in records])),
        "eval/length": float(np.mean([r.length for r in records])),
        "eval/env_faults": sum(r.fault is not None for r in records),
        **({"eval/score": float(np.mean(scores))} if (scores := [r.score for r in records if r.score is not None]) else {}),
        **(probe.summary() if probe is not None else {}),
    }


ACTING_RULE_MODE = "sde"
"""Rollouts act by SDE chunks of the method's acting rule (`Algorithm.act`), so it is evaluated so too."""


def evaluate_acting_rule(task: Task, algo: Method, normalizer: Normalizer, episodes: int, num_envs: int, seed: int,
                         device: torch.device | str = "cpu", envs: VecEnv | None = None,
                         probe: ValueProbe | None = None, video: VideoRequest | None = None,
                         timer: PhaseTimer | None = None) -> dict[str, float]:
    """`evaluate` of the rollout acting rule: `algo.act` as training rollouts act (OGPO: the best of
    `actor.act_best_of_n` EMA-actor SDE chunks under the target critic; QC, EXPO: their best-of-N; DSRL, DPPO:
    the method), rather than the GCP `evaluation_policy()` samples. Fine-tuning logs it as `eval_acting/*`
    (`as_acting_metrics`), `ogpo eval --mode acting` prints it; the keys returned are `evaluate`'s."""
    return evaluate(task, algo, normalizer, episodes, num_envs, seed, ACTING_RULE_MODE, device, envs, probe, video,
                    timer, "eval/acting")


def as_acting_metrics(result: dict[str, float]) -> dict[str, float]:
    """`evaluate_acting_rule`'s `eval/*` keys as the `eval_acting/*` metrics of a fine-tuning run."""
    return {key.replace("eval/", "eval_acting/", 1): value for key, value in result.items()}


def make_eval_envs(task: Task, episodes: int, num_envs: int, seed: int, workers: int = -1, fault_limit: int = 10,
                   fault_window: int = 100, render: bool = False) -> VecEnv:
    return VecEnv(task, max(1, min(num_envs, episodes)), seed, workers, fault_limit, fault_window, render)


def load_acting_policy(path, device: torch.device | str = "cpu", rule: bool = False,
                       overrides: dict[str, Any] | None = None) -> tuple[Actor, Normalizer, dict]:
    """Rebuild the policy evaluation samples (the GCP of `train.eval_policy` after fine-tuning, or the method for
    those evaluated through it; the BC net after pretraining) from any checkpoint, with its normaliser and
    metadata; no extra flags needed. With `rule`, the whole method of a fine-tuning checkpoint, for
    `evaluate_acting_rule` (a BC checkpoint has no acting rule: OGPOError). `overrides` change how it acts, not
    its networks (e.g. `{"qc.best_of_n": 1}`: QC's acting rule with one candidate); one that changes a network's
    shape is an OGPOError."""
    meta, _ = load_checkpoint(path, groups=())
    acting = meta.get("acting_policy", "policy")
    if rule:
        if meta.get("kind") != "finetune":
            raise OGPOError(f"{path} is a {meta.get('kind', 'BC')} checkpoint: it has no acting rule or critic (those "
                            "are a fine-tuning method's); evaluate its policy with --mode ode or sde, without --q-vs-mc")
        acting = "algorithm"
    cfg = apply_overrides(RunConfig.from_dict(meta["config"]), overrides or {})
    algo = None
    task = task_from_metadata(meta["task"])
    if (task.obs_dim, task.act_dim) != (meta["task"]["obs_dim"], meta["task"]["act_dim"]):
        raise OGPOError(f"checkpoint {path} was saved for {meta['task']['name']} with observation/action sizes "
                        f"{meta['task']['obs_dim']}/{meta['task']['act_dim']}, the registered task now has "
                        f"{task.obs_dim}/{task.act_dim}")
    policy = task_policy(task, cfg.policy).to(device)
    normalizer = Normalizer.from_dict(meta["normalizer"])
    if acting == "algorithm":  # the method acts with more than its policy (best-of-N under Q, noise/edit policies)
        algo = make_algorithm(policy, cfg, device, training=False)
    modules = algo.modules() if algo is not None else {acting: policy}
    meta, states = load_intact(path, lambda _: tuple(modules))  # the newest checkpoint whose networks are intact
    for name, module in modules.items():
        try:
            module.load_state_dict(states[name])
        except RuntimeError as err:
            if not overrides:
                raise
            raise OGPOError(f"{path}: its {name} network no longer fits after the overrides {overrides}: they may "
                            f"change how it acts, not a network's shape ({str(err).splitlines()[-1].strip()})") from err
        module.eval()
    return (algo if algo is not None else policy), normalizer, meta
