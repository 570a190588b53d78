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

Baselines' learner cost
-----------------------
`--sections learner-cost --task lift` does the same for OGPO+ and the compared off-policy baselines (QC, DSRL,
EXPO; `--methods` picks others), each at its own cpu-preset settings for that task, eager and with
`train.compile inductor`, every (method, compile) arm timed once per round in turn, and prints each method's cost
per env step against OGPO+'s at the same compile setting, with the GEMM GFLOP per env step torch counts for one
eager update and acting call of each. `--json PATH` writes it (`docs/results/speed/learner-cost-lift.json`).

Usage: python benchmarks/update_throughput.py [--presets cpu,paper] [--sections core,methods,compile,step]
       [--methods ogpo+,qc,...] [--repeats N] [--device cpu|cuda] [--threads T] [--verify-flops]
       [--task lift] [--json PATH]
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


def fill_replay(device: torch.device, algo=None, rows: int = 8, steps: int = 600, seed: int = 0,
                obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM) -> ReplayBuffer:
    """Random transitions in rows parallel env streams; episodes end w.p. 1/50 per step, half of them successful.
    With `algo`, the buffer is the one its online loop would use (`make_replay`, e.g. Cal-QL's)."""
    gen = torch.Generator().manual_seed(seed)
    if algo is not None and hasattr(algo, "make_replay"):
        replay = algo.make_replay(rows, rows * steps, obs_dim, act_dim)
    else:
        replay = ReplayBuffer(rows, rows * steps, obs_dim, act_dim, device)
    ids = torch.arange(rows, device=device)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen).to(device)

    for _ in range(steps):
        terminated = rand(rows) < 1 / 50
        success = terminated & (rand(rows) < 0.5)
        replay.add(ids, torch.randn(rows, obs_dim, generator=gen).to(device), rand(rows, act_dim) * 2 - 1,
                   -torch.ones(rows, device=device), terminated, torch.zeros_like(terminated),
                   torch.randn(rows, obs_dim, generator=gen).to(device), success)
    if replay.num_successful == 0:
        raise RuntimeError("random fill produced no successful episode; change the seed")
    if getattr(algo, "noise_space", False):
        fill_noise_chunks(algo, replay, gen)
    return replay


def fill_noise_chunks(algo, replay: ReplayBuffer, gen: torch.Generator) -> None:
    """DSRL's noise variant learns from its own buffer of executed chunks (`DSRL.observe`), not from replay: fill
    it with the replay's transitions as noise-space chunks (a random noise in the box for each)."""
    n = min(len(algo.chunks["obs"]), int(replay.count.sum()))  # as many chunks as replay holds steps
    batch = replay.sample(n, algo.policy.horizon, algo.cfg.critic.discount)
    scale = algo.cfg.dsrl.noise_action_scale
    noise = (torch.rand(n, algo.policy.chunk_dim, generator=gen) * 2 - 1).to(batch.obs.device) * scale
    new = {"obs": batch.obs, "noise": noise, "reward": batch.reward_sum, "bootstrap": batch.bootstrap,
           "next_obs": batch.next_obs}
    for key, value in new.items():
        algo.chunks[key][:n] = value
    algo.num_chunks = n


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


def build(preset: str, algo: str, device: torch.device, compile_mode: str = "none", overrides: dict | None = None,
          task: str = TASK):
    """`algo` at `preset` for `task` (its dims and its defaults for the method) on a random replay of that task."""
    torch.manual_seed(0)
    cfg = build_config(preset, task=task, algo=algo, overrides={"train.device": device.type, "train.compile": compile_mode,
                                                                 **(overrides or {})})
    if task == TASK:
        obs_dim, act_dim = OBS_DIM, ACT_DIM
    else:
        from ogpo.envs.registry import get_task

        obs_dim, act_dim = get_task(task).obs_dim, get_task(task).act_dim
    built = make_algorithm(make_policy(obs_dim, act_dim, cfg.policy), cfg, device=str(device))
    return built, fill_replay(device, built, obs_dim=obs_dim, act_dim=act_dim)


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


