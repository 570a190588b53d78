"""robosuite env steps per second with robosuite's own control substeps and with ogpo's (`ogpo/envs/robosuite_control.py`,
bit-identical trajectories), interleaved in one process.

For each task, one env in this process (as `VecEnv` steps it, in chunks of H=4 random actions) and, with
`--envs`, that many envs in one worker process, as a `--cpus-per-run 1` run's training envs. Each figure is the
median of `--repeats` timed rounds of `--steps` env steps, the two controllers alternating round by round, after
an untimed round each.

    python benchmarks/robosuite_control.py --out docs/results/speed/robosuite-control.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ("robosuite", "fast")


def main() -> None:
    from ogpo.envs.registry import get_task
    from ogpo.envs.robosuite_control import CONTROLLER_ENV_VAR
    from ogpo.envs.vector import VecEnv
    from ogpo.train.rundir import source_commit

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="*", default=["lift", "can", "square", "transport"])
    parser.add_argument("--envs", type=int, default=8, help="envs in one worker process (0: skip that column)")
    parser.add_argument("--steps", type=int, default=400, help="env steps per timed round")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", help="write the JSON here")
    args = parser.parse_args()

    results = {}
    print(f"{'task':<11}{'envs':>5}{'robosuite':>11}{'fast':>8}{'ratio':>7}   env steps/s", flush=True)
    for name in args.tasks:
        task = get_task(name)
        for num_envs, workers in [(1, 0)] + ([(args.envs, 1)] if args.envs else []):
            vecs = {}
            for controller in CONTROLLERS:  # the variable is read when an env is built (here or in its worker)
                os.environ[CONTROLLER_ENV_VAR] = controller
                vecs[controller] = VecEnv(task, num_envs, seed=0, workers=workers)
                vecs[controller].start()
            os.environ.pop(CONTROLLER_ENV_VAR)
            rng = np.random.default_rng(0)
            rates = {controller: [] for controller in CONTROLLERS}
            try:
                for round_index in range(args.repeats + 1):
                    for controller, vec in vecs.items():
                        done, tick = 0, time.perf_counter()
                        while done < args.steps:
                            actions = rng.uniform(task.action_low, task.action_high, (num_envs, 4, task.act_dim))
                            done += vec.step_chunk(actions.astype(np.float32)).num_steps
                        if round_index:  # the first round warms up numba's controllers and caches
                            rates[controller].append(done / (time.perf_counter() - tick))
            finally:
                for vec in vecs.values():
                    vec.close()
            medians = {controller: statistics.median(r) for controller, r in rates.items()}
            ratio = medians["fast"] / medians["robosuite"]
            results.setdefault(name, {})[f"{num_envs}_envs"] = {"env_steps_per_s": medians, "ratio": ratio,
                                                                "ms_per_env_step": {c: 1e3 / v for c, v in medians.items()}}
            print(f"{name:<11}{num_envs:>5}{medians['robosuite']:>11.1f}{medians['fast']:>8.1f}{ratio:>7.2f}", flush=True)
    report = {"tasks": results, "steps_per_round": args.steps, "repeats": args.repeats, "machine": f"{os.cpu_count()} cores",
              "commit": source_commit(),
              "command": "python benchmarks/robosuite_control.py " + " ".join(
                  f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
                  for k, v in vars(args).items() if k != "out" and v is not None)}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
