"""Which network an evaluation samples: the online actor's ODE against the EMA (target) actor's ODE, on the same
fresh episodes, for each kept checkpoint of an OGPO-family run. Evaluation-only: training never reads it, so kept
checkpoints answer it after the fact (the demo diagnosis, docs/results/demo).

    python benchmarks/eval_networks.py RUN/checkpoints/5000 RUN/checkpoints/10000 --episodes 50 --out nets.jsonl

Each checkpoint prints (and appends to `--out`) one JSON line: its env step and the success rate of each network.
The episodes' seed is the run's train.seed + 1000, the offset `ogpo demo`'s final evaluation uses, so no episode
starts where the run's own evaluations (seed + 1) did.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

NETWORKS = {"online": "policy", "ema": "policy_target"}
"""Label -> the checkpoint's network: OGPO's online actor and its EMA target, the actor its acting rule samples."""


def main() -> None:
    import torch

    from ogpo.config import RunConfig
    from ogpo.envs.registry import task_from_metadata
    from ogpo.normalization import Normalizer
    from ogpo.pipeline import FINAL_EVAL_SEED_OFFSET
    from ogpo.policies import task_policy
    from ogpo.train.checkpoint import load_checkpoint, load_intact
    from ogpo.train.evaluate import evaluate

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoint directories (RUN/checkpoints/STEP)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--envs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="JSON-lines file to append each checkpoint's line to")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for checkpoint in args.checkpoints:
        meta, _ = load_checkpoint(checkpoint, groups=())
        cfg = RunConfig.from_dict(meta["config"])
        task = task_from_metadata(meta["task"])
        normalizer = Normalizer.from_dict(meta["normalizer"])
        line = {"checkpoint": Path(checkpoint).name, "task": task.name, "episodes": args.episodes}
        for label, name in NETWORKS.items():
            policy = task_policy(task, cfg.policy)
            _, states = load_intact(checkpoint, lambda _, name=name: (name,))
            policy.load_state_dict(states[name])
            result = evaluate(task, policy.eval(), normalizer, args.episodes, args.envs,
                              cfg.train.seed + FINAL_EVAL_SEED_OFFSET, "ode", "cpu")
            line[label] = result["eval/success_rate"]
        print(json.dumps(line), flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