def interleaved_medians(built: dict, device: torch.device, repeats: int, warmup: int) -> dict[str, dict[str, float]]:
    """Median ms of `update_critic`, `update_actor` and one `act` on train.num_envs replay states, per arm of
    `built` ({label: (algo, replay)}). Every round times each arm once, in turn, so a change of load on a shared
    machine reaches all arms alike and their ratios stay comparable; the `warmup` rounds (compilation) are untimed."""
    times = {label: {"critic": [], "actor": [], "act": []} for label in built}
    for i in range(warmup + repeats):
        for label, (algo, replay) in built.items():
            obs = replay.sample_obs(algo.cfg.train.num_envs)
            round_s = {"critic": time_once(lambda: algo.update_critic(replay), device),
                       "actor": time_once(lambda: algo.update_actor(replay), device),
                       "act": time_once(lambda: algo.act(obs, "sde"), device)}
            if i >= warmup:
                for key, seconds in round_s.items():
                    times[label][key].append(seconds)
    return {label: {key: statistics.median(v) * 1e3 for key, v in parts.items()} for label, parts in times.items()}


def per_env_step(algo, critic: float, actor: float, act: float) -> float:
    """One env step's share of the learner: train.utd critic updates, utd / actor_update_every actor updates, and
    1 / (num_envs * H) of an acting call (one call on every env's observation serves a chunk of each)."""
    t = algo.cfg.train
    return t.utd * (critic + actor / t.actor_update_every) + act / (t.num_envs * algo.policy.horizon)


def step_cost(algo, ms: dict[str, float]) -> dict[str, float]:
    """The medians of `interleaved_medians` for one arm, and its ms per env step."""
    return {"critic_ms": round(ms["critic"], 3), "actor_ms": round(ms["actor"], 3), "act_ms": round(ms["act"], 3),
            "ms_per_env_step": round(per_env_step(algo, ms["critic"], ms["actor"], ms["act"]), 3)}


def run_env_step(preset: str, device: torch.device, repeats: int, warmup: int) -> list[dict]:
    """Learner cost per env step of OGPO+ at `preset`: train.utd critic and actor updates plus acting, where one
    `act` call on train.num_envs observations serves num_envs * H env steps, for each of STEP_VARIANTS.

    Every round times each variant once, in turn, so a change of load on a shared machine reaches all variants
    alike and their ratios stay comparable; compilation happens in the untimed warm-up rounds."""
    print(f"\n=== learner cost per env step, preset {preset}, ogpo+: medians over {repeats} interleaved rounds after "
          f"{max(warmup, 3)} ===")
    built = {label: build(preset, "ogpo+", device, overrides=overrides) for label, overrides in STEP_VARIANTS.items()}
    medians = interleaved_medians(built, device, repeats, max(warmup, 3))
    rows = [{"variant": label, **step_cost(algo, medians[label])} for label, (algo, _) in built.items()]
    base = rows[0]["ms_per_env_step"]
    print(f"  {'variant':<34}{'critic ms':>11}{'actor ms':>10}{'act ms':>9}{'ms / env step':>15}{'vs legacy':>11}")
    for r in rows:
        print(f"  {r['variant']:<34}{r['critic_ms']:>11.2f}{r['actor_ms']:>10.2f}{r['act_ms']:>9.2f}"
              f"{r['ms_per_env_step']:>15.2f}{base / r['ms_per_env_step']:>10.2f}x")
    return rows


def gflop_per_env_step(algo, replay: ReplayBuffer) -> float:
    """GEMM GFLOP of one env step's learner work (`per_env_step`), as torch counts them in one eager call each."""
    obs = replay.sample_obs(algo.cfg.train.num_envs)
    flops = [counted_flops(fn) for fn in (lambda: algo.update_critic(replay), lambda: algo.update_actor(replay),
                                          lambda: algo.act(obs, "sde"))]
    return round(per_env_step(algo, *flops) / 1e9, 4)


LEARNER_COST_METHODS = ("ogpo+", "qc", "dsrl", "expo")
"""OGPO+ and the baselines it is compared against (the claim-1 grid's methods)."""


