"""Environment throughput of every registered task, and where a fine-tuning run's wall time goes.

Part 1, for each task: env steps per second of random actions executed through `VecEnv` in chunks of the
policy horizon (H=4), with 1 env in this process and with `--envs` envs placed as the training loop places them
(`train.env_workers=-1`: worker processes for robosuite, this process for the cheap simulators), plus the same
`--envs` envs forced into this process for comparison. Each figure is the median of `--repeats` timed rounds of
`--steps` env steps each, after one untimed round; construction and the first reset are not timed.

Part 2, the whole online loop, for `square` and `cube-single` (`--finetune-tasks`): a short run of every method
(`--finetune-algos`) at the cpu preset from one brief BC start (the scripted expert's demos, `--bc-steps` BC
steps, no clipping): env steps per second of wall time and the fraction of it spent inside `VecEnv.step_chunk`
(the simulator, including worker-process traffic) and inside learner updates, read from the `time/*` metrics the
online loop logs once warm-up is over (Cal-QL / WSRL pretrain their critic for 50 steps first, not timed).
`--compile inductor` runs the same loop with compiled networks.

    python benchmarks/env_speed.py                      # every task, then square and cube-single fine-tuning
    python benchmarks/env_speed.py --tasks lift door --skip-finetune
    python benchmarks/env_speed.py --tasks cube-single --finetune-tasks cube-single --finetune-algos ogpo+ qc
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def steps_per_second(task, num_envs: int, workers: int, steps: int, repeats: int, horizon: int = 4) -> tuple[float, int]:
    from ogpo.envs.vector import VecEnv

    vec = VecEnv(task, num_envs, seed=0, workers=workers)
    rng = np.random.default_rng(0)
    low, high = task.action_low, task.action_high
    try:
        vec.start()
        rates = []
        for round_index in range(repeats + 1):
            done, tick = 0, time.perf_counter()
            while done < steps:
                actions = rng.uniform(low, high, (num_envs, horizon, task.act_dim)).astype(np.float32)
                done += vec.step_chunk(actions).num_steps
            if round_index:  # the first round warms up JIT-compiled controllers and caches
                rates.append(done / (time.perf_counter() - tick))
        return statistics.median(rates), vec.num_workers
    finally:
        vec.close()


def finetune_time_split(task_name: str, algos: list[str], env_steps: int, bc_steps: int, threads: int,
                        compile_mode: str) -> list[dict]:
    """One short fine-tuning run per method from one brief BC start; each run's median time split after warm-up."""
    from ogpo.pipeline import generate_demos
    from ogpo.algos.registry import ALGORITHMS
    from ogpo.config import build_config
    from ogpo.train.online import finetune
    from ogpo.train.pretrain import pretrain

    overrides = {"train.env_steps": env_steps,
                 "train.eval_every": 10**9, "train.eval_episodes": 2, "train.checkpoint_every": 10**9,
                 "train.log_every": max(500, env_steps // 8), "train.threads": threads, "train.compile": compile_mode,
                 "pretrain.max_steps": bc_steps, "pretrain.clip_threshold": 0.0, "pretrain.eval_every": 10**9,
                 "pretrain.eval_episodes": 2, "calql.critic_pretrain_steps": 50}
    results = []
    with tempfile.TemporaryDirectory() as root:
        demos = generate_demos(task_name, 10, seed=0, out=None)
        pretrain(build_config("cpu", task=task_name, algo="ogpo+", overrides=overrides), Path(root) / "bc", demos,
                 progress=False)
        for algo in algos:
            # A short warm-up, never longer than the method's own (DPPO's is 0: it learns from its first rollout).
            warmup = min(1000, env_steps // 4, ALGORITHMS[algo].switches.get("train.warmup_env_steps", 1000))
            cfg = build_config("cpu", task=task_name, algo=algo,
                               overrides={**overrides, "train.warmup_env_steps": warmup})
            tick = time.perf_counter()
            finetune(cfg, Path(root) / algo, init_checkpoint=Path(root) / "bc", demos=demos, progress=False)
            wall = time.perf_counter() - tick
            rows = [json.loads(line) for line in (Path(root) / algo / "metrics.jsonl").read_text().splitlines()]
            timed = [r for r in rows if "time/sim_fraction" in r and r["env_steps"] > cfg.train.warmup_env_steps]
            results.append({
                "task": task_name, "algo": algo, "env_steps": env_steps, "wall_s": round(wall, 1),
                "num_envs": cfg.train.num_envs, "compile": compile_mode,
                "sim_fraction": statistics.median(r["time/sim_fraction"] for r in timed),
                "update_fraction": statistics.median(r["time/update_fraction"] for r in timed),
                "env_steps_per_s": statistics.median(r["time/env_steps_per_s"] for r in timed),
            })
            r = results[-1]
            print(f"{task_name:<14}{algo:<10}{r['env_steps_per_s']:>12.1f}{r['sim_fraction']:>11.2f}"
                  f"{r['update_fraction']:>9.2f}{r['wall_s']:>8.1f}", flush=True)
    return results


def main() -> None:
    from ogpo.envs.registry import all_tasks, get_task

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", help="tasks to time (default: every registered task)")
    parser.add_argument("--envs", type=int, default=8, help="envs in the several-envs columns")
    parser.add_argument("--steps", type=int, default=1000, help="env steps per timed round")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--finetune-tasks", nargs="*", default=["square", "cube-single"])
    parser.add_argument("--finetune-algos", nargs="*", help="methods of the fine-tuning part (default: all of `ogpo algos`)")
    parser.add_argument("--finetune-steps", type=int, default=4000)
    parser.add_argument("--compile", default="none", choices=("none", "inductor", "cudagraphs"),
                        help="train.compile of the fine-tuning runs")
    parser.add_argument("--bc-steps", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the fine-tuning runs")
    parser.add_argument("--skip-finetune", action="store_true")
    args = parser.parse_args()

    tasks = [get_task(name) for name in args.tasks] if args.tasks else all_tasks()
    print(f"{'task':<18}{'1 env':>10}{f'{args.envs} envs (as trained)':>26}{'workers':>9}{f'{args.envs} envs, 1 process':>22}")
    for task in tasks:
        single, _ = steps_per_second(task, 1, 0, args.steps, args.repeats)
        several, workers = steps_per_second(task, args.envs, -1, args.steps, args.repeats)
        in_process = several if workers == 0 else steps_per_second(task, args.envs, 0, args.steps, args.repeats)[0]
        print(f"{task.name:<18}{single:>10.0f}{several:>26.0f}{workers:>9}{in_process:>22.0f}", flush=True)
    if args.skip_finetune:
        return
    from ogpo.algos import ALGORITHMS

    print(f"\nfine-tuning (cpu preset, train.compile {args.compile}): share of wall time after warm-up")
    print(f"{'task':<14}{'method':<10}{'env steps/s':>12}{'simulator':>11}{'updates':>9}{'wall s':>8}")
    results = []
    for name in args.finetune_tasks:
        results += finetune_time_split(name, args.finetune_algos or list(ALGORITHMS), args.finetune_steps,
                                       args.bc_steps, args.threads, args.compile)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
