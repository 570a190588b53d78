"""Throughput of one OGPO+ actor update and one critic update, against the matmul speed of the same GEMMs.

What is timed
-------------
For each preset (`cpu`, `paper`; task cube-single, algo ogpo+) the script builds
`algo = make_algorithm(make_policy(obs, act, cfg.policy), cfg)` and a `ReplayBuffer` of random transitions, a
fraction of whose episodes end in success (so the OGPO+ success-buffer paths run: the actor's BC term and the
success-buffer part of the critic batch). It then reports the median wall time over `--repeats` rounds, after
`--warmup` untimed rounds, of

* `algo.update_actor(replay)`  and  `algo.update_critic(replay)`,

and a breakdown in which each stage of those updates is re-run on its own with the same library calls
(chain sampling, critic scoring, log-prob forward / backward, BC forward+backward, optimiser step + EMA for the
actor; batch sampling, next-action sampling, target-critic forward, critic forward / backward, optimiser step +
EMA for the critic). Each round times a full update and then its stages back to back. "other" is the full
update minus the sum of its stages (replay sampling, advantages, finiteness checks, Python overhead); a small
negative value is timing noise. On CUDA every timer reading is preceded by `torch.cuda.synchronize()`.
On a machine shared with other jobs, multi-threaded BLAS degrades badly; `--threads 1` gives steadier figures.

How FLOPs are counted
---------------------
Only matrix multiplies are counted, analytically from the layer shapes (2*rows*in*out per Linear, times M for
the critic ensemble's batched matmuls), a backward pass counting 2x its forward (input- and weight-gradient
GEMMs; the first layer's input gradient is counted although autograd skips it, which overstates by < 3%):

* velocity MLP on R latent rows: x_in [R, D->W], obs_in [R_obs, O->W], time_in [R_t, 32->W],
  (L-1) x [R, W->W], out [R, W->D]. obs/time terms are computed once per distinct obs / time and broadcast.
* actor update  = chain sampling:  K steps x velocity on N*G rows (no grad)
                + critic scoring:  M-head ensemble on N*G final actions (no grad)
                + log-prob:        velocity on N*G*K rows, forward + backward
                + BC term:         velocity on bc_batch rows, forward + backward (when bc_weight > 0)
* critic update = next-action sampling: K steps x velocity on B_c rows (no grad)
                + target critic forward on B_c rows
                + critic forward + backward on B_c rows
  where B_c is the size of the batch `Algorithm.sample_critic_batch` returns (read off one call).

Matmul reference: every distinct GEMM above is timed on its own in the same run with torch.mm (torch.bmm for
the ensemble), using the operand layouts autograd uses (forward x @ W^T, input grad g @ W, weight grad g^T @ x).
The reference time of an update is the sum of its GEMM times, so its "matmul GFLOP/s" is what a perfect
implementation spending time only in those same GEMMs would reach; "fraction" = achieved / matmul GFLOP/s.
The target is a fraction of at least 0.5.

Usage: python benchmarks/update_throughput.py [--presets cpu,paper] [--repeats N] [--device cpu|cuda]
       [--threads T] [--verify-flops]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import dataclass
from typing import Callable

import torch

from ogpo.algos import make_algorithm
from ogpo.algos.ogpo import group_advantages, ppo_clip_loss
from ogpo.buffers import ReplayBuffer
from ogpo.config import RunConfig, build_config
from ogpo.critics import critic_loss, ema_update, td_target
from ogpo.policies import make_policy

TASK = "cube-single"
DEFAULT_REPEATS = {"cpu": 20, "paper": 3}  # REFERENCE: a paper-scale actor update takes ~7.5 s on 2 CPU cores
DEFAULT_WARMUP = {"cpu": 3, "paper": 1}

try:
    from ogpo.envs.registry import get_task

    _task = get_task(TASK)
    OBS_DIM, ACT_DIM = _task.obs_dim, _task.act_dim
except Exception:  # registry or a suite module still being written: cube-single's known dims
    OBS_DIM, ACT_DIM = 28, 5


# ----------------------------------------------------------------------------------------------- timing


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_once(fn: Callable[[], object], device: torch.device) -> float:
    """Seconds taken by fn(), synchronised on CUDA."""
    sync(device)
    start = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - start


def median_time(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    return statistics.median(time_once(fn, device) for _ in range(repeats))


# ----------------------------------------------------------------------------------------------- GEMM model


@dataclass(frozen=True)
class Gemm:
    """One layer's matmul: [heads x] [rows, in] -> [rows, out]; `backward` adds the two gradient GEMMs."""

    rows: int
    in_dim: int
    out_dim: int
    heads: int = 0  # 0: torch.mm (nn.Linear); M: torch.bmm over M ensemble heads
    backward: bool = False

    @property
    def flops(self) -> int:
        return 2 * max(self.heads, 1) * self.rows * self.in_dim * self.out_dim * (3 if self.backward else 1)