def run_learner_cost(preset: str, task: str, names: list[str], device: torch.device, repeats: int,
                     warmup: int) -> dict:
    """Learner cost per env step of each method in `names` at `preset` on `task`, eager and compiled (inductor),
    all (method, compile) arms interleaved round by round, with each one's ratio to OGPO+'s at the same compile
    setting, at the preset's `train.precision` (the cpu preset: fp32)."""
    modes, load_start = ("none", "inductor"), load_average()
    print(f"\n=== baselines' learner cost per env step, preset {preset}, task {task}, {torch.get_num_threads()} "
          f"thread(s): medians over {repeats} interleaved rounds after {max(warmup, 3)} (compilation); load average "
          f"{load_start} ===")
    built = {(name, mode): build(preset, name, device, mode, task=task) for name in names for mode in modes}
    medians = interleaved_medians(built, device, repeats, max(warmup, 3))
    rows = {key: step_cost(algo, medians[key]) for key, (algo, _) in built.items()}
    methods: dict[str, dict] = {}
    for name in names:
        algo, replay = built[(name, "none")]
        t = algo.cfg.train
        methods[name] = {"utd": t.utd, "actor_update_every": t.actor_update_every,
                         "precision": t.precision, "gflop_per_env_step": gflop_per_env_step(algo, replay)}
        for mode in modes:
            methods[name][mode] = {**rows[(name, mode)], "vs_ogpo+": round(
                rows[(name, mode)]["ms_per_env_step"] / rows[("ogpo+", mode)]["ms_per_env_step"], 3)}
        methods[name]["ms_per_env_step"] = methods[name]["inductor"]["ms_per_env_step"]  # the cpu preset's setting
        methods[name]["vs_ogpo+"] = methods[name]["inductor"]["vs_ogpo+"]
    print(f"  {'method':<8}{'compile':<10}{'critic ms':>11}{'actor ms':>10}{'act ms':>9}{'utd':>6}{'ms / env step':>15}"
          f"{'vs ogpo+':>10}{'GFLOP / env step':>18}")
    for name, m in methods.items():
        for mode in modes:
            r = m[mode]
            print(f"  {name:<8}{mode:<10}{r['critic_ms']:>11.2f}{r['actor_ms']:>10.2f}{r['act_ms']:>9.2f}{m['utd']:>6g}"
                  f"{r['ms_per_env_step']:>15.2f}{r['vs_ogpo+']:>9.2f}x{m['gflop_per_env_step']:>18.3f}")
    return {"preset": preset, "task": task, "precision": ", ".join(sorted({m["precision"] for m in methods.values()})),
            "ms_per_env_step_compile": "inductor",
            "threads": torch.get_num_threads(), "repeats": repeats, "load_average_start": load_start,
            "load_average_end": load_average(), "methods": methods}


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
                             "step: learner cost per env step, legacy vs authors' recipe, fp32 vs bf16; learner-cost: "
                             "OGPO+ and the baselines per env step on --task, eager and compiled, interleaved")
    parser.add_argument("--methods", default="all",
                        help="comma-separated methods for --sections methods (default all) and learner-cost (default "
                             f"{','.join(LEARNER_COST_METHODS)})")
    parser.add_argument("--task", default=TASK, help=f"task of --sections learner-cost (default {TASK})")
    parser.add_argument("--json", default="", help="write --sections learner-cost's figures to this JSON file")
    parser.add_argument("--note", default="", help="what else ran on the machine, kept in the --json file")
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
        if "learner-cost" in sections:
            names = list(LEARNER_COST_METHODS) if args.methods == "all" else methods
            summary["learner_cost"] = run_learner_cost(preset, args.task, names, device, repeats, warmup)
            if args.json:
                write_learner_cost(args.json, {**summary["learner_cost"], "note": args.note})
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


def write_learner_cost(path: str, figures: dict) -> None:
    """The learner-cost figures as `--json` asks, with the commit and the command that measured them."""
    import shlex
    import sys
    from pathlib import Path

    from ogpo.train.rundir import source_commit

    command = "python benchmarks/update_throughput.py " + shlex.join(sys.argv[1:])
    out = {**figures, "commit": source_commit(), "command": command}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=2) + "\n")
    print(f"  wrote {path}")


if __name__ == "__main__":
    main()
