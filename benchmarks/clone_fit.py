"""How closely a run's actor fits its success buffer, checkpoint by checkpoint: the flow-matching loss of each
checkpoint's actor on chunks from the run's success buffer and on chunks from the rest of its replay.

The loss is the actor's own BC loss (flow matching, or the diffusion epsilon loss). A BC actor that clones a handful of successful steps (QC with a success buffer opened by one short episode) drives
the first loss down while the second climbs: it memorises one trajectory and forgets the states it visits. Every
checkpoint is scored on the same chunks (those of the last checkpoint's buffer, which holds every earlier step while
the buffer has not wrapped) with the same noise and times, so the rows differ only by the actor.

    python benchmarks/clone_fit.py RUN_DIR [--bc BC_RUN] [--chunks 2048]

Prints one row per checkpoint (and the BC start's actor with --bc) and the JSON of all rows last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ogpo.buffers import ReplayBuffer
from ogpo.config import RunConfig
from ogpo.envs.registry import task_from_metadata
from ogpo.policies import task_policy
from ogpo.train.checkpoint import load_checkpoint


@torch.no_grad()
def cloning_loss(policy, obs: torch.Tensor, actions: torch.Tensor, seed: int = 0, draws: int = 8) -> float:
    """The policy's own BC loss (`bc_loss`) on chunks obs [B, O], actions [B, H*A], averaged over `draws` seeded
    draws of its noise and times, so every actor is scored on the same draws."""
    total = 0.0
    for draw in range(draws):
        torch.manual_seed(seed + draw)
        total += float(policy.bc_loss(obs, actions))
    return total / draws


def load_actor(checkpoint: Path):
    """The actor (the GCP) of a checkpoint, or of a run's newest one, and the run's config."""
    meta, states = load_checkpoint(checkpoint, groups=("policy",))
    cfg = RunConfig.from_dict(meta["config"])
    policy = task_policy(task_from_metadata(meta["task"]), cfg.policy)
    policy.load_state_dict(states["policy"])
    return policy.eval(), cfg


def run_chunks(checkpoint: Path, horizon: int, gamma: float, chunks: int, seed: int) -> dict:
    """Chunks of the checkpoint's replay buffer: `chunks` starting at success-buffer steps and as many starting at
    its other stored steps (obs [B, O], actions [B, H*A] in the actor's normalised units)."""
    _, states = load_checkpoint(checkpoint, groups=("buffer",))
    state = states["buffer"]
    rows, capacity = int(state["count"].numel()), int(state["row_capacity"])
    replay = ReplayBuffer(rows, rows * capacity, state["obs"].shape[-1], state["actions"].shape[-1])
    replay.load_state_dict(state)
    torch.manual_seed(seed)
    success = replay.sample(chunks, horizon, gamma, successful_only=True)
    success_steps, stored = replay.num_successful, len(replay)
    # A full row holds a step in every slot; a row that has not wrapped, in its first `count` slots.
    held = torch.arange(replay.row_capacity)[None] < replay.count.clamp(max=replay.row_capacity)[:, None]  # [R, C]
    replay.success = held & ~replay.success  # the success sampler now draws from every other stored step
    other = replay.sample(chunks, horizon, gamma, successful_only=True)
    return {"success_obs": success.obs, "success_actions": success.actions, "other_obs": other.obs,
            "other_actions": other.actions, "success_steps": success_steps, "stored": stored}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a fine-tuning run directory (its checkpoints/ are read)")
    parser.add_argument("--bc", type=Path, help="the BC run it started from, scored on the same chunks")
    parser.add_argument("--chunks", type=int, default=2048)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    checkpoints = sorted((p for p in (args.run / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    last_policy, cfg = load_actor(checkpoints[-1])
    data = run_chunks(checkpoints[-1], last_policy.horizon, cfg.critic.discount, args.chunks, args.seed)
    print(f"{args.run}: {data['success_steps']} success-buffer steps of {data['stored']} stored "
          f"(checkpoint {checkpoints[-1].name}); flow-matching loss on {len(data['success_obs'])} success and "
          f"{len(data['other_obs'])} other replay chunks")
    rows = []
    actors = ([("bc start", args.bc)] if args.bc else []) + [(p.name, p) for p in checkpoints]
    for name, path in actors:
        policy = load_actor(path)[0]
        row = {"checkpoint": name, "success_loss": cloning_loss(policy, data["success_obs"], data["success_actions"]),
               "other_loss": cloning_loss(policy, data["other_obs"], data["other_actions"])}
        rows.append(row)
        print(f"  {name:>10}: success chunks {row['success_loss']:.3f}   other replay chunks {row['other_loss']:.3f}")
    print(json.dumps({"run": str(args.run), "success_steps": data["success_steps"], "rows": rows}))


if __name__ == "__main__":
    main()
