"""Do a fine-tuning run's critic advantages rank a state's candidate chunks as their true returns do?

OGPO's actor step is only as good as the group-relative advantages the target critic hands it. This measures them
against Monte-Carlo ground truth, on a checkpoint of any run with a Q ensemble on action chunks:

1. `--states` decision states from the run's own acting: episode e (seed `--seed` * 1000 + e) is rolled with the
   checkpoint's target policy (SDE, the policy the TD targets follow) up to a chunk boundary drawn uniformly in
   [0, `--max-start`] env steps (earlier if the episode ends first);
2. at each state, `--candidates` chunks from the same SDE, as one actor update draws its group, scored by the target
   critic (`critic.target_aggregation` over heads);
3. each candidate is executed from that state `--rollouts` times, then followed by the target policy's SDE to the
   end of the episode; its discounted return from the decision point (per-step `critic.discount`, the training
   reward incl. `train.success_bonus`) is the ground truth. Branches start by replaying the episode's actions from
   its seeded reset, so the task's simulator must be deterministic (Push-T's pymunk is).

It prints `ogpo.analysis.advantage_fidelity`'s figures (with a 95% t-interval of the per-state correlation) and
writes them as JSON with `--out`. `--max-start` keeps the truncated tail (300 steps on Push-T) out of the returns.

`--refit` separates the critic's design from its online history: each argument trains a fresh critic (the run's
config with those overrides, e.g. a larger network or another discount; the ground truth is recomputed at that
discount) offline on the checkpoint's replay buffer toward its fixed target policy, and scores it on the same
branches; `--refit-data N` trains them on the buffer's first N env steps only (how much data the ranking needs).

    python benchmarks/advantage_fidelity.py SWEEPS/pusht/pusht-keypoints/ogpo+/paper-batch-utd1/seed0
    python benchmarks/advantage_fidelity.py RUN --states 48 --candidates 8 --rollouts 4 --out fidelity.json
    python benchmarks/advantage_fidelity.py RUN --refit '' 'critic.hidden_dim=512,critic.num_layers=4' --refit-data 40000
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def load_run(path: str):
    from ogpo.algos import make_algorithm
    from ogpo.config import RunConfig
    from ogpo.envs.registry import task_from_metadata
    from ogpo.normalization import Normalizer
    from ogpo.policies import task_policy
    from ogpo.train.checkpoint import load_checkpoint

    meta, _ = load_checkpoint(path, groups=())
    cfg = RunConfig.from_dict(meta["config"])
    task = task_from_metadata(meta["task"])
    if task.frame_shape is not None:
        raise SystemExit(f"{task.name} observes camera frames; this benchmark branches state-based tasks only")
    algo = make_algorithm(task_policy(task, cfg.policy), cfg)
    _, states = load_checkpoint(path, groups=("policy_target", "critic_target"))
    algo.policy_target.load_state_dict(states["policy_target"])
    algo.critic_target.load_state_dict(states["critic_target"])
    return meta, cfg, task, algo, Normalizer.from_dict(meta["normalizer"])


class Branches:
    """Envs that each replay a recorded action prefix from a seeded reset, then act in lockstep."""

    def __init__(self, task, seeds: list[int], prefixes: list[np.ndarray]):
        self.envs, self.obs = [], []
        for seed, prefix in zip(seeds, prefixes):
            env = task.make_env()
            obs, _ = env.reset(seed=seed)
            for action in prefix:
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    raise RuntimeError(f"replaying seed {seed} ended early: the simulator is not deterministic")
            self.envs.append(env)
            self.obs.append(obs)
        self.done = np.zeros(len(self.envs), bool)
        self.success = np.zeros(len(self.envs), bool)
        self.rewards: list[list[float]] = [[] for _ in self.envs]

    def step_chunks(self, chunks: np.ndarray, success_bonus: float, moving: np.ndarray | None = None) -> None:
        """Execute env-unit chunks [n, H, A] on the envs not done (and `moving`), recording their rewards."""
        moving = ~self.done if moving is None else moving & ~self.done
        for i in np.flatnonzero(moving):
            for action in chunks[i]:
                self.obs[i], reward, terminated, truncated, info = self.envs[i].step(action)
                self.success[i] |= bool(terminated and info.get("success", False))
                self.rewards[i].append(reward + success_bonus * bool(terminated and info.get("success", False)))
                if terminated or truncated:
                    self.done[i] = True
                    break

    def returns(self, gamma: float) -> np.ndarray:
        """Each branch's discounted return [n] from its first recorded step."""
        return np.array([np.dot(gamma ** np.arange(len(r)), r) for r in self.rewards])

    def close(self) -> None:
        for env in self.envs:
            env.close()


