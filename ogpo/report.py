"""`ogpo report`: success-rate curves over seeds, confidence bands and sample-efficiency numbers of finished runs.

A run is one seed of one (task, label). The label is `sweep.json`'s label when the sweep runner wrote one, else
`train.algo`, followed by `key=value` for each `--label-by` config key. Each run's online evaluations are
interpolated onto a regular grid of its group's eval interval, from step 0 to the last step every seed reached;
the statistics below are taken over seeds on that grid.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.integrate import trapezoid

from ogpo import OGPOError
from ogpo.config import RunConfig
from ogpo.train.rundir import checkout_relative, q_vs_mc_figure, read_provenance, read_q_vs_mc

CONFIDENCE = 0.95
THRESHOLDS = (0.5, 0.8, 0.95)
MIN_IQM_SEEDS = 5
"""The IQM trims a quarter of the seeds at each end: below five seeds it is no longer a robust summary."""
BOOTSTRAP_REPS = 10_000
TOLERANCE = 1e-9
"""Slack on threshold comparisons: the mean of equal success rates can round to just below them."""


# --- statistics over seeds (axis 0 is always the seed) ---------------------------------------------------------

def t_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean over seeds and the Student-t half-width t_{(1+c)/2, S-1} * sd / sqrt(S) of values (S, ...).

    With one seed there is no spread to estimate and the half-width is None.
    """
    values = np.asarray(values, dtype=float)
    mean = values.mean(axis=0)
    num_seeds = values.shape[0]
    if num_seeds < 2:
        return mean, None
    t = stats.t.ppf((1 + confidence) / 2, df=num_seeds - 1)
    return mean, t * values.std(axis=0, ddof=1) / np.sqrt(num_seeds)


def iqm(values: np.ndarray) -> np.ndarray:
    """Interquartile mean over seeds (rliable): the mean of the middle 50% of values (S, ...)."""
    return stats.trim_mean(np.asarray(values, dtype=float), 0.25, axis=0)