def velocity_gemms(cfg: RunConfig, rows: int, obs_rows: int, time_rows: int, backward: bool) -> list[Gemm]:
    """The ConditionalMLP of the flow policy (policies/base.py) on `rows` latents."""
    p, chunk = cfg.policy, cfg.policy.horizon * ACT_DIM
    w = p.hidden_dim
    layers = [Gemm(rows, chunk, w), Gemm(obs_rows, OBS_DIM, w), Gemm(time_rows, p.time_embed_dim, w)]
    layers += [Gemm(rows, w, w)] * (p.num_layers - 1) + [Gemm(rows, w, chunk)]
    return [Gemm(g.rows, g.in_dim, g.out_dim, 0, backward) for g in layers]


def critic_gemms(cfg: RunConfig, rows: int, backward: bool) -> list[Gemm]:
    """The M-head critic ensemble (critics.py) on `rows` (obs, chunk) pairs."""
    c, m = cfg.critic, cfg.critic.num_critics
    dims = [OBS_DIM + cfg.policy.horizon * ACT_DIM] + [c.hidden_dim] * c.num_layers + [1]
    return [Gemm(rows, i, o, m, backward) for i, o in zip(dims, dims[1:])]


def actor_stages(cfg: RunConfig) -> dict[str, list[Gemm]]:
    a, k = cfg.actor, cfg.policy.denoising_steps
    chains = a.num_states * a.group_size
    stages = {
        "chain sampling": velocity_gemms(cfg, chains, a.num_states, 1, False) * k,
        "critic scoring": critic_gemms(cfg, chains, False),
        "log-prob fwd+bwd": velocity_gemms(cfg, chains * k, a.num_states, k, True),
    }
    if a.bc_weight > 0:
        stages["BC fwd+bwd"] = velocity_gemms(cfg, a.bc_batch_size, a.bc_batch_size, a.bc_batch_size, True)
    return stages


def critic_stages(cfg: RunConfig, b: int) -> dict[str, list[Gemm]]:
    """b: rows of the critic batch (replay plus success-buffer part), as `Algorithm.sample_critic_batch` draws it."""
    return {
        "next-action sampling": velocity_gemms(cfg, b, b, 1, False) * cfg.policy.denoising_steps,
        "target-critic fwd": critic_gemms(cfg, b, False),
        "critic fwd+bwd": critic_gemms(cfg, b, True),
    }


def gemm_call(kind: str, g: Gemm, device: torch.device) -> Callable[[], torch.Tensor]:
    """A closure running one GEMM of layer g with fresh random operands in autograd's layouts.

    kind: "fwd" (x @ W^T), "dgrad" (input grad g_y @ W) or "wgrad" (weight grad g_y^T @ x).
    nn.Linear keeps W as [out, in] and uses torch.mm; EnsembleLinear keeps W as [M, in, out] and uses torch.bmm.
    """
    r, i, o, m = g.rows, g.in_dim, g.out_dim, g.heads

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, device=device)

    if m == 0:
        if kind == "fwd":
            x, w = rand(r, i), rand(o, i)
            return lambda: torch.mm(x, w.t())
        if kind == "dgrad":
            gy, w = rand(r, o), rand(o, i)
            return lambda: torch.mm(gy, w)
        gy, x = rand(r, o), rand(r, i)
        return lambda: torch.mm(gy.t(), x)
    if kind == "fwd":
        x, w = rand(m, r, i), rand(m, i, o)
        return lambda: torch.bmm(x, w)
    if kind == "dgrad":
        gy, w = rand(m, r, o), rand(m, i, o)
        return lambda: torch.bmm(gy, w.transpose(1, 2))
    x, gy = rand(m, r, i), rand(m, r, o)
    return lambda: torch.bmm(x.transpose(1, 2), gy)


