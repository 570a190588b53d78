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

Every method
------------
`--sections methods` times `update_critic` and `update_actor` of every off-policy method in `ogpo algos` (same
preset, same random replay; Cal-QL on its own Monte-Carlo-return buffer), as medians, with each one's cost
relative to OGPO+. One env step costs `train.utd` critic updates and `train.utd / actor_update_every` actor
updates (the method's preset says which). DPPO learns from its own rollouts, not from replay: its cost per env
step is measured by `benchmarks/env_speed.py`, which times the whole online loop for every method.

Compiled networks
-----------------
`--sections compile` times the OGPO+ actor and critic updates with `train.compile` none (eager), inductor
(the networks and each loss as one torch.compile graph) and, on CUDA, cudagraphs (inductor's reduce-overhead mode
on the networks), all in the same run, and prints the speed-up against eager. Compilation happens in the untimed
warm-up calls.

Learner cost per env step
-------------------------
`--sections step` times OGPO+'s critic update, actor update and acting call for each of STEP_VARIANTS (the
earlier and the authors' recipe; fp32 and bf16; eager and compiled) in interleaved rounds, and combines them
into the learner's cost per env step at the preset's UTD, envs and chunk length.

Usage: python benchmarks/update_throughput.py [--presets cpu,paper] [--sections core,methods,compile,step]
       [--methods ogpo+,qc,...] [--repeats N] [--device cpu|cuda] [--threads T] [--verify-flops]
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

from ogpo.algos import ALGORITHMS, make_algorithm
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


def fill_replay(device: torch.device, algo=None, rows: int = 8, steps: int = 600, seed: int = 0) -> ReplayBuffer:
    """Random transitions in rows parallel env streams; episodes end w.p. 1/50 per step, half of them successful.
    With `algo`, the buffer is the one its online loop would use (`make_replay`, e.g. Cal-QL's)."""
    gen = torch.Generator().manual_seed(seed)
    if algo is not None and hasattr(algo, "make_replay"):
        replay = algo.make_replay(rows, rows * steps, OBS_DIM, ACT_DIM)
    else:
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
    algo, replay = build(preset, "ogpo+", device)
    cfg = algo.cfg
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


def build(preset: str, algo: str, device: torch.device, compile_mode: str = "none", overrides: dict | None = None):
    torch.manual_seed(0)
    cfg = build_config(preset, task=TASK, algo=algo, overrides={"train.device": device.type, "train.compile": compile_mode,
                                                                 **(overrides or {})})
    built = make_algorithm(make_policy(OBS_DIM, ACT_DIM, cfg.policy), cfg, device=str(device))
    return built, fill_replay(device, built)


def update_medians(algo, replay: ReplayBuffer, device: torch.device, repeats: int, warmup: int) -> dict[str, float]:
    """Median ms of `update_critic` and `update_actor`, each round timing both back to back."""
    times: dict[str, list[float]] = {"critic": [], "actor": []}
    for i in range(warmup + repeats):
        critic_s = time_once(lambda: algo.update_critic(replay), device)
        actor_s = time_once(lambda: algo.update_actor(replay), device)
        if i >= warmup:
            times["critic"].append(critic_s)
            times["actor"].append(actor_s)
    return {k: statistics.median(v) * 1e3 for k, v in times.items()}


def run_methods(preset: str, names: list[str], device: torch.device, repeats: int, warmup: int) -> list[dict]:
    """Critic and actor update medians of every off-policy method, and the cost of one env step at its preset."""
    print(f"\n=== every method, preset {preset}: median ms per update ({repeats} repeats after {warmup} warm-up) ===")
    print(f"  {'method':<10}{'critic ms':>11}{'actor ms':>10}{'utd':>6}{'actor every':>13}{'ms / env step':>15}"
          f"{'vs ogpo+':>10}")
    rows = []
    for name in names:
        algo, replay = build(preset, name, device)
        ms = update_medians(algo, replay, device, repeats, warmup)
        t = algo.cfg.train
        per_step = t.utd * (ms["critic"] + ms["actor"] / t.actor_update_every)
        rows.append({"method": name, "critic_ms": round(ms["critic"], 3), "actor_ms": round(ms["actor"], 3),
                     "utd": t.utd, "actor_update_every": t.actor_update_every, "ms_per_env_step": round(per_step, 3)})
    base = next((r["ms_per_env_step"] for r in rows if r["method"] == "ogpo+"), None)
    for r in rows:
        rel = f"{r['ms_per_env_step'] / base:.2f}x" if base else ""
        print(f"  {r['method']:<10}{r['critic_ms']:>11.2f}{r['actor_ms']:>10.2f}{r['utd']:>6g}"
              f"{r['actor_update_every']:>13}{r['ms_per_env_step']:>15.2f}{rel:>10}")
    return rows


def run_compile(preset: str, modes: list[str], device: torch.device, repeats: int, warmup: int) -> list[dict]:
    """OGPO+ update medians per `train.compile` mode in one run, with the speed-up over eager."""
    print(f"\n=== compiled networks, preset {preset}, ogpo+: median ms ({repeats} repeats after {warmup} warm-up "
          f"calls, which include compilation) ===")
    rows = []
    for mode in modes:
        start = time.perf_counter()
        algo, replay = build(preset, "ogpo+", device, mode)
        ms = update_medians(algo, replay, device, repeats, warmup)
        rows.append({"compile": mode, "actor_ms": round(ms["actor"], 3), "critic_ms": round(ms["critic"], 3),
                     "setup_and_warmup_s": round(time.perf_counter() - start - (ms["actor"] + ms["critic"]) * repeats / 1e3, 1)})
    eager = rows[0]
    for r in rows:
        print(f"  {r['compile']:<11} actor {r['actor_ms']:>9.2f} ms ({eager['actor_ms'] / r['actor_ms']:.2f}x)   critic "
              f"{r['critic_ms']:>8.2f} ms ({eager['critic_ms'] / r['critic_ms']:.2f}x)   set-up + warm-up "
              f"{r['setup_and_warmup_s']:.1f} s")
    return rows


# The recipe before ogpo matched the authors' code (one SDE sample per chunk, half success-buffer critic batches),
# the authors' recipe, and the authors' recipe with bf16 hidden layers (`train.precision`), eager and compiled.
STEP_VARIANTS: dict[str, dict] = {
    "legacy recipe, fp32": {"actor.act_best_of_n": 1, "critic.success_batch": "half"},
    "authors' recipe, fp32": {},
    "authors' recipe, fp32, inductor": {"train.compile": "inductor"},
    "authors' recipe, bf16": {"train.precision": "bf16"},
    "authors' recipe, bf16, inductor": {"train.precision": "bf16", "train.compile": "inductor"},
}


def run_env_step(preset: str, device: torch.device, repeats: int, warmup: int) -> list[dict]:
    """Learner cost per env step of OGPO+ at `preset`: train.utd critic and actor updates plus acting, where one
    `act` call on train.num_envs observations serves num_envs * H env steps, for each of STEP_VARIANTS.

    Every round times each variant once, in turn, so a change of load on a shared machine reaches all variants
    alike and their ratios stay comparable; compilation happens in the untimed warm-up rounds."""
    print(f"\n=== learner cost per env step, preset {preset}, ogpo+: medians over {repeats} interleaved rounds after "
          f"{max(warmup, 3)} ===")
    built = {label: build(preset, "ogpo+", device, overrides=overrides) for label, overrides in STEP_VARIANTS.items()}
    times = {label: {"critic": [], "actor": [], "act": []} for label in built}
    for i in range(max(warmup, 3) + repeats):
        for label, (algo, replay) in built.items():
            obs = replay.sample_obs(algo.cfg.train.num_envs)
            round_s = {"critic": time_once(lambda: algo.update_critic(replay), device),
                       "actor": time_once(lambda: algo.update_actor(replay), device),
                       "act": time_once(lambda: algo.act(obs, "sde"), device)}
            if i >= max(warmup, 3):
                for key, seconds in round_s.items():
                    times[label][key].append(seconds)
    rows = []
    for label, (algo, _) in built.items():
        ms = {key: statistics.median(v) * 1e3 for key, v in times[label].items()}
        t, horizon = algo.cfg.train, algo.policy.horizon
        per_step = t.utd * (ms["critic"] + ms["actor"] / t.actor_update_every) + ms["act"] / (t.num_envs * horizon)
        rows.append({"variant": label, "critic_ms": round(ms["critic"], 3), "actor_ms": round(ms["actor"], 3),
                     "act_ms": round(ms["act"], 3), "ms_per_env_step": round(per_step, 3)})
    base = rows[0]["ms_per_env_step"]
    print(f"  {'variant':<34}{'critic ms':>11}{'actor ms':>10}{'act ms':>9}{'ms / env step':>15}{'vs legacy':>11}")
    for r in rows:
        print(f"  {r['variant']:<34}{r['critic_ms']:>11.2f}{r['actor_ms']:>10.2f}{r['act_ms']:>9.2f}"
              f"{r['ms_per_env_step']:>15.2f}{base / r['ms_per_env_step']:>10.2f}x")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="cpu,paper", help="comma-separated presets (default cpu,paper)")
    parser.add_argument("--repeats", type=int, default=0,
                        help=f"timed repeats per measurement (default per preset: {DEFAULT_REPEATS})")
    parser.add_argument("--warmup", type=int, default=None, help=f"untimed calls first (default {DEFAULT_WARMUP})")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 keeps torch's default)")
    parser.add_argument("--sections", default="core,methods,compile,step",
                        help="core: OGPO+ breakdown vs matmul speed; methods: every method; compile: eager vs compiled; "
                             "step: learner cost per env step, legacy vs authors' recipe, fp32 vs bf16")
    parser.add_argument("--methods", default="all", help="comma-separated methods for --sections methods (default all)")
    parser.add_argument("--verify-flops", action="store_true",
                        help="also count GEMM FLOPs of one update with torch's FlopCounterMode")
    parser.add_argument("--peak-tflops", type=float, default=0.0,
                        help="the device's nominal dense matmul peak (e.g. H100 SXM: 494.7 TF32, 989.4 bf16) to also "
                             "print each update's fraction of it")
    parser.add_argument("--tf32", action="store_true",
                        help="TF32 matmuls (torch.set_float32_matmul_precision('high')) for updates and the reference")
    args = parser.parse_args()
    if args.tf32:
        torch.set_float32_matmul_precision("high")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda but torch.cuda.is_available() is False")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"ogpo update throughput on {name}; torch {torch.__version__}; task {TASK} (obs {OBS_DIM}, act {ACT_DIM}); "
          f"fp32 matmul precision {torch.get_float32_matmul_precision()}; medians quoted")
    sections = {x.strip() for x in args.sections.split(",")}
    methods = [m for m in ALGORITHMS if m != "dppo"] if args.methods == "all" else args.methods.split(",")
    modes = ["none", "inductor"] + (["cudagraphs"] if device.type == "cuda" else [])
    summaries = []
    for preset in (p.strip() for p in args.presets.split(",") if p.strip()):
        repeats = args.repeats or DEFAULT_REPEATS.get(preset, 3)
        warmup = args.warmup if args.warmup is not None else DEFAULT_WARMUP.get(preset, 1)
        summary: dict = {"preset": preset}
        if "core" in sections:
            summary.update(run_preset(preset, args, device))
        if "methods" in sections:
            summary["methods"] = run_methods(preset, methods, device, repeats, warmup)
        if "compile" in sections:
            summary["compile"] = run_compile(preset, modes, device, repeats, max(warmup, 3))
        if "step" in sections:
            summary["env_step"] = run_env_step(preset, device, repeats, warmup)
        summaries.append(summary)
    if args.peak_tflops > 0:
        for s in summaries:
            for update in ("actor", "critic"):
                if update in s:
                    s[update]["fraction_of_peak"] = round(s[update]["gflops"] / 1e3 / args.peak_tflops, 5)
                    print(f"  {s['preset']} {update} update: {s[update]['gflops'] / 1e3:.1f} TFLOP/s = "
                          f"{s[update]['fraction_of_peak']:.3f} of the nominal {args.peak_tflops:g} TFLOP/s")
    print()
    for s in summaries:
        print(json.dumps(s, sort_keys=True))


if __name__ == "__main__":
    main()