def bootstrap_iqm_ci(values: np.ndarray, confidence: float = CONFIDENCE, reps: int = BOOTSTRAP_REPS,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Percentile-bootstrap interval of the IQM of values (S, ...), resampling seeds with replacement.

    Seeded, so the same values always give the same interval.
    """
    values = np.asarray(values, dtype=float)
    picks = np.random.default_rng(seed).integers(0, values.shape[0], size=(reps, values.shape[0]))  # (B, S)
    resampled = stats.trim_mean(values[picks], 0.25, axis=1)  # (B, ...)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(resampled, [tail, 100 - tail], axis=0)
    return low, high


def welch_interval(a: np.ndarray, b: np.ndarray, confidence: float = CONFIDENCE) -> dict | None:
    """Difference of means a - b of two independent samples (S_a,), (S_b,) and its Welch Student-t interval
    (unequal variances, Welch-Satterthwaite degrees of freedom); None below two seeds in either.

    Where neither sample varies the interval is the difference itself: there is no spread to widen it.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if min(a.size, b.size) < 2:
        return None
    difference = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size  # squared standard errors
    if va + vb == 0:
        return {"difference": difference, "ci_low": difference, "ci_high": difference, "df": None}
    df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    half = float(stats.t.ppf((1 + confidence) / 2, df=df) * np.sqrt(va + vb))
    return {"difference": difference, "ci_low": difference - half, "ci_high": difference + half, "df": float(df)}


def verdict(interval: dict | None) -> str:
    """A claim that a - b > 0: "holds" when the whole interval is above zero, "does not hold" when it is below,
    "not shown" when it covers zero or there is no interval."""
    if interval is None or interval["ci_low"] <= 0 <= interval["ci_high"]:
        return "not shown"
    return "holds" if interval["ci_low"] > 0 else "does not hold"


# --- curves on a common grid -------------------------------------------------------------------------------------

def common_grid(steps: list[np.ndarray], spacing: int) -> np.ndarray:
    """Multiples of `spacing` from the latest first evaluation to the earliest last one: where every seed has data.

    steps: one increasing array (E_s,) of evaluation env steps per seed. Returns (G,).
    """
    start = max(s[0] for s in steps)
    end = min(s[-1] for s in steps)
    grid = np.arange(0, end + 1, spacing)
    return grid[grid >= start]


def on_grid(steps: np.ndarray, success: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """One seed's success rates (E,) at its evaluation steps (E,), linearly interpolated to grid (G,)."""
    return np.interp(grid, steps, success)


def steps_to_threshold(grid: np.ndarray, curve: np.ndarray, threshold: float) -> int | None:
    """First grid step (G,) where curve (G,) reaches threshold; None if it never does."""
    reached = np.flatnonzero(curve >= threshold - TOLERANCE)
    return int(grid[reached[0]]) if reached.size else None


def dip(grid: np.ndarray, curve: np.ndarray) -> tuple[float, int]:
    """Offline-to-online dip of curve (G,): start minus minimum (0 if it never falls below the start), and the
    grid step of the minimum."""
    lowest = int(np.argmin(curve))
    return max(float(curve[0] - curve[lowest]), 0.0), int(grid[lowest])


# --- reading run directories -----------------------------------------------------------------------------------

@dataclass
class Run:
    path: Path
    task: str
    label: str
    seed: int
    env_steps: int
    """Budget: train.env_steps."""
    eval_every: int
    eval_episodes: int
    """Episodes per evaluation point: train.eval_episodes."""
    final_episodes: int
    """Episodes of the last evaluation (train.endpoint_eval_episodes where a run set it)."""
    steps: np.ndarray
    """(E,) env steps of the online evaluations, increasing, the first at 0 (the BC start)."""
    success: np.ndarray
    """(E,) success rate of each evaluation."""
    provenance: dict
    """What produced the run (`run_provenance`)."""
    wall_s: float
    """Seconds the run's own processes had run at its last metrics row (`time_s`; resumes add on)."""
    stepped: int
    """Env steps at its last metrics row."""


def config_value(config: dict, key: str, where: Path):
    """The value of a dotted key such as `actor.extraction` in a config.json dict. A config field that the run's
    file lacks was added after the run was written; the run ran with that field's default, which is read."""
    value = config
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return _field_default(config, key, where)
        value = value[part]
    return value


def _field_default(config: dict, key: str, where: Path):
    resolved = RunConfig.from_dict(config)
    section, _, name = key.partition(".")
    if not hasattr(resolved, section) or not hasattr(getattr(resolved, section), name):
        raise OGPOError(f"--label-by {key}: {where / 'config.json'} has no such key, and no config field is called so")
    return getattr(getattr(resolved, section), name)


PROVENANCE_KEYS = ("commit", "grid_file", "preset", "overrides", "start")


def run_provenance(path: Path, config: dict, sweep: dict | None) -> dict:
    """What a run was produced from, as its directory records it: `commit` (provenance.json's git commits, joined;
    None where the run predates them, "" where ogpo was no git checkout), `grid_file` (the sweep's --grid file,
    relative to its git checkout where one holds it (`checkout_relative`); ""
    for flags only or no sweep; None where sweep.json predates it), `preset` (config.json) and `overrides` (the
    sweep's [set] / --set overrides, its variant's included; None for a run not made by a sweep) and `start` (the
    SHA-256 of the BC start's policy file that provenance.json records; None where the run predates it)."""
    provenance = read_provenance(path)
    if sweep is None:
        grid_file = ""  # not a sweep's run: no grid file
    elif "grid_file" not in sweep:
        grid_file = None  # a sweep.json written before sweeps recorded it
    else:
        grid_file = checkout_relative(sweep["grid_file"]) if sweep["grid_file"] else ""
    return {"commit": None if provenance is None else ", ".join(provenance["commits"]), "grid_file": grid_file,
            "preset": config.get("preset"), "overrides": None if sweep is None else sweep.get("overrides"),
            "start": None if provenance is None else provenance.get("start", {}).get("policy_sha256")}


def agreed(values: list[tuple[str, object]]) -> object:
    """One value where every run has it; else a list of {"value", "runs"}, one per distinct value, in the order
    they first occur. values: (run name, value) per run."""
    distinct: list[dict] = []
    for run, value in values:
        entry = next((e for e in distinct if e["value"] == value), None)
        if entry is None:
            entry = {"value": value, "runs": []}
            distinct.append(entry)
        entry["runs"].append(run)
    return distinct[0]["value"] if len(distinct) == 1 else distinct


def report_provenance(runs: list[Run], root: Path) -> dict:
    """Each of PROVENANCE_KEYS over all the report's runs (`agreed`), run names relative to `root`."""
    names = [str(run.path.relative_to(root)) for run in runs]
    return {key: agreed([(name, run.provenance[key]) for name, run in zip(names, runs)]) for key in PROVENANCE_KEYS}


def _provenance_value(key: str, value) -> str:
    if value is None:
        return "not recorded"
    if key == "overrides":
        return f"`{', '.join(f'{k}={v}' for k, v in value.items())}`" if value else "none"
    if key == "start":
        return f"`{value[:12]}`"
    if key == "commit" and value:
        return ", ".join(f"`{commit[:12]}{'+dirty' if commit.endswith('+dirty') else ''}`"
                         for commit in value.split(", "))
    return f"`{value}`" if value else "none"


def provenance_line(provenance: dict) -> str:
    """report.md's Provenance line: each key's value, or where runs disagree each value with its number of runs."""
    parts = []
    for key, label in zip(PROVENANCE_KEYS, ("commit", "grid", "preset", "overrides", "BC start")):
        value = provenance[key]
        if isinstance(value, list):
            shown = "; ".join(f"{_provenance_value(key, e['value'])} ({len(e['runs'])} run"
                              f"{'s' if len(e['runs']) > 1 else ''})" for e in value)
        else:
            shown = _provenance_value(key, value)
        parts.append(f"{label} {shown}")
    split = any(isinstance(value, list) for value in provenance.values())
    return "Provenance: " + ", ".join(parts) + (" (report.json names the runs of each)." if split else ".")


def load_run(path: Path, label_by: tuple[str, ...] = (), max_env_steps: int | None = None,
             metric: str = "eval") -> Run | None:
    """The run in directory `path`, or None when it has no online evaluations (e.g. a BC pretraining run).
    With `max_env_steps` only the evaluations up to that step count (to compare runs of different lengths).
    `metric` is the evaluation read: eval (the main one) or eval_acting (the rollout acting rule)."""
    key = f"{metric}/success_rate"
    with (path / "metrics.jsonl").open() as f:
        online = [row for row in map(json.loads, filter(str.strip, f)) if row.get("phase") == "online"
                  and (max_env_steps is None or row["env_steps"] <= max_env_steps)]
    evals = [row for row in online if key in row]
    if not evals:
        return None
    evals.sort(key=lambda row: row["env_steps"])
    config = json.loads((path / "config.json").read_text())
    sweep_path = path / "sweep.json"
    sweep = json.loads(sweep_path.read_text()) if sweep_path.exists() else None
    label = sweep["label"] if sweep is not None else config["train"]["algo"]
    label = " ".join([label, *(f"{key}={config_value(config, key, path)}" for key in label_by)])
    train = config["train"]
    budget = train["env_steps"] if max_env_steps is None else min(train["env_steps"], max_env_steps)
    return Run(path=path, task=train["task"], label=label, seed=train["seed"], env_steps=budget,
               eval_every=train["eval_every"], eval_episodes=train["eval_episodes"],
               final_episodes=int(evals[-1].get(f"{metric}/episodes", train["eval_episodes"])),
               steps=np.array([row["env_steps"] for row in evals], dtype=float),
               success=np.array([row[key] for row in evals], dtype=float),
               provenance=run_provenance(path, config, sweep),
               wall_s=float(online[-1].get("time_s", 0.0)), stepped=int(online[-1]["env_steps"]))


def find_runs(paths: list[Path | str], label_by: tuple[str, ...] = (), max_env_steps: int | None = None,
              metric: str = "eval") -> list[Run]:
    """Every fine-tuning run at or below `paths`: a folder with config.json and metrics.jsonl holding online
    evaluations. Raises OGPOError when there is none."""
    found: dict[Path, Run] = {}
    for path in map(Path, paths):
        if not path.exists():
            raise OGPOError(f"{path} does not exist")
        for config in sorted(path.rglob("config.json")):
            folder = config.parent.resolve()
            if folder not in found and (folder / "metrics.jsonl").exists():
                run = load_run(folder, label_by, max_env_steps, metric)
                if run is not None:
                    found[folder] = run
    if not found:
        raise OGPOError(f"no fine-tuning runs (config.json and metrics.jsonl with online evaluations) under "
                        f"{', '.join(map(str, paths))}")
    return list(found.values())


def group_runs(runs: list[Run]) -> dict[str, dict[str, list[Run]]]:
    """task -> label -> runs (one per seed), sorted by name; two runs of one seed in a group are an error."""
    groups: dict[str, dict[str, list[Run]]] = {}
    for run in sorted(runs, key=lambda r: (r.task, r.label, r.seed)):
        group = groups.setdefault(run.task, {}).setdefault(run.label, [])
        twin = next((other for other in group if other.seed == run.seed), None)
        if twin is not None:
            raise OGPOError(f"{twin.path} and {run.path} are both seed {run.seed} of {run.label!r} on {run.task}; "
                            f"pass --label-by with the config key that tells them apart")
        group.append(run)
    return groups


# --- the report ----------------------------------------------------------------------------------------------------

def summarize(runs: list[Run], root: Path | None = None) -> dict:
    """The report's numbers for the seeds of one (task, label); run paths relative to `root` when given (so a
    committed report names no machine's directories)."""
    grid = common_grid([r.steps for r in runs], min(r.eval_every for r in runs))  # (G,)
    curves = np.stack([on_grid(r.steps, r.success, grid) for r in runs])  # (S, G)
    mean, half = t_interval(curves)
    final = np.array([r.success[-1] for r in runs])  # (S,)
    final_mean, final_half = t_interval(final)
    dip_value, dip_step = dip(grid, mean)
    summary = {
        "seeds": [r.seed for r in runs], "runs": [str(r.path.relative_to(root) if root else r.path) for r in runs],
        "env_steps": sorted({r.env_steps for r in runs}), "evaluated_to": int(grid[-1]),
        "eval_every": min(r.eval_every for r in runs),
        "eval_episodes": sorted({r.eval_episodes for r in runs}),
        "final_episodes": sorted({r.final_episodes for r in runs}),
        "start": float(mean[0]),
        "final": {"mean": float(final_mean), "ci": None if final_half is None else float(final_half),
                  "values": final.tolist()},
        "final_iqm": None,
        "steps_to": {str(t): {"env_steps": steps_to_threshold(grid, mean, t),
                              "seeds_reached": int((curves >= t - TOLERANCE).any(axis=1).sum())} for t in THRESHOLDS},
        "dip": {"value": dip_value, "env_steps": dip_step},
        "wall": [{"seed": r.seed, "seconds": round(r.wall_s, 1), "env_steps": r.stepped} for r in runs],
        "curve": {"env_steps": grid.astype(int).tolist(), "mean": mean.tolist(),
                  "ci_low": None if half is None else (mean - half).tolist(),
                  "ci_high": None if half is None else (mean + half).tolist()},
    }
    if len(runs) >= MIN_IQM_SEEDS:
        low, high = bootstrap_iqm_ci(final)
        summary["final_iqm"] = {"iqm": float(iqm(final)), "ci_low": float(low), "ci_high": float(high)}
    return summary


def finished(run: Run) -> bool:
    """Whether the run's evaluations reach its budget (within half an eval interval: env steps come in chunks)."""
    return run.steps[-1] >= run.env_steps - run.eval_every / 2


def areas_under_curve(runs: list[Run], grid: np.ndarray) -> np.ndarray:
    """Each seed's success curve averaged over grid (G,) by the trapezoid rule: its mean success from grid[0]
    to grid[-1], the sample-efficiency figure that rewards getting there sooner. Returns (S,)."""
    curves = np.stack([on_grid(r.steps, r.success, grid) for r in runs])  # (S, G)
    return trapezoid(curves, grid, axis=1) / (grid[-1] - grid[0])


def versus(reference: list[Run], other: list[Run]) -> dict:
    """Reference against another label of one task, seeds independent: the difference (reference − other) of final
    success and of the area under the success curve (on the grid both labels' seeds cover), each with its Welch
    95% interval and `verdict`. A pair with an unfinished run gets "not shown": the claim is about the budget."""
    both = reference + other
    grid = common_grid([r.steps for r in both], min(r.eval_every for r in both))  # (G,)
    final = welch_interval([r.success[-1] for r in reference], [r.success[-1] for r in other])
    area = welch_interval(areas_under_curve(reference, grid), areas_under_curve(other, grid)) if grid.size > 1 else None
    done = all(map(finished, both))
    return {"seeds": [len(reference), len(other)], "finished": done, "area_to": int(grid[-1]),
            "final": final, "final_verdict": verdict(final) if done else "not shown",
            "area": area, "area_verdict": verdict(area) if done else "not shown"}


def last_q_vs_mc(runs: list[Run], max_env_steps: int | None) -> tuple[list[float], list[float], list[dict]]:
    """Pairs of each run's last evaluation (within `max_env_steps`) pooled over seeds, and each run's summary."""
    q, mc, per_run = [], [], []
    for run in runs:
        evals = [e for e in read_q_vs_mc(run.path) if max_env_steps is None or e["env_steps"] <= max_env_steps]
        if not evals or len(evals[-1]["q"]) < 2:
            continue
        last = evals[-1]
        q += last["q"]
        mc += last["mc"]
        rq, rmc = np.asarray(last["q"]), np.asarray(last["mc"])
        corr = float(np.corrcoef(rq, rmc)[0, 1]) if rq.std() > 0 and rmc.std() > 0 else 0.0
        per_run.append({"env_steps": last["env_steps"], "bias": float((rq - rmc).mean()), "corr": corr})
    return q, mc, per_run


RECORDS_DIR = "runs"
RECORD_FILES = ("config.json", "metrics.jsonl", "sweep.json", "provenance.json")
"""What a report reads of a run directory, with the Q-vs-Monte-Carlo file of its last evaluation."""


def keep_records(runs: list[Run], root: Path, dest: Path, max_env_steps: int | None) -> None:
    """Copy what the report reads of each run (no checkpoints) into `dest`, under `root`'s name and the run's path
    below it, so the report can be rebuilt from `dest` alone once the run directories are gone."""
    for run in runs:
        target = dest / root.name / run.path.relative_to(root)
        if target.resolve() == run.path.resolve():
            continue  # a report rebuilt from its own records
        target.mkdir(parents=True, exist_ok=True)
        for name in RECORD_FILES:
            if (run.path / name).exists():
                shutil.copy2(run.path / name, target / name)
        evals = [e for e in read_q_vs_mc(run.path) if max_env_steps is None or e["env_steps"] <= max_env_steps]
        shutil.rmtree(target / "q_vs_mc", ignore_errors=True)  # an interim report's kept evaluation is stale
        if evals:
            (target / "q_vs_mc").mkdir()
            shutil.copy2(run.path / "q_vs_mc" / f"{evals[-1]['env_steps']}.json", target / "q_vs_mc")


def legend_labels(labels: list[str]) -> list[str]:
    """The labels without the words all of them share (e.g. `--label-by` values that do not vary), so a legend
    of long labels shows what tells its lines apart."""
    words = [label.split(" ") for label in labels]
    shared = set.intersection(*map(set, words)) if len(labels) > 1 else set()
    return [" ".join(w for w in label_words if w not in shared) or label for label, label_words in zip(labels, words)]


def plot_task(task: str, labels: dict[str, dict], path: Path, title: str | None = None) -> Path:
    """Mean success rate against env steps, one line and 95% band per label, dotted lines at the thresholds.
    The legend names what differs between the labels, below the axes."""
    # The Figure API without pyplot: no global backend state, and it renders with Agg.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for (label, summary), shown in zip(labels.items(), legend_labels(list(labels))):
        curve = summary["curve"]
        (line,) = ax.plot(curve["env_steps"], curve["mean"], label=f"{shown} (n={len(summary['seeds'])})")
        if curve["ci_low"] is not None:
            # Drawn within [0, 1], where success rates live (the table keeps the unclipped t interval).
            ax.fill_between(curve["env_steps"], np.clip(curve["ci_low"], 0, 1), np.clip(curve["ci_high"], 0, 1),
                            color=line.get_color(), alpha=0.2)
    for threshold in THRESHOLDS:
        ax.axhline(threshold, color="gray", linestyle=":", linewidth=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
    ax.set_title(f"{title}: {task}" if title else task)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # with the legend below the axes
    return path


def _steps_cell(reached: dict, num_seeds: int) -> str:
    steps = "not reached" if reached["env_steps"] is None else f"{reached['env_steps']:,}"
    return f"{steps} ({reached['seeds_reached']}/{num_seeds})"


def _row(label: str, s: dict) -> list[str]:
    n = len(s["seeds"])
    final = f"{s['final']['mean']:.2f}" + ("" if s["final"]["ci"] is None else f" ± {s['final']['ci']:.2f}")
    q = s["final_iqm"]
    final_iqm = "—" if q is None else f"{q['iqm']:.2f} [{q['ci_low']:.2f}, {q['ci_high']:.2f}]"
    dip_cell = f"{s['dip']['value']:.2f}" + (f" at {s['dip']['env_steps']:,}" if s["dip"]["value"] > 0 else "")
    return [label, str(n), f"{s['start']:.2f}", final, final_iqm,
            *(_steps_cell(s["steps_to"][str(t)], n) for t in THRESHOLDS), dip_cell,
            env_steps_cell(s), episodes_cell(s)]


def episodes_cell(s: dict) -> str:
    """`50`, or `25 (final 50)` where the final evaluation ran more episodes than those between."""
    between, final = ("/".join(map(str, s[key])) for key in ("eval_episodes", "final_episodes"))
    return between if final == between else f"{between} (final {final})"


def env_steps_cell(s: dict) -> str:
    """The budget, and where the seeds' common evaluations end when that is short of it (a stopped sweep)."""
    budget = "/".join(f"{v:,}" for v in s["env_steps"])
    short = s["evaluated_to"] < min(s["env_steps"]) - s["eval_every"] / 2
    return f"{s['evaluated_to']:,} of {budget}" if short else budget


def wall_cell(wall: dict) -> str:
    """`seed 0: 1 h 33 min for 50,000 env steps (8.9 env steps/s)`."""
    minutes = round(wall["seconds"] / 60)
    took = (f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min" if minutes
            else f"{wall['seconds']:.0f} s")
    rate = wall["env_steps"] / wall["seconds"] if wall["seconds"] > 0 else float("nan")
    return f"seed {wall['seed']}: {took} for {wall['env_steps']:,} env steps ({rate:.1f} env steps/s)"


def _difference_cell(interval: dict | None) -> str:
    if interval is None:
        return "— (fewer than 2 seeds)"
    return f"{interval['difference']:+.2f} [{interval['ci_low']:+.2f}, {interval['ci_high']:+.2f}]"


def versus_lines(reference: str, pairs: dict) -> list[str]:
    """The `--versus` table of one task: reference minus each other label, with the verdicts."""
    lines = [f"{reference} against each other label (difference {reference} − other, Welch 95% interval, seeds "
             "independent; the area is the mean success over the env steps both labels' seeds cover):", "",
             f"| {reference} vs | seeds | final difference [95% CI] | final | area difference [95% CI] | area |",
             "|---|---|---|---|---|---|"]
    for label, pair in pairs.items():
        unfinished = "" if pair["finished"] else " (unfinished)"
        lines.append(f"| {label} | {pair['seeds'][0]} vs {pair['seeds'][1]} | {_difference_cell(pair['final'])} | "
                     f"{pair['final_verdict']}{unfinished} | {_difference_cell(pair['area'])} to "
                     f"{pair['area_to']:,} | {pair['area_verdict']}{unfinished} |")
    return lines + ["", "holds: the interval is above 0; does not hold: below 0; not shown: it covers 0, a label "
                    "has fewer than 2 seeds, or a run has not reached its budget.", ""]


def markdown(report: dict) -> str:
    """report.md: one table per task with its plot."""
    header = ["label", "seeds", "start", "final ± 95% CI", f"final IQM [95% CI] ({MIN_IQM_SEEDS}+ seeds)",
              *(f"steps to {t:.0%} (seeds)" for t in THRESHOLDS), "dip", "env steps", "eval episodes"]
    lines = [f"# {report['title']}", "", f"Evaluation read: `{report['metric']}/success_rate`.", "",
             provenance_line(report["provenance"]), ""]
    for task, entry in report["tasks"].items():
        lines += [f"## {task}", "", f"![{task}]({entry['plot']})", "",
                  "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(_row(label, s)) + " |" for label, s in entry["labels"].items()]
        lines.append("")
        for reference, pairs in entry["versus"].items():
            lines += versus_lines(reference, pairs)
        if entry.get("q_vs_mc_plot"):
            lines += ["Critic against Monte-Carlo returns at each run's last evaluation (target critic's Q of the "
                      "executed chunk vs the discounted return collected from that decision point on; DSRL's noise "
                      "critic: its Q of the noise the chunk came from, vs the return in its chunk-level reward):", "",
                      f"![{task} Q vs MC]({entry['q_vs_mc_plot']})", "", "| label | mean Q − return | corr(Q, return) |",
                      "|---|---|---|"]
            for label, s in entry["labels"].items():
                runs = s.get("q_vs_mc") or []
                if runs:
                    lines.append(f"| {label} | {np.mean([r['bias'] for r in runs]):.2f} | "
                                 f"{np.mean([r['corr'] for r in runs]):.2f} |")
            lines.append("")
    lines += ["Wall time per run (its processes' own clock at its last metrics row, resumes included; the machine's "
              "load is the sweep's):", ""]
    for task, entry in report["tasks"].items():
        for label, s in entry["labels"].items():
            lines.append(f"- {task} {label}: " + "; ".join(wall_cell(w) for w in s["wall"]))
    lines.append("")
    lines.append("Success rates over seeds, each run interpolated onto a common grid up to the last env step every "
                 "seed reached. start: mean at step 0 (the BC policy); final: each seed's last evaluation; steps to "
                 "X%: first grid step where the mean curve reaches X% (seeds reaching it on their own); dip: start "
                 "minus the minimum of the mean curve, and where it occurs; env steps: the budget (\"X of budget\" "
                 "where the seeds' evaluations stop at X, as in a sweep that has not finished).")
    return "\n".join(lines) + "\n"


def build_report(paths: list[Path | str], out: Path | str = "report", title: str | None = None,
                 label_by: tuple[str, ...] = (), max_env_steps: int | None = None,
                 metric: str = "eval", records: bool = False, references: tuple[str, ...] = ()) -> tuple[dict, str]:
    """Find the runs under `paths` and write <task>.png, <task>-q_vs_mc.png, report.md and report.json into `out`
    (with `records`, also each run's record files under `out/runs`: `keep_records`; with `references`, each of
    those labels against each other label of its task: `versus`); returns the report and its markdown."""
    groups = group_runs(find_runs(paths, tuple(label_by), max_env_steps, metric))
    found = sorted({label for labels in groups.values() for label in labels})
    missing = [reference for reference in references if reference not in found]
    if missing:
        raise OGPOError(f"--versus {', '.join(map(repr, missing))}: not a label of these runs; their labels: "
                        f"{', '.join(found)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"title": title or "OGPO report", "label_by": list(label_by), "max_env_steps": max_env_steps,
              "metric": metric, "versus": list(references), "tasks": {}}
    every = [run for labels in groups.values() for runs in labels.values() for run in runs]
    root = Path(os.path.commonpath([run.path for run in every])) if len(every) > 1 else every[0].path.parent
    report["runs_root"] = root.name  # runs are named relative to it
    report["provenance"] = report_provenance(every, root)
    if records:
        keep_records(every, root, out / RECORDS_DIR, max_env_steps)
    for task, labels in groups.items():
        summaries = {label: summarize(runs, root) for label, runs in labels.items()}
        plot = plot_task(task, summaries, out / f"{task}.png", title)
        pairs = {}
        for label, runs in labels.items():
            q, mc, summaries[label]["q_vs_mc"] = last_q_vs_mc(runs, max_env_steps)
            pairs[label] = (q, mc)
        q_plot = q_vs_mc_figure(pairs, out / f"{task}-q_vs_mc.png", f"{task}: critic vs Monte-Carlo")
        report["tasks"][task] = {"plot": plot.name, "labels": summaries, "q_vs_mc_plot": q_plot.name if q_plot else None}
        report["tasks"][task]["versus"] = {
            reference: {label: versus(labels[reference], runs) for label, runs in labels.items() if label != reference}
            for reference in references if reference in labels}
    text = markdown(report)
    (out / "report.md").write_text(text)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report, text