class MatmulReference:
    """Measured median seconds of each distinct GEMM (forward, input grad, weight grad), cached by shape."""

    def __init__(self, device: torch.device, repeats: int):
        self.device, self.repeats = device, repeats
        self.cache: dict[tuple, float] = {}

    def _seconds(self, kind: str, g: Gemm) -> float:
        key = (kind, g.heads, g.rows, g.in_dim, g.out_dim)
        if key not in self.cache:
            with torch.no_grad():
                self.cache[key] = median_time(gemm_call(kind, g, self.device), self.device, self.repeats, warmup=1)
        return self.cache[key]

    def seconds(self, g: Gemm) -> float:
        kinds = ("fwd", "dgrad", "wgrad") if g.backward else ("fwd",)
        return sum(self._seconds(k, g) for k in kinds)

    def stage_seconds(self, gemms: list[Gemm]) -> float:
        return sum(self.seconds(g) for g in gemms)


# ----------------------------------------------------------------------------------------------- set-up


def fill_replay(device: torch.device, rows: int = 8, steps: int = 600, seed: int = 0) -> ReplayBuffer:
    """Random transitions in rows parallel env streams; episodes end w.p. 1/50 per step, half of them successful."""
    gen = torch.Generator().manual_seed(seed)
    replay = ReplayBuffer(rows, rows * steps, OBS_DIM, ACT_DIM, device)
    ids = torch.arange(rows, device=device)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen).to(device)

    for _ in range(steps):
        terminated = rand(rows) < 1 / 50
        success = terminated & (rand(rows) < 0.5)
        replay.add(ids, torch.randn(rows, OBS_DIM, generator=gen).to(device), rand(rows, ACT_DIM) * 2 - 1,
                   -torch.ones(rows, device=device), terminated, torch.zeros_like(terminated),
                   torch.randn(rows, OBS_DIM, generator=gen).to(device), success)
    if replay.num_successful == 0:
        raise RuntimeError("random fill produced no successful episode; change the seed")
    return replay


# ----------------------------------------------------------------------------------------------- breakdowns


def actor_stage_times(algo, replay: ReplayBuffer, device: torch.device) -> dict[str, float]:
    """Seconds of each actor-update stage once, re-run with the same calls as OGPO.update_actor."""
    cfg, a = algo.cfg, algo.cfg.actor
    obs = replay.sample(a.num_states, algo.policy.horizon, cfg.critic.discount).obs
    bc = replay.sample(a.bc_batch_size, algo.policy.horizon, cfg.critic.discount, successful_only=True)
    box: dict = {}

    def sample():
        box["chain"] = algo.policy_target.sample_chain(obs, a.group_size, "sde")

    def score():
        box["q"] = algo.score_chains(obs, box["chain"].actions)

    def logprob_fwd():
        adv = group_advantages(box["q"], a.advantage, cfg.critic.target_aggregation, a.drop_negative, a.group_std_norm)
        log_prob = algo.policy.chain_log_prob(obs, box["chain"].latents)
        box["loss"] = ppo_clip_loss(log_prob, box["chain"].log_prob, adv, a.clip_eps)[0]

    def bc_fwd_bwd():
        (a.bc_weight * algo.policy.bc_loss(bc.obs, bc.actions)).backward()

    def opt_step():
        torch.nn.utils.clip_grad_norm_(algo.policy.parameters(), a.grad_clip)
        algo.actor_opt.step()
        ema_update(algo.policy_target, algo.policy, a.tau)

    algo.actor_opt.zero_grad(set_to_none=True)
    stages = [("chain sampling", sample), ("critic scoring", score), ("log-prob fwd", logprob_fwd),
              ("log-prob bwd", lambda: box["loss"].backward())]
    if a.bc_weight > 0:
        stages.append(("BC fwd+bwd", bc_fwd_bwd))
    stages.append(("optimiser step+EMA", opt_step))
    out = {name: time_once(fn, device) for name, fn in stages}
    out["log-prob fwd+bwd"] = out["log-prob fwd"] + out["log-prob bwd"]
    return out


