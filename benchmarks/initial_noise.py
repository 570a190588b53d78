"""What a BC start's success is under different initial noises of its ODE: why DSRL's step-0 evaluation reads
higher than OGPO+'s and QC's on the same BC checkpoint.

OGPO+ and QC evaluate the BC flow as it was trained, its ODE from w ~ N(0, I). DSRL evaluates the same flow from
w ~ pi_W(s), its freshly initialised noise policy (a tanh-Gaussian bounded to [-s, s]). This scores, on the same
seeded episodes:
- `gaussian`: the BC policy's own sampling, N(0, I) (what `eval/*` of OGPO+ and QC reads at step 0);
- `dsrl-fresh/<k>`: a freshly built DSRL around the checkpoint (torch seed k), evaluated as its runs evaluate;
- `gaussian-clipped`: N(0, I) clipped to DSRL's bound, which separates the bound from the spread;
- `gaussian-scaled`: N(0, sigma^2) with sigma the fresh noise policies' measured spread per dimension.

    python benchmarks/initial_noise.py BC_DIR [--dsrl-run RUN] [--episodes 200] [--inits 3] [--seed 1000]

`--dsrl-run` takes DSRL's settings from one of its runs (its config.json); else the cpu preset's for the task.
Prints one row per rule and the JSON of all rows last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ogpo.algos import make_algorithm
from ogpo.config import RunConfig, apply_overrides, build_config
from ogpo.envs.registry import task_from_metadata
from ogpo.train.evaluate import evaluate, load_acting_policy


class FixedNoise:
    """An `Actor`: the BC flow's ODE from noise drawn by `draw(shape, generator)` instead of N(0, I)."""

    def __init__(self, policy, draw):
        self.policy, self.draw, self.horizon = policy, draw, policy.horizon

    @torch.no_grad()
    def sample(self, obs, mode="ode", generator=None, frames=None):
        return self.policy.denoise(obs, self.draw((len(obs), self.policy.chunk_dim), generator), "ode")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bc", type=Path, help="the BC run directory (or a checkpoint directory)")
    parser.add_argument("--dsrl-run", type=Path, help="a DSRL run whose settings to build DSRL with")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--envs", type=int, default=10)
    parser.add_argument("--inits", type=int, default=3, help="fresh DSRL noise policies (torch seeds 0..n-1)")
    parser.add_argument("--seed", type=int, default=1000, help="seed of the episodes and of the noise draws")
    args = parser.parse_args()
    torch.set_num_threads(1)

    policy, normalizer, meta = load_acting_policy(args.bc)
    task = task_from_metadata(meta["task"])
    if args.dsrl_run is not None:
        cfg = RunConfig.from_dict(json.loads((args.dsrl_run / "config.json").read_text()))
    else:
        cfg = build_config("cpu", task=task.name, algo="dsrl")
    cfg = apply_overrides(cfg, {"train.compile": "none"})
    scale = cfg.dsrl.noise_action_scale
    rows = []

    def score(rule: str, actor, spread: float | None = None) -> None:
        result = evaluate(task, actor, normalizer, args.episodes, args.envs, args.seed, "ode")
        rows.append({"rule": rule, "success_rate": result["eval/success_rate"], "episodes": result["eval/episodes"],
                     "return": result["eval/return"], **({"noise_std": spread} if spread is not None else {})})
        print(f"{rule:20s} success {result['eval/success_rate']:.3f} on {result['eval/episodes']} episodes"
              + (f"  (noise std {spread:.3f})" if spread is not None else ""), flush=True)

    score("gaussian", policy, 1.0)
    obs = torch.rand(4096, task.obs_dim, generator=torch.Generator().manual_seed(0)) * 2 - 1  # normalised states
    spreads = []
    for k in range(args.inits):
        torch.manual_seed(k)
        dsrl = make_algorithm(policy, cfg, training=False)
        with torch.no_grad():
            spreads.append(float(dsrl.noise_policy(obs)[0].std()))
        score(f"dsrl-fresh/{k}", dsrl, spreads[-1])
    score("gaussian-clipped", FixedNoise(policy, lambda shape, g: torch.randn(shape, generator=g).clamp(-scale, scale)),
          float(torch.randn(100_000).clamp(-scale, scale).std()))
    sigma = float(np.mean(spreads))
    score("gaussian-scaled", FixedNoise(policy, lambda shape, g: sigma * torch.randn(shape, generator=g)), sigma)
    print(json.dumps({"bc": str(args.bc), "episodes": args.episodes, "seed": args.seed, "noise_scale": scale,
                      "rows": rows}))


if __name__ == "__main__":
    main()
