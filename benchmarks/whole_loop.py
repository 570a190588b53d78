"""Where the wall time of a whole fine-tuning run goes, and how fast the whole loop is against its bound.

What runs
---------
Real OGPO+ runs (`ogpo.train.online.finetune`) of `--task` (default can) from the BC checkpoint `--bc`, at the
cpu preset with the grid's settings (`--grid`, default docs/results/grids/robomimic-can.toml: its evaluation
cadence, episodes and checkpoint cadence), one torch thread and one env worker process per run, as
`ogpo sweep --cpus-per-run 1` runs them, for `--env-steps` env steps (the warm-up included), evaluating both
rules at env step 0 and at the end on `--eval-episodes` episodes each. Each arm (a set of
`--arm NAME=KEY=VALUE,...` overrides; `new` is the code's defaults, `baseline` the settings before the speed
change) runs once alone and once as two identical runs side by side (`--shared`), the arms interleaved. Every run
reports the loop's own phase split (`ogpo/train/timing.py`).

The figures
-----------
A short run evaluates more often per env step than a full one (at env step 0 and at its end), so the whole-loop
rate of the grid's full budget B is computed from the run's measured parts:

    T(B) = setup + B * per_step + (B - W) * update_per_step + E_online(B) * episode_online + E_acting(B) * episode_acting

with `setup` the time building the envs plus what the first updates cost beyond the steady rate (torch.compile
compiles there), `per_step` the seconds per env step of every phase but updates and evaluations (simulation,
acting, replay, checkpoints, logging, the rest), `update_per_step` the update seconds per env step after the
warm-up W (both steady rates, from the log windows after the first one past the warm-up),
`episode_*` the seconds per evaluated episode of each rule in the run, and E_*(B) the episodes a run of B env
steps evaluates at the grid's cadence (the evaluations at step 0 and at the end on `endpoint_eval_episodes`).
Later evaluations are cheaper than the start's (successful episodes end early), so T(B) overstates a real run's
time.
`env_steps_per_s` = B / T(B); `bound_env_steps_per_s` = 1 / (sim per env step + update per env step), the
simulator and learner alone; `measured_env_steps_per_s` is the short run's own steps / wall time.

    python benchmarks/whole_loop.py --bc SWEEPS/robomimic/can/bc --out docs/results/speed/whole-loop-can.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The settings before the speed change (the README's whole-loop table names each): an eager learner, both rules
# evaluated on 50 episodes at every evaluation (the grid's settings then), and robosuite's own control substeps.
# A key `env:NAME` sets environment variable NAME in the run's process instead of a config field.
BASELINE = {"train.precision": "fp32", "train.compile": "none", "train.eval_acting_every": 0,
            "train.eval_episodes": 50, "train.endpoint_eval_episodes": 0, "env:OGPO_ROBOSUITE_CONTROLLER": "robosuite"}


def parse_arm(text: str) -> tuple[str, dict]:
    name, _, assignments = text.partition("=")
    overrides = {}
    for item in filter(None, assignments.split(",")):
        key, _, value = item.partition("=")
        overrides[key] = value
    return name, overrides


def evaluations(budget: int, every: int) -> int:
    """Evaluations a run of `budget` env steps makes every `every` steps: step 0, the cadence, the final one."""
    if every <= 0:
        return 2
    return 1 + budget // every + (1 if budget % every else 0)


def worker(spec: dict) -> dict:
    """One run, in this process; returns its summary with the timing split."""
    import torch

    from ogpo.algos import resolve_compile
    from ogpo.config import RunConfig, apply_overrides, build_config
    from ogpo.train.checkpoint import load_checkpoint
    from ogpo.train.online import finetune

    meta, _ = load_checkpoint(spec["bc"], groups=())
    spec["overrides"] = {k: v for k, v in spec["overrides"].items() if not k.startswith("env:")}  # set by `launch`
    full = build_config("cpu", task=spec["task"], algo="ogpo+", overrides=spec["overrides"])  # the projected run's
    cfg = build_config("cpu", task=spec["task"], algo="ogpo+", overrides={**spec["overrides"], **spec["measure"]})
    cfg.policy = RunConfig.from_dict(meta["config"]).policy
    apply_overrides(cfg, {k: v for k, v in spec["overrides"].items() if k.startswith("policy.")})
    # compile as a run of the full budget would (`train.compile auto` decides by the budget)
    cfg.train.compile = resolve_compile(full.train.compile, full.train.env_steps, torch.device(cfg.train.device))
    tick = time.perf_counter()
    summary = finetune(cfg, spec["run_dir"], init_checkpoint=spec["bc"], progress=False)
    summary["wall_s"] = time.perf_counter() - tick
    summary["config"] = {"train": vars(full.train), "measured_with": {**spec["measure"], "train.compile": cfg.train.compile}}
    summary["rows"] = [json.loads(line) for line in (Path(spec["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
    summary["checkpoint"] = os.path.relpath(summary["checkpoint"], Path(spec["run_dir"]).parent)  # no machine paths
    return summary


def launch(spec: dict, root: Path, raw: Path) -> tuple[subprocess.Popen, Path]:
    spec_path = root / f"{Path(spec['run_dir']).name}.spec.json"
    out_path = raw / f"{Path(spec['run_dir']).name}.out.json"
    spec_path.write_text(json.dumps(spec))
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           **{key.removeprefix("env:"): value for key, value in spec["overrides"].items() if key.startswith("env:")}}
    process = subprocess.Popen([sys.executable, __file__, "--worker", str(spec_path), str(out_path)], env=env)
    return process, out_path


STEADY_PHASES = ("sim", "act", "replay", "update", "checkpoint", "log", "other")
"""Phases whose cost grows with env steps; `setup` and `eval` are counted per occurrence."""


def steady_seconds_per_step(rows: list[dict], after: int) -> dict[str, float]:
    """Seconds per env step of each steady phase over the log windows that end after env step `after` (those
    windows' fractions times their wall time, summed, over their env steps)."""
    windows = [(r, r["env_steps"] - p["env_steps"]) for p, r in zip(rows, rows[1:])
               if "time/env_steps_per_s" in r and p["env_steps"] >= after]
    steps = sum(n for _, n in windows)
    if not steps:
        raise SystemExit(f"no log windows after env step {after}: run more --env-steps")
    return {phase: sum(r.get(f"time/{phase}_fraction", 0.0) * n / r["time/env_steps_per_s"] for r, n in windows) / steps
            for phase in STEADY_PHASES}


def figures(summary: dict, budget: int) -> dict:
    """The whole-loop figures of one run (see the module docstring)."""
    split, steps = summary["timing"], summary["env_steps"]
    train = summary["config"]["train"]
    warmup = train["warmup_env_steps"]
    rows = [r for r in summary["rows"] if r["phase"] == "online"]
    # Steady costs per step, from the windows after the first one past the warm-up (which compiles the losses).
    steady = steady_seconds_per_step(rows, warmup + train["log_every"])
    update_per_step = steady.pop("update")  # these windows are past the warm-up: every step updates
    per_step = sum(steady.values())
    one_off = max(0.0, split.get("update", 0.0) - update_per_step * (steps - warmup))  # compilation, first updates
    # Evaluation cost per episode of each rule, from the final evaluation where rows time each evaluation (the
    # first one also compiles the networks under train.compile, a one-off), else from all of the run's.
    online_episodes = sum(r["eval/episodes"] for r in rows if "eval/success_rate" in r)
    acting_episodes = sum(r["eval_acting/episodes"] for r in rows if "eval_acting/success_rate" in r)
    eval_online = sum(v for k, v in split.items() if k.startswith("eval/online/"))
    eval_acting = sum(v for k, v in split.items() if k.startswith("eval/acting/"))
    eval_rest = split.get("eval", 0.0) - eval_online - eval_acting  # probe bookkeeping and logging, shared out
    share = online_episodes / (online_episodes + acting_episodes)
    per_online = (eval_online + eval_rest * share) / online_episodes
    per_acting = (eval_acting + eval_rest * (1 - share)) / acting_episodes if acting_episodes else 0.0
    final = next((r for r in reversed(rows) if "time/eval_online_s" in r), None)
    if final is not None:
        compiled_once = eval_online + eval_acting - final["time/eval_online_s"] - final.get("time/eval_acting_s", 0.0)
        per_online = final["time/eval_online_s"] / final["eval/episodes"]
        if "time/eval_acting_s" in final:
            per_acting = final["time/eval_acting_s"] / final["eval_acting/episodes"]
        one_off += max(0.0, compiled_once - per_online * (online_episodes - final["eval/episodes"])
                       - per_acting * (acting_episodes - final.get("eval_acting/episodes", 0)))
    setup = split.get("setup", 0.0) + one_off
    acting_every = train.get("eval_acting_every", 0) or train["eval_every"]
    n_online = evaluations(budget, train["eval_every"])
    n_acting = evaluations(budget, acting_every) if train["eval_acting"] else 0
    endpoint = train.get("endpoint_eval_episodes", 0) or train["eval_episodes"]
    episodes_online = 2 * endpoint + (n_online - 2) * train["eval_episodes"]
    episodes_acting = (2 * endpoint + (n_acting - 2) * train["eval_episodes"]) if n_acting else 0
    total = (setup + budget * per_step + (budget - warmup) * update_per_step + episodes_online * per_online
             + episodes_acting * per_acting)
    sim_per_step = steady["sim"]
    parts = {
        "training simulation": budget * sim_per_step,
        "acting (best-of-N chains, critic scoring)": budget * steady["act"],
        **{f"updates: {name}": (budget - warmup) * update_per_step * split.get(f"update/{key}", 0.0) / split["update"]
           for name, key in (("critic", "critic"), ("success-batch critic", "critic_success"), ("actor", "actor"))},
        "updates: other": (budget - warmup) * update_per_step * (1 - sum(split.get(f"update/{k}", 0.0) for k in
                                                                         ("critic", "critic_success", "actor")) / split["update"]),
        "evaluation: online actor": episodes_online * per_online,
        "evaluation: acting rule": episodes_acting * per_acting,
        "checkpointing": budget * steady["checkpoint"],
        "logging": budget * steady["log"],
        "replay and other": budget * (steady["replay"] + steady["other"]),
        "setup and compilation": setup,
    }
    eval_sim = sum(v for k, v in split.items() if k.startswith("eval/") and k.endswith("/sim"))
    return {
        "env_steps_per_s": budget / total,
        "bound_env_steps_per_s": 1.0 / (sim_per_step + update_per_step),
        "measured_env_steps_per_s": steps / summary["wall_s"],
        "projected_run_minutes": total / 60,
        "ms_per_env_step": {"sim": 1e3 * sim_per_step, "update": 1e3 * update_per_step,
                            "act": 1e3 * steady["act"], "rest": 1e3 * (per_step - sim_per_step - steady["act"])},
        "eval_seconds_per_episode": {"online": per_online, "acting": per_acting,
                                     "simulation_share": eval_sim / max(1e-9, eval_online + eval_acting)},
        "evaluations_in_budget": {"online": n_online, "acting": n_acting, "online_episodes": episodes_online,
                                  "acting_episodes": episodes_acting},
        "setup_and_compile_s": setup,
        "shares": {k: v / total for k, v in parts.items()},
        "split_s": {k: round(v, 2) for k, v in split.items()},
        "draining": summary["draining"],
        "env_steps_run": steps,
        "evaluations_run": [{k: r[k] for k in r if k.startswith(("eval/success_rate", "eval/episodes",
                                                                  "eval_acting/success_rate", "env_steps"))}
                            for r in rows if "eval/success_rate" in r],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--bc", help="the BC checkpoint directory the runs start from (a sweep's TASK/bc)")
    parser.add_argument("--task", default="can")
    parser.add_argument("--grid", default=str(ROOT / "docs/results/grids/robomimic-can.toml"))
    parser.add_argument("--env-steps", type=int, default=6000, help="env steps of each run, warm-up included")
    parser.add_argument("--eval-episodes", type=int, default=10,
                        help="episodes per rule at each of the short run's two evaluations (it measures the cost per episode)")
    parser.add_argument("--arm", action="append", default=[], metavar="NAME=KEY=V,KEY=V",
                        help="a named set of overrides, `env:NAME=V` for an environment variable (default: new= and "
                             "baseline= the settings before the change)")
    parser.add_argument("--modes", default="alone,shared", help="alone, shared (two identical runs side by side)")
    parser.add_argument("--out", help="write the JSON here")
    parser.add_argument("--raw", help="keep each run's output (<arm>-<mode>-<i>.out.json: its summary, split and "
                                      "metric rows) in this folder")
    parser.add_argument("--recompute", action="store_true", help="compute the figures from --raw's outputs, running nothing")
    args = parser.parse_args()
    if args.worker:
        spec = json.loads(Path(args.worker[0]).read_text())
        Path(args.worker[1]).write_text(json.dumps(worker(spec)))
        return
    if args.recompute and not args.raw:
        parser.error("--recompute reads the runs' outputs from --raw DIR")
    if not args.bc:
        parser.error("--bc BC_RUN_DIR is required (build one with `ogpo sweep`, or `ogpo pretrain`)")
    import tomllib

    from ogpo.train.rundir import source_commit

    grid = tomllib.loads(Path(args.grid).read_text())
    budget = int(grid["set"]["train.env_steps"])  # the full run the figures are for
    arms = dict(parse_arm(a) for a in args.arm) or {"baseline": dict(BASELINE), "new": {}}
    common = {**grid["set"], "train.threads": 1, "train.env_workers": 1}
    # The short run: its env steps, and as many episodes per evaluation as --eval-episodes (costs are per episode).
    measure = {"train.env_steps": args.env_steps, "train.eval_episodes": args.eval_episodes,
               "train.endpoint_eval_episodes": args.eval_episodes}
    modes = args.modes.split(",")
    results: dict = {name: {} for name in arms}
    with tempfile.TemporaryDirectory(prefix="whole-loop-") as tmp:
        root = Path(tmp)
        raw = Path(args.raw) if args.raw else root
        raw.mkdir(parents=True, exist_ok=True)
        for mode in modes:
            for name, overrides in arms.items():  # interleaved: every arm in one mode before the next mode
                copies = 2 if mode == "shared" else 1
                specs = [{"bc": str(Path(args.bc).resolve()), "task": args.task,
                          "run_dir": str(root / f"{name}-{mode}-{i}"), "overrides": {**common, **overrides},
                          "measure": measure}
                         for i in range(copies)]
                if args.recompute:
                    outs = [raw / f"{Path(spec['run_dir']).name}.out.json" for spec in specs]
                else:
                    print(f"[whole_loop] {name} {mode}: {copies} run(s) of {args.env_steps} env steps", flush=True)
                    launched = [launch(spec, root, raw) for spec in specs]
                    for process, _ in launched:
                        if process.wait() != 0:
                            raise SystemExit(f"a {name} {mode} run failed (exit {process.returncode})")
                    outs = [out for _, out in launched]
                runs = [figures(json.loads(out.read_text()), budget) for out in outs]
                results[name][mode] = {"runs": runs, **{key: statistics.median(r[key] for r in runs) for key in
                                                        ("env_steps_per_s", "bound_env_steps_per_s",
                                                         "measured_env_steps_per_s", "projected_run_minutes")}}
                r = results[name][mode]
                print(f"[whole_loop] {name} {mode}: {r['env_steps_per_s']:.1f} env steps/s projected for "
                      f"{budget:,} (bound {r['bound_env_steps_per_s']:.1f}; this short run "
                      f"{r['measured_env_steps_per_s']:.1f}); a full run {r['projected_run_minutes']:.0f} min",
                      flush=True)
    new = results.get("new", next(iter(results.values())))
    report = {
        "env_steps_per_s": new.get("shared", new.get("alone"))["env_steps_per_s"],
        "env_steps_per_s_alone": new["alone"]["env_steps_per_s"] if "alone" in new else None,
        "bound_env_steps_per_s": new.get("shared", new.get("alone"))["bound_env_steps_per_s"],
        "bound_env_steps_per_s_alone": new["alone"]["bound_env_steps_per_s"] if "alone" in new else None,
        "shares": new.get("shared", new.get("alone"))["runs"][0]["shares"],
        "shares_alone": new["alone"]["runs"][0]["shares"] if "alone" in new else None,
        "baseline_env_steps_per_s": results["baseline"].get("shared", {}).get("env_steps_per_s") if "baseline" in results else None,
        "baseline_env_steps_per_s_alone": results["baseline"].get("alone", {}).get("env_steps_per_s") if "baseline" in results else None,
        "budget_env_steps": budget, "grid": os.path.relpath(args.grid, ROOT), "task": args.task,
        "arms": {name: overrides for name, overrides in arms.items()},
        "results": results,
        "commit": source_commit(),
        "command": "python benchmarks/whole_loop.py " + " ".join(  # the measuring command
            os.path.relpath(a, ROOT) if a.startswith(str(ROOT)) else a for a in sys.argv[1:] if a != "--recompute"),
        "machine": f"{os.cpu_count()} cores",
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