def act(algo, normalizer, obs: list[np.ndarray], generator: torch.Generator) -> np.ndarray:
    with torch.no_grad():
        chunks = algo.policy_target.sample(normalizer.obs(np.stack(obs)), "sde", generator)
    return normalizer.actions_to_env(chunks)


def decision_states(task, algo, normalizer, cfg, num: int, seed: int, max_start: int, rng: np.random.Generator):
    """(episode seeds, env-unit action prefixes, raw observations [S, O]) at chunk boundaries of the policy's acting.

    An episode that ends before its drawn step gives its last state before the chunk that ended it."""
    horizon = cfg.policy.horizon
    seeds = [seed * 1000 + e for e in range(num)]
    targets = rng.integers(0, max_start // horizon + 1, num) * horizon
    rollout = Branches(task, seeds, [np.zeros((0, task.act_dim))] * num)
    generator = torch.Generator().manual_seed(seed)
    prefixes, states = [[] for _ in range(num)], list(rollout.obs)
    moving = targets > 0
    while moving.any():
        chunks = act(algo, normalizer, rollout.obs, generator)
        rollout.step_chunks(chunks, 0.0, moving)
        for i in np.flatnonzero(moving & ~rollout.done):
            prefixes[i].extend(chunks[i])
            states[i] = rollout.obs[i]
        moving &= ~rollout.done & (np.array([len(p) for p in prefixes]) < targets)
    rollout.close()
    return seeds, [np.asarray(p).reshape(-1, task.act_dim) for p in prefixes], np.stack(states)


def refit_critic(path: str, meta: dict, task, overrides: dict, updates: int, seed: int, data_steps: int = 0):
    """A fresh critic (config `overrides` on the run's own) trained offline for `updates` TD steps on the
    checkpoint's replay buffer (its first `data_steps` env steps, 0: all), toward the checkpoint's fixed target
    policy: the algorithm's own `update_critic`."""
    from tqdm import trange

    from ogpo.algos import make_algorithm
    from ogpo.buffers import ReplayBuffer
    from ogpo.config import RunConfig, apply_overrides
    from ogpo.policies import task_policy
    from ogpo.train.checkpoint import load_checkpoint

    torch.manual_seed(seed)
    cfg = apply_overrides(RunConfig.from_dict(meta["config"]), overrides)
    algo = make_algorithm(task_policy(task, cfg.policy), cfg)
    _, states = load_checkpoint(path, groups=("policy", "policy_target", "buffer"))
    algo.policy.load_state_dict(states["policy"])
    algo.policy_target.load_state_dict(states["policy_target"])
    t = cfg.train
    replay = ReplayBuffer(t.num_envs + (1 if t.demos_in_buffer else 0), t.buffer_capacity, task.obs_dim, task.act_dim)
    replay.load_state_dict(states["buffer"])
    if data_steps:  # keep each env row's first steps; a buffer that never wrapped stores step t at slot t
        if (replay.count > replay.row_capacity).any():
            raise SystemExit("--refit-data needs a buffer that has not wrapped around")
        per_row = data_steps // replay.num_rows
        replay.count.clamp_(max=per_row)
        replay.success[:, per_row:] = False
    for _ in trange(updates, desc=f"refit {overrides or 'as the run'}", mininterval=10):
        algo.update_critic(replay)
    return cfg, algo.critic_target


def parse_overrides(text: str) -> dict:
    """'critic.hidden_dim=512,critic.num_layers=4' -> dict; '' -> {} (the run's own critic config)."""
    return dict(item.split("=", 1) for item in text.split(",") if item)


def report(name: str, result: dict, candidates: int) -> None:
    def ci(half) -> str:
        return f"+- {half:.3f} (95% t)" if half is not None else "(one state: no interval)"

    print(f"{name}:")
    print(f"  corr(critic advantage, true advantage) per state: {result['corr']:.3f} {ci(result['corr_ci95'])}; over "
          f"the {result['informative_states']} states whose candidates' true returns differ: "
          f"{result['corr_informative']:.3f} {ci(result['corr_informative_ci95'])}")
    print(f"  sign agreement {result['sign_agreement']:.3f}; advantage std: critic {result['critic_adv_std']:.3f}, "
          f"true {result['true_adv_std']:.3f} (Monte-Carlo noise {result['mc_noise_std']:.3f})")
    print(f"  best-of-{candidates} gain in true return: critic argmax {result['best_of_g_gain']:.3f}, "
          f"oracle {result['oracle_gain']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a fine-tuning run directory or one of its checkpoints")
    parser.add_argument("--states", type=int, default=32)
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--rollouts", type=int, default=4)
    parser.add_argument("--max-start", type=int, default=200, help="latest decision step (env steps)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--refit", nargs="*", default=[], metavar="KEY=VALUE,...",
                        help="also score fresh critics trained offline on the checkpoint's buffer, one per argument: "
                             "config overrides of the run's ('' for its own critic config)")
    parser.add_argument("--refit-updates", type=int, default=10_000)
    parser.add_argument("--refit-data", type=int, default=0,
                        help="train the refits on the buffer's first this many env steps only (0: all of it)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from ogpo.analysis import advantage_fidelity
    from ogpo.critics import aggregate, score_candidates
    from ogpo.report import t_interval

    meta, cfg, task, algo, normalizer = load_run(args.run)
    rng = np.random.default_rng(args.seed)
    start = time.perf_counter()
    seeds, prefixes, raw = decision_states(task, algo, normalizer, cfg, args.states, args.seed, args.max_start, rng)
    generator = torch.Generator().manual_seed(args.seed + 1)
    obs = normalizer.obs(raw)
    with torch.no_grad():
        candidates = algo.policy_target.sample_chain(obs, args.candidates, "sde", generator, with_log_prob=False).actions
    env_chunks = normalizer.actions_to_env(candidates.reshape(-1, candidates.shape[-1]))  # [S*G, H, A]
    # One branch per (state, candidate, rollout), state-major.
    per_state = args.candidates * args.rollouts
    branch_of = np.repeat(np.arange(args.states), per_state)
    branches = Branches(task, [seeds[s] for s in branch_of], [prefixes[s] for s in branch_of])
    if not np.allclose(np.stack(branches.obs), raw[branch_of]):
        raise SystemExit(f"replaying the recorded actions does not reach the recorded states: {task.name}'s simulator "
                         "is not deterministic from a seeded reset, so its branches cannot be compared")
    branches.step_chunks(np.repeat(env_chunks, args.rollouts, 0), cfg.train.success_bonus)
    while not branches.done.all():
        branches.step_chunks(act(algo, normalizer, branches.obs, generator), cfg.train.success_bonus)
    branches.close()
    rollout_s = time.perf_counter() - start
    print(f"{task.name} at env step {meta.get('loop', {}).get('env_steps', 0)}: {args.states} states x "
          f"{args.candidates} candidates x {args.rollouts} rollouts ({rollout_s:.0f} s); branches succeeding "
          f"{branches.success.mean():.2f}")

    def fidelity(critic, critic_cfg) -> dict:
        with torch.no_grad():
            q = aggregate(score_candidates(critic, obs, candidates), critic_cfg.critic.target_aggregation)  # [S, G]
        returns = branches.returns(critic_cfg.critic.discount).reshape(args.states, args.candidates, args.rollouts)
        result = advantage_fidelity(q.numpy(), returns)
        corr = np.asarray(result["corr_per_state"])
        result["corr_ci95"] = t_interval(corr)[1]
        result["corr_informative_ci95"] = t_interval(corr[np.asarray(result["informative_per_state"])])[1]
        result["discount"], result["mc_return_mean"] = critic_cfg.critic.discount, float(returns.mean())
        return result

    results = {"the run's target critic": fidelity(algo.critic_target, cfg)}
    report("the run's target critic", results["the run's target critic"], args.candidates)
    for text in args.refit:
        refit_cfg, critic = refit_critic(args.run, meta, task, parse_overrides(text), args.refit_updates, args.seed,
                                         args.refit_data)
        name = (f"refit {text or '(the run config)'}, {args.refit_updates} updates"
                + (f" on the first {args.refit_data} env steps" if args.refit_data else ""))
        results[name] = fidelity(critic, refit_cfg)
        report(name, results[name], args.candidates)
    if args.out:
        args.out.write_text(json.dumps({
            "run": str(args.run), "task": task.name, "env_steps": meta.get("loop", {}).get("env_steps", 0),
            "states": args.states, "candidates": args.candidates, "rollouts": args.rollouts,
            "state_steps": [len(p) for p in prefixes], "branch_success": float(branches.success.mean()),
            "critics": results}, indent=2))


if __name__ == "__main__":
    main()