def critic_stage_times(algo, replay: ReplayBuffer, device: torch.device) -> dict[str, float]:
    """Seconds of each critic-update stage once, re-run with the same calls as Algorithm.update_critic."""
    c = algo.cfg.critic
    box: dict = {}

    def batch():
        box["b"] = algo.sample_critic_batch(replay)

    @torch.no_grad()
    def next_actions():
        box["a2"] = algo.policy_target.sample(box["b"].next_obs, c.target_sample_mode)

    @torch.no_grad()
    def target():
        b = box["b"]
        box["y"] = td_target(b.reward_sum, b.bootstrap, algo.critic_target(b.next_obs, box["a2"]), c.target_aggregation)

    def fwd():
        box["loss"] = critic_loss(algo.critic(box["b"].obs, box["b"].actions), box["y"])

    def bwd():
        algo.critic_opt.zero_grad(set_to_none=True)
        box["loss"].backward()

    def opt_step():
        algo.critic_opt.step()
        ema_update(algo.critic_target, algo.critic, c.tau)

    stages = [("batch sampling", batch), ("next-action sampling", next_actions), ("target-critic fwd", target),
              ("critic fwd", fwd), ("critic bwd", bwd), ("optimiser step+EMA", opt_step)]
    out = {name: time_once(fn, device) for name, fn in stages}
    out["critic fwd+bwd"] = out["critic fwd"] + out["critic bwd"]
    return out


def timed_rounds(algo, replay: ReplayBuffer, device: torch.device, repeats: int, warmup: int) -> dict[str, dict]:
    """Median seconds of the full updates and of their stages; each round times all of them back to back, so
    a load change on a shared machine hits the full update and its breakdown alike."""
    rounds: dict[str, dict[str, list[float]]] = {"actor": {}, "critic": {}}
    for i in range(warmup + repeats):
        times = {
            "actor": {"total": time_once(lambda: algo.update_actor(replay), device), **actor_stage_times(algo, replay, device)},
            "critic": {"total": time_once(lambda: algo.update_critic(replay), device), **critic_stage_times(algo, replay, device)},
        }
        if i >= warmup:
            for update, parts in times.items():
                for name, dt in parts.items():
                    rounds[update].setdefault(name, []).append(dt)
    return {update: {k: statistics.median(v) for k, v in parts.items()} for update, parts in rounds.items()}


def counted_flops(fn: Callable[[], object]) -> int:
    """GEMM FLOPs torch itself counts for one call (cross-check of the analytical count)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


# ----------------------------------------------------------------------------------------------- report


def gflops(flops: float, seconds: float) -> float:
    return flops / seconds / 1e9 if seconds > 0 else float("nan")


def print_table(title: str, total_s: float, breakdown: dict[str, float], stages: dict[str, list[Gemm]],
                ref: MatmulReference, order: list[str]) -> dict:
    """One update's table; returns its summary numbers."""
    flops = sum(g.flops for gs in stages.values() for g in gs)
    ref_s = sum(ref.stage_seconds(gs) for gs in stages.values())
    achieved, peak = gflops(flops, total_s), gflops(flops, ref_s)
    print(f"\n  {title}: {total_s * 1e3:.1f} ms  |  {flops / 1e9:.2f} GFLOP  |  {achieved:.1f} GFLOP/s achieved  |  "
          f"{peak:.1f} GFLOP/s matmul  |  fraction {achieved / peak:.2f}  "
          f"({'meets' if achieved / peak >= 0.5 else 'BELOW'} the 0.5 target)")
    print(f"    {'stage':<22}{'ms':>10}{'% upd':>8}{'GFLOP':>9}{'GFLOP/s':>10}{'matmul':>10}{'frac':>7}")
    staged = 0.0
    for name in order:
        if name not in breakdown:
            continue
        t = breakdown[name]
        sub = name.endswith((" fwd", " bwd")) and name.rsplit(" ", 1)[0] + " fwd+bwd" in breakdown
        if not sub:
            staged += t
        label = ("  - " if sub else "") + name
        if name in stages:
            f, r = sum(g.flops for g in stages[name]), ref.stage_seconds(stages[name])
            cols = f"{f / 1e9:>9.2f}{gflops(f, t):>10.1f}{gflops(f, r):>10.1f}{r / t:>7.2f}"
        else:
            cols = f"{'':>9}{'':>10}{'':>10}{'':>7}"
        print(f"    {label:<22}{t * 1e3:>10.1f}{100 * t / total_s:>7.1f}%{cols}")
    other = total_s - staged
    print(f"    {'other (overhead)':<22}{other * 1e3:>10.1f}{100 * other / total_s:>7.1f}%")
    return {"ms": round(total_s * 1e3, 3), "gflop": round(flops / 1e9, 4), "gflops": round(achieved, 2),
            "matmul_gflops": round(peak, 2), "fraction": round(achieved / peak, 4),
            "breakdown_ms": {k: round(v * 1e3, 3) for k, v in breakdown.items()}}


def load_average() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run_preset(preset: str, args: argparse.Namespace, device: torch.device) -> dict:
    repeats = args.repeats or DEFAULT_REPEATS.get(preset, 3)
    warmup = args.warmup if args.warmup is not None else DEFAULT_WARMUP.get(preset, 1)
    torch.manual_seed(0)
    cfg = build_config(preset, task=TASK, algo="ogpo+", overrides={"train.device": device.type})
    algo = make_algorithm(make_policy(OBS_DIM, ACT_DIM, cfg.policy), cfg, device=str(device))
    replay = fill_replay(device)
    critic_rows = len(algo.sample_critic_batch(replay).reward_sum)
    p, c, a = cfg.policy, cfg.critic, cfg.actor
    print(f"\n=== preset {preset}: policy {p.num_layers}x{p.hidden_dim}, K={p.denoising_steps}, D={p.horizon * ACT_DIM}; "
          f"critic M={c.num_critics} x {c.num_layers}x{c.hidden_dim}; N={a.num_states}, G={a.group_size}, "
          f"bc_batch={a.bc_batch_size if a.bc_weight > 0 else 0}, critic batch={critic_rows}; "
          f"{repeats} repeats after {warmup} warm-up; load average {load_average()} ===")

    medians = timed_rounds(algo, replay, device, repeats, warmup)
    ref = MatmulReference(device, max(3, repeats))
    summary = {"preset": preset, "device": str(device), "threads": torch.get_num_threads(), "repeats": repeats}
    actor, critic = medians["actor"], medians["critic"]
    summary["actor"] = print_table("actor update", actor.pop("total"), actor, actor_stages(cfg), ref,
                                   ["chain sampling", "critic scoring", "log-prob fwd+bwd", "log-prob fwd",
                                    "log-prob bwd", "BC fwd+bwd", "optimiser step+EMA"])
    summary["critic"] = print_table("critic update", critic.pop("total"), critic, critic_stages(cfg, critic_rows), ref,
                                    ["batch sampling", "next-action sampling", "target-critic fwd", "critic fwd+bwd",
                                     "critic fwd", "critic bwd", "optimiser step+EMA"])
    summary["load_average_end"] = load_average()
    print(f"  (load average at the end: {summary['load_average_end']}; on a shared machine compare runs with --threads 1)")
    if args.verify_flops:
        for name, fn, stages in [("actor", lambda: algo.update_actor(replay), actor_stages(cfg)),
                                 ("critic", lambda: algo.update_critic(replay), critic_stages(cfg, critic_rows))]:
            model = sum(g.flops for gs in stages.values() for g in gs)
            print(f"  flop check {name}: analytical {model / 1e9:.3f} GFLOP, torch FlopCounterMode "
                  f"{counted_flops(fn) / 1e9:.3f} GFLOP (it skips first-layer input grads)")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="cpu,paper", help="comma-separated presets (default cpu,paper)")
    parser.add_argument("--repeats", type=int, default=0,
                        help=f"timed repeats per measurement (default per preset: {DEFAULT_REPEATS})")
    parser.add_argument("--warmup", type=int, default=None, help=f"untimed calls first (default {DEFAULT_WARMUP})")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 keeps torch's default)")
    parser.add_argument("--verify-flops", action="store_true",
                        help="also count GEMM FLOPs of one update with torch's FlopCounterMode")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda but torch.cuda.is_available() is False")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"ogpo update throughput on {name}; torch {torch.__version__}; task {TASK} (obs {OBS_DIM}, act {ACT_DIM}); "
          f"medians quoted")
    summaries = [run_preset(p.strip(), args, device) for p in args.presets.split(",") if p.strip()]
    print()
    for s in summaries:
        print(json.dumps(s, sort_keys=True))


if __name__ == "__main__":
    main()
