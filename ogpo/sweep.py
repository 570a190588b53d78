"""`ogpo sweep`: a grid of fine-tuning runs (task x method x variant x seed), each from its task's shared BC start.

    SWEEP_DIR/<task>/bc                    the task's clip-BC run, built first (or `--bc TASK=RUN_DIR`)
    SWEEP_DIR/<task>/<label>/seed<k>       one ordinary run directory per run, plus a sweep.json naming its cell
    SWEEP_DIR/sweep_state.json             runs that ended (finished or failed, with the error)
    SWEEP_DIR/.sweep.lock                  held by the sweep running on this directory

A label is the method, or `method/variant` for a named override set of the grid file's `[variants]` table. As in
the paper, every method and seed of a task fine-tunes from the same BC checkpoint. Running the same sweep again
skips finished runs, resumes interrupted ones from their latest checkpoint and restarts the ones that died before
their first checkpoint. Runs are Ray tasks (a local Ray, or a cluster by `--address` whose nodes share
SWEEP_DIR); `--local` runs them one after another in this process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import time
import tomllib
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ogpo import Interrupted, OGPOError
from ogpo.algos import ALGORITHMS, pretrains_critic_offline
from ogpo.pipeline import DEMO_SEED_OFFSET, generate_demos
from ogpo.config import RunConfig, TrainConfig, apply_overrides, build_config
from ogpo.data import read_demos
from ogpo.data.demoset import DemoSet
from ogpo.envs.registry import get_task
from ogpo.train.checkpoint import load_checkpoint, write_json_atomic
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain
from ogpo.train.rundir import checkout_relative, hold_lock

GRID_KEYS = ("tasks", "algos", "seeds", "preset", "set", "bc", "variants")
RESERVED = {"train.task": "tasks", "train.algo": "algos", "train.seed": "seeds", "preset": "preset"}
"""Keys the grid itself sets; an override of one names the grid key to use instead."""
NAME = re.compile(r"[A-Za-z0-9_.+-]+")
"""Characters a variant name may have (it becomes a directory name)."""


# ---------------------------------------------------------------------------------------------------------------
# The grid


BASE = "base"  # `--variants base`: the runs of the grid without a variant


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: dict[str, Any]
    algos: tuple[str, ...] | None = None
    """Methods the variant applies to, where they are in the grid (None: all methods of the grid)."""


@dataclass
class Grid:
    tasks: list[str]
    algos: list[str]
    seeds: list[int]
    preset: str = "cpu"
    overrides: dict[str, Any] = field(default_factory=dict)
    """Applied to every run and to the BC starts the sweep builds."""
    variants: list[Variant] = field(default_factory=list)
    bc: dict[str, Path] = field(default_factory=dict)
    """An existing BC run per task, used instead of building SWEEP_DIR/<task>/bc."""
    only_variants: list[str] | None = None
    """Run only these variants (`base`: the runs without a variant); None runs them all."""
    grid_file: str | None = None
    """The --grid file, as given (recorded in each run's sweep.json); None: flags only."""


@dataclass
class RunSpec:
    task: str
    method: str
    variant: str | None
    seed: int
    overrides: dict[str, Any]
    """The grid's overrides, then the variant's."""
    grid_file: str | None = None
    """The grid file the sweep read (None: flags only)."""

    @property
    def label(self) -> str:
        return self.method if self.variant is None else f"{self.method}/{self.variant}"

    def path(self, out: Path) -> Path:
        return out / self.task / self.label / f"seed{self.seed}"

    def record(self) -> dict:
        """The run's sweep.json."""
        return {"task": self.task, "method": self.method, "variant": self.variant, "seed": self.seed,
                "label": self.label, "overrides": self.overrides, "grid_file": self.grid_file}

    def describe(self) -> str:
        return f"{self.task} {self.label} seed{self.seed}"


def parse_assignments(items: list[str], flag: str) -> dict[str, str]:
    """`KEY=VALUE` strings as a dict."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise OGPOError(f"{flag} takes KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables as dotted keys: `[set] train.env_steps = 1` and `"train.env_steps" = 1` agree."""
    out = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def read_grid_file(path: Path) -> dict:
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as err:
        raise OGPOError(f"grid file {path} does not exist") from err
    except tomllib.TOMLDecodeError as err:
        raise OGPOError(f"grid file {path} is not valid TOML: {err}") from err
    unknown = sorted(set(data) - set(GRID_KEYS))
    if unknown:
        raise OGPOError(f"grid file {path}: unknown key(s) {', '.join(unknown)}; it takes {', '.join(GRID_KEYS)}")
    for key, kind in (("tasks", list), ("algos", list), ("seeds", list), ("preset", str), ("set", dict),
                      ("bc", dict), ("variants", dict)):
        if key in data and not isinstance(data[key], kind):
            raise OGPOError(f"grid file {path}: {key} must be a {'table' if kind is dict else kind.__name__}")
    return data


def parse_variant(name: str, table: Any) -> Variant:
    if not isinstance(table, dict):
        raise OGPOError(f"variant {name!r} must be a table of overrides, e.g. [variants.{name}]")
    table = dict(table)
    algos = table.pop("algos", None)
    if algos is not None and not isinstance(algos, list):
        raise OGPOError(f"variant {name!r}: algos must be a list of methods, e.g. algos = [\"ogpo+\"]")
    return Variant(name, flatten(table), tuple(algos) if algos is not None else None)


def grid_from_args(args: argparse.Namespace) -> Grid:
    """Flags over the --grid file: lists given as flags replace the file's, --set and --bc add to its tables."""
    data = read_grid_file(Path(args.grid)) if args.grid else {}
    bc = {**data.get("bc", {}), **parse_assignments(args.bc or [], "--bc")}
    return Grid(
        tasks=list(args.tasks or data.get("tasks", [])),
        algos=list(args.algos or data.get("algos", [])),
        seeds=list(args.seeds if args.seeds is not None else data.get("seeds", [0])),
        preset=args.preset or data.get("preset", "cpu"),
        overrides={**flatten(data.get("set", {})), **parse_assignments(args.set or [], "--set")},
        variants=[parse_variant(name, table) for name, table in data.get("variants", {}).items()],
        bc={task: Path(path) for task, path in bc.items()},
        only_variants=list(args.variants) if args.variants else None,
        grid_file=checkout_relative(args.grid) if args.grid else None,
    )


def expand(grid: Grid) -> list[RunSpec]:
    """Every run: task x method x (no variant, then each variant of the method) x seed."""
    specs = []
    for task in dict.fromkeys(grid.tasks):
        for algo in dict.fromkeys(grid.algos):
            variants = [None, *(v for v in grid.variants if v.algos is None or algo in v.algos)]
            if grid.only_variants is not None:
                variants = [v for v in variants if (v.name if v else BASE) in grid.only_variants]
            for variant in variants:
                for seed in dict.fromkeys(grid.seeds):
                    overrides = {**grid.overrides, **(variant.overrides if variant else {})}
                    specs.append(RunSpec(task, algo, variant.name if variant else None, int(seed), overrides,
                                         grid.grid_file))
    return specs


# ---------------------------------------------------------------------------------------------------------------
# Configs


def run_config(preset: str, spec: RunSpec, bc_policy: dict | None = None, extra: dict | None = None) -> RunConfig:
    """The run's config; with the BC checkpoint's policy settings, the network is the one it holds (as in
    `ogpo finetune`), with the run's own `policy.*` overrides on top. `extra`: execution settings."""
    cfg = build_config(preset, task=spec.task, algo=spec.method,
                       overrides={**spec.overrides, **(extra or {}), "train.seed": spec.seed})
    if bc_policy is not None:
        cfg.policy = RunConfig.from_dict({"policy": bc_policy}).policy
        apply_overrides(cfg, {k: v for k, v in spec.overrides.items() if k.startswith("policy.")})
    return cfg


def bc_config(grid: Grid, task: str, extra: dict) -> RunConfig:
    """The config of a BC start the sweep builds: the grid's overrides, seed 0 whatever the runs' seeds."""
    return build_config(grid.preset, task=task, overrides={**grid.overrides, **extra})


def execution_overrides(task: str, overrides: dict, cpus_per_run: int) -> dict:
    """Each run (side by side on Ray, or one after another with --local) gets `cpus_per_run` torch threads and
    (robosuite) env worker processes, where -1 would mean one per core of the whole machine, unless the grid sets
    these keys."""
    extra = {"train.threads": cpus_per_run}
    if get_task(task).env_workers:
        extra["train.env_workers"] = cpus_per_run
    return {k: v for k, v in extra.items() if k not in overrides}


GPU_SHARE = 0.25
"""GPUs a CUDA run requests from Ray unless --gpus-per-run says otherwise: four runs share one GPU."""


def run_gpus(overrides: dict, gpus_per_run: float | None = None) -> float:
    """Ray GPUs for a run with these overrides: none on CPU; on CUDA `gpus_per_run`, default GPU_SHARE. A CUDA run
    must ask, since Ray hides the GPUs (CUDA_VISIBLE_DEVICES) from a task that requests none."""
    if not str(overrides.get("train.device", TrainConfig.device)).startswith("cuda"):
        return 0.0
    return GPU_SHARE if gpus_per_run is None else gpus_per_run


def typed(cfg: RunConfig, overrides: dict) -> dict:
    """The overrides as the config holds them, so `--set train.env_steps=200` and TOML's 200 record alike."""
    return {key: getattr(getattr(cfg, key.partition(".")[0]), key.partition(".")[2]) for key in overrides}


def needs_demos(cfg: RunConfig) -> bool:
    """Demonstrations go into the replay buffer, or the method pretrains its critic offline on them (calql, wsrl, qc)."""
    return cfg.train.demos_in_buffer or pretrains_critic_offline(cfg)


def bc_demos(cfg: RunConfig, bc_path: Path) -> DemoSet | None:
    """The BC run's own demonstration file, where the method needs demonstrations (as `ogpo finetune` does)."""
    if not needs_demos(cfg):
        return None
    task = get_task(cfg.train.task)
    return read_demos(bc_path / task.demo_file, task)


# ---------------------------------------------------------------------------------------------------------------
# The plan: validate the whole grid, then decide what happens to each BC start and run


@dataclass
class BCStart:
    task: str
    path: Path
    action: str
    """use (given by --bc), reuse (finished), build, or rebuild (an unfinished attempt is there)."""


@dataclass
class Job:
    spec: RunSpec
    path: Path
    action: str
    """skip (finished), resume (from a checkpoint), restart (died before its first checkpoint), start or held (failed
    before, not rerun without --retry-failed)."""
    checkpoint_steps: int | None = None
    """Env steps of the latest checkpoint."""
    error: str | None = None
    """The error of its last try, where the sweep's state file records it as failed."""


@dataclass
class Plan:
    preset: str
    starts: list[BCStart]
    jobs: list[Job]


def bc_finished(path: Path) -> bool:
    """clip-BC saves its checkpoint at every evaluation below the threshold, and its start as handed over with
    `finished` (starts built before that: once one reached the threshold or the step budget). A start that a
    signal stopped (its newest checkpoint is the `bc-stopped` one) is not, and is rebuilt, which gives the same
    start: demonstrations and training are seeded."""
    try:
        meta, _ = load_checkpoint(path, groups=())
    except OGPOError:
        return False
    if meta.get("kind") != "bc":
        return False
    if meta.get("finished"):
        return True
    p = meta["config"]["pretrain"]
    clipped = 0 < p["clip_threshold"] <= 1 and meta["bc_success"] >= p["clip_threshold"]
    return clipped or meta["bc_steps"] >= p["max_steps"]


def plan_bc(task: str, grid: Grid, out: Path) -> BCStart:
    if task in grid.bc:
        load_checkpoint(grid.bc[task], groups=())  # a clear error if it holds no checkpoint
        return BCStart(task, grid.bc[task], "use")
    path = out / task / "bc"
    if bc_finished(path):
        return BCStart(task, path, "reuse")
    return BCStart(task, path, "rebuild" if path.exists() else "build")


STATE_FILE = "sweep_state.json"
"""SWEEP_DIR/sweep_state.json: {"runs": {run dir relative to SWEEP_DIR: {"status", "error", "updated"}}}, written
by the sweep as each run ends."""


def read_state(out: Path) -> dict:
    path = out / STATE_FILE
    if not path.exists():
        return {"runs": {}}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise OGPOError(f"{path} is not valid JSON ({err}); delete it to forget which runs failed") from err


def record_outcome(out: Path, outcome: "Outcome") -> None:
    """Write a run's end (finished or failed, with the error) into the sweep's state file."""
    if outcome.status not in ("finished", "skipped", "failed") or outcome.job.action == "held":
        return
    state = read_state(out)
    state["runs"][str(outcome.job.path.relative_to(out))] = {
        "status": "failed" if outcome.status == "failed" else "finished", "error": outcome.message,
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S")}
    out.mkdir(parents=True, exist_ok=True)  # a run can fail before anything made the sweep directory
    write_json_atomic(out / STATE_FILE, state)


# Overrides that decide only how a run is saved and logged, never what it learns: a grid may change them between
# sweeps (say, to checkpoint more often before a long resume), and a resumed run takes the new values.
BOOKKEEPING_KEYS = ("train.checkpoint_every", "train.keep_checkpoints", "train.log_every")


def learning_overrides(overrides: dict) -> dict:
    return {k: v for k, v in overrides.items() if k not in BOOKKEEPING_KEYS}


def plan_job(spec: RunSpec, out: Path, state: dict | None = None, retry_failed: bool = False) -> Job:
    """What a run directory needs: its latest checkpoint's metadata says whether the loop completed, the sweep's
    state file whether its last try failed (rerun only with `retry_failed`; the others are planned the same either
    way, as Ray Tune's resume_errored adds errored trials to the unfinished ones it resumes)."""
    path = spec.path(out)
    record = (state or {"runs": {}})["runs"].get(str(path.relative_to(out)), {})
    failed = record.get("status") == "failed"
    if failed and not retry_failed:
        return Job(spec, path, "held", error=record.get("error"))
    if (path / "sweep.json").exists():
        stored = json.loads((path / "sweep.json").read_text())["overrides"]
        if learning_overrides(stored) != learning_overrides(spec.overrides):
            raise OGPOError(f"{path} was started with overrides {stored}, not {spec.overrides}; pass another --out "
                            "or delete that run directory")
    return as_on_disk(Job(spec, path, "start"))


def as_on_disk(job: Job) -> Job:
    """`job` with the action its run directory asks for now: skip or resume from its latest checkpoint, restart a
    run that died before its first checkpoint, or start. Planning asks it, and so does each run again when it
    executes: Ray retries the task of a worker that died, and the retry finds what the first try left."""
    if (job.path / "checkpoints" / "latest").exists():
        meta, _ = load_checkpoint(job.path, groups=())
        return replace(job, action="skip" if meta["loop"]["complete"] else "resume",
                       checkpoint_steps=meta["loop"]["env_steps"])
    return replace(job, action="restart" if (job.path / "config.json").exists() else "start")


def make_plan(grid: Grid, out: Path, retry_failed: bool = False) -> Plan:
    """Check every task, method, variant and override of the grid before anything starts; OGPOError if one is wrong."""
    for key, values in (("tasks", grid.tasks), ("algos", grid.algos), ("seeds", grid.seeds)):
        if not values:
            raise OGPOError(f"the grid has no {key}: pass --{key} or set `{key} = [...]` in the --grid file")
    for task in grid.tasks:
        get_task(task)
    for algo in grid.algos:
        if algo not in ALGORITHMS:
            raise OGPOError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)} (see `ogpo algos`)")
    if any(not isinstance(seed, int) or seed < 0 for seed in grid.seeds):
        raise OGPOError(f"seeds must be non-negative integers, got {grid.seeds}")
    for task in grid.bc:
        if task not in grid.tasks:
            raise OGPOError(f"--bc names task {task!r}, which is not in the grid's tasks {grid.tasks}")
    sources = [("--set / [set]", grid.overrides)] + [(f"variant {v.name!r}", v.overrides) for v in grid.variants]
    for where, overrides in sources:
        for key in overrides:
            if key in RESERVED:
                raise OGPOError(f"{where} sets {key}; the grid sets it from `{RESERVED[key]}` instead")
    unknown = sorted(set(grid.only_variants or ()) - {BASE, *(v.name for v in grid.variants)})
    if unknown:
        raise OGPOError(f"--variants names {', '.join(unknown)}, which the grid does not define; it has "
                        f"{', '.join([BASE, *(v.name for v in grid.variants)])}")
    for variant in grid.variants:
        if variant.name == BASE:
            raise OGPOError(f"variant name {BASE!r} is reserved for the runs without a variant")
        if not NAME.fullmatch(variant.name):
            raise OGPOError(f"variant name {variant.name!r} may only hold letters, digits and _ . + -")
        unknown = [a for a in variant.algos or () if a not in ALGORITHMS]
        if unknown:
            raise OGPOError(f"variant {variant.name!r} applies to unknown algorithm(s) {unknown} (see `ogpo algos`)")
    starts = {task: plan_bc(task, grid, out) for task in dict.fromkeys(grid.tasks)}
    specs = expand(grid)
    for spec in specs:
        try:
            start = starts[spec.task]
            bc_policy = load_checkpoint(start.path, groups=())[0]["config"]["policy"] if start.action == "use" else None
            cfg = run_config(grid.preset, spec, bc_policy)
            if cfg.policy.kind not in ALGORITHMS[spec.method].policies:
                raise OGPOError(f"{spec.method} does not take a {cfg.policy.kind} policy")
            if start.action == "use" and needs_demos(cfg) and not (start.path / get_task(spec.task).demo_file).exists():
                raise OGPOError(f"{spec.method} needs the BC run's demonstrations, but {start.path} has no "
                                f"{get_task(spec.task).demo_file}")
        except OGPOError as err:
            raise OGPOError(f"{spec.describe()}: {err}") from err
        spec.overrides = typed(cfg, spec.overrides)
    state = read_state(out)
    return Plan(grid.preset, list(starts.values()), [plan_job(spec, out, state, retry_failed) for spec in specs])


# ---------------------------------------------------------------------------------------------------------------
# One BC start, one run (in this process or as a Ray task; neither raises)


@dataclass
class BCResult:
    task: str
    path: Path
    error: str | None = None
    summary: dict | None = None
    interrupted: bool = False
    """A signal stopped it (`error` says where): its runs wait for the next sweep, which rebuilds it."""


@dataclass
class Outcome:
    job: Job
    status: str
    """skipped, finished, failed or interrupted (stopped on a signal)."""
    message: str = ""
    env_steps: int | None = None
    final_success: float | None = None
    seconds: float = 0.0


def failure(err: Exception, path: Path) -> str:
    """The error's message; for an unexpected error the traceback also goes to path/sweep_error.txt."""
    if isinstance(err, OGPOError):
        return str(err)
    message = f"{type(err).__name__}: {err}"
    if path.is_dir():
        (path / "sweep_error.txt").write_text(traceback.format_exc())
        message += f" (traceback in {path / 'sweep_error.txt'})"
    return message


def build_bc(task: str, cfg: RunConfig, path: Path) -> BCResult:
    """Scripted-expert demonstrations, then clip-BC, into `path` (an unfinished attempt there is removed first)."""
    try:
        shutil.rmtree(path, ignore_errors=True)
        path.mkdir(parents=True)
        demos = generate_demos(task, cfg.pretrain.num_demos, cfg.train.seed + DEMO_SEED_OFFSET, path)
        return BCResult(task, path, summary=pretrain(cfg, path, demos, progress=False))
    except Interrupted as err:
        return BCResult(task, path, error=str(err), interrupted=True)
    except Exception as err:  # noqa: BLE001 - a failed BC start fails its runs, not the sweep
        return BCResult(task, path, error=failure(err, path))


def adopt_bookkeeping(job: Job) -> None:
    """Write the grid's bookkeeping overrides into a resumed run's config.json and sweep.json."""
    changed = {k: v for k, v in job.spec.overrides.items() if k in BOOKKEEPING_KEYS}
    if not changed:
        return
    cfg = RunConfig.from_dict(json.loads((job.path / "config.json").read_text()))
    apply_overrides(cfg, changed)
    write_json_atomic(job.path / "config.json", cfg.to_dict())
    write_json_atomic(job.path / "sweep.json", job.spec.record())


def train(job: Job, bc_path: Path, preset: str, extra: dict, progress: bool) -> dict:
    """Resume the run from its checkpoint, or (re)start it from the BC checkpoint with its sweep.json."""
    if job.action == "resume":
        adopt_bookkeeping(job)
        return finetune(None, job.path, resume=True, progress=progress)  # under the run's own config.json
    if job.action == "restart":
        shutil.rmtree(job.path)
    bc_meta, _ = load_checkpoint(bc_path, groups=())
    cfg = run_config(preset, job.spec, bc_meta["config"]["policy"], extra)
    job.path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(job.path / "sweep.json", job.spec.record())
    return finetune(cfg, job.path, init_checkpoint=bc_path, demos=bc_demos(cfg, bc_path), progress=progress)


def execute(job: Job, bc: BCResult, preset: str, extra: dict, progress: bool = False) -> Outcome:
    start = time.time()
    if bc.error is not None and job.action != "resume":  # a resumed run no longer needs its BC checkpoint
        if bc.interrupted:
            return Outcome(job, "interrupted", f"its BC start {bc.path} was stopped before it finished")
        return Outcome(job, "failed", f"its BC start {bc.path} failed")
    try:
        job = as_on_disk(job)
        if job.action == "skip":  # a retried task whose first try finished
            return skipped(job)
        summary = train(job, bc.path, preset, extra, progress)
    except Interrupted as err:  # SIGTERM / SIGINT: checkpointed, resumed by the next sweep like any cut run
        return Outcome(job, "interrupted", str(err), seconds=time.time() - start)
    except Exception as err:  # noqa: BLE001 - one failed run does not stop the others
        return Outcome(job, "failed", failure(err, job.path), seconds=time.time() - start)
    (job.path / "sweep_error.txt").unlink(missing_ok=True)
    return Outcome(job, "finished", env_steps=summary["env_steps"], final_success=summary["final_success"],
                   seconds=time.time() - start)


def not_run(job: Job) -> Outcome:
    """A run the sweep leaves alone: skip (finished) or held (failed before)."""
    if job.action == "held":
        return Outcome(job, "failed", f"failed before: {job.error}; rerun it with --retry-failed")
    return skipped(job)


def skipped(job: Job) -> Outcome:
    """A finished run: env steps of its final checkpoint, success of its last evaluation in metrics.jsonl."""
    with (job.path / "metrics.jsonl").open() as f:
        rows = [json.loads(line) for line in f if line.strip()]
    last = [r for r in rows if r.get("phase") == "online" and "eval/success_rate" in r][-1]
    return Outcome(job, "skipped", env_steps=job.checkpoint_steps, final_success=last["eval/success_rate"])


# ---------------------------------------------------------------------------------------------------------------
# Output


def start_line(job: Job) -> str:
    if job.action == "resume":
        return f"{job.spec.describe()}: resumed (from its checkpoint at env step {job.checkpoint_steps})"
    if job.action == "restart":
        return f"{job.spec.describe()}: started (again: the last try died before its first checkpoint, nothing kept)"
    return f"{job.spec.describe()}: started"


def outcome_line(outcome: Outcome) -> str:
    where = outcome.job.spec.describe()
    if outcome.status in ("failed", "interrupted"):
        return f"{where}: {outcome.status} ({outcome.message})"
    detail = f"final success {outcome.final_success:.3f} at {outcome.env_steps} env steps"
    if outcome.status == "skipped":
        return f"{where}: skipped (finished earlier: {detail})"
    return f"{where}: finished ({detail}, {outcome.seconds:.0f} s)"


def bc_line(result: BCResult) -> str:
    if result.error is not None:
        return f"{result.task} bc: {'interrupted' if result.interrupted else 'failed'} ({result.error})"
    s = result.summary
    warning = f"\n  warning: {s['warning']}" if "warning" in s else ""
    return (f"{result.task} bc: finished (success {s['bc_success']:.3f} after {s['bc_steps']} BC steps) -> "
            f"{result.path}{warning}")


def plan_lines(plan: Plan) -> list[str]:
    """The dry run: each BC start and run, and what the sweep would do with it."""
    bc_words = {"use": "use the given BC run", "reuse": "reuse (finished)", "build": "build (demos, clip-BC)",
                "rebuild": "rebuild (the last attempt did not finish)"}
    run_words = {"skip": "skip (finished)", "resume": "resume from env step {}", "start": "start",
                 "restart": "start again (died before its first checkpoint)",
                 "held": "leave failed (pass --retry-failed to rerun it)"}
    lines = [f"{s.task} bc: {bc_words[s.action]} -> {s.path}" for s in plan.starts]
    lines += [f"{j.spec.describe()}: {run_words[j.action].format(j.checkpoint_steps)} -> {j.path}" for j in plan.jobs]
    return lines


def summary_table(outcomes: list[Outcome]) -> str:
    rows = [("task", "label", "seed", "status", "env steps", "final success")]
    for o in outcomes:
        s = o.job.spec
        rows.append((s.task, s.label, str(s.seed), o.status, "-" if o.env_steps is None else str(o.env_steps),
                     "-" if o.final_success is None else f"{o.final_success:.3f}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows)


# ---------------------------------------------------------------------------------------------------------------
# Execution (lines go through tqdm.write, which keeps a progress bar below them)


def import_ray():
    try:
        import ray
    except ImportError as err:
        raise OGPOError("`ogpo sweep` runs on Ray, which is not installed: pip install 'ogpo[sweep]', or pass --local "
                        "to run the grid one run after another in this process") from err
    return ray


NOT_RUN = ("skip", "held")


def run_local(plan: Plan, grid: Grid, out: Path, cpus_per_run: int = 1) -> list[Outcome]:
    """One BC start and run after another in this process, each with its own progress bar and `cpus_per_run`
    threads (and robosuite env workers). After a signal stops one, the rest wait for the next sweep."""
    results, stopped = {}, False
    for start in plan.starts:
        results[start.task] = BCResult(start.task, start.path)
        if start.action in ("build", "rebuild") and not stopped:
            tqdm.write(f"{start.task} bc: building the clip-BC start -> {start.path}")
            extra = execution_overrides(start.task, grid.overrides, cpus_per_run)
            results[start.task] = build_bc(start.task, bc_config(grid, start.task, extra), start.path)
            tqdm.write(bc_line(results[start.task]))
            stopped = results[start.task].interrupted
    outcomes = []
    for job in plan.jobs:
        if job.action in NOT_RUN:
            outcomes.append(not_run(job))
        elif stopped:
            outcomes.append(Outcome(job, "interrupted", "not started: the sweep was stopped by a signal"))
        else:
            tqdm.write(start_line(job))
            extra = execution_overrides(job.spec.task, job.spec.overrides, cpus_per_run)
            outcomes.append(execute(job, results[job.spec.task], plan.preset, extra, progress=True))
            record_outcome(out, outcomes[-1])
            stopped = outcomes[-1].status == "interrupted"
        tqdm.write(outcome_line(outcomes[-1]))
    return outcomes


def run_ray(plan: Plan, grid: Grid, cpus_per_run: int, address: str | None, out: Path,
            gpus_per_run: float | None = None) -> list[Outcome]:
    """BC starts and runs as Ray tasks of `cpus_per_run` CPUs (and `run_gpus` GPUs), runs depending on their task's
    BC start."""
    ray = import_ray()
    own = not ray.is_initialized()  # else use the Ray this process already started
    if own and address:
        ray.init(address=address)
    elif own:  # a new Ray of this machine's cores, even where another sweep's Ray is running
        ray.init(address="local", num_cpus=os.cpu_count())
    try:
        build_task = ray.remote(num_cpus=cpus_per_run)(build_bc)
        run_task = ray.remote(num_cpus=cpus_per_run)(execute)
        pending: dict[Any, BCStart | Job] = {}
        results: dict[str, Any] = {}
        for start in plan.starts:
            results[start.task] = BCResult(start.task, start.path)
            if start.action in ("build", "rebuild"):
                tqdm.write(f"{start.task} bc: building the clip-BC start -> {start.path}")
                extra = execution_overrides(start.task, grid.overrides, cpus_per_run)
                results[start.task] = build_task.options(num_gpus=run_gpus(grid.overrides, gpus_per_run)).remote(
                    start.task, bc_config(grid, start.task, extra), start.path)
                pending[results[start.task]] = start
        outcomes = {}
        for job in plan.jobs:
            if job.action in NOT_RUN:
                outcomes[job.path] = not_run(job)
                tqdm.write(outcome_line(outcomes[job.path]))
                continue
            tqdm.write(start_line(job))
            extra = execution_overrides(job.spec.task, job.spec.overrides, cpus_per_run)
            gpus = run_gpus(job.spec.overrides, gpus_per_run)
            pending[run_task.options(num_gpus=gpus).remote(job, results[job.spec.task], plan.preset, extra)] = job
        runs = sum(isinstance(item, Job) for item in pending.values())
        with tqdm(total=runs, desc="sweep", unit="run", mininterval=2) as bar:
            while pending:
                [ref], _ = ray.wait(list(pending), num_returns=1)
                item = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as err:  # the worker died: out of memory, killed, node lost
                    message = f"Ray: {str(err).strip().splitlines()[0]}"
                    is_bc = isinstance(item, BCStart)
                    result = BCResult(item.task, item.path, message) if is_bc else Outcome(item, "failed", message)
                if isinstance(result, BCResult):
                    tqdm.write(bc_line(result))
                    continue
                outcomes[item.path] = result
                record_outcome(out, result)
                tqdm.write(outcome_line(result))
                bar.update()
    finally:
        if own:
            ray.shutdown()
    return [outcomes[job.path] for job in plan.jobs]


LOCK_FILE = ".sweep.lock"


@contextlib.contextmanager
def sweep_lock(out: Path):
    """Hold SWEEP_DIR/.sweep.lock for the whole sweep: a second sweep on the same directory would rebuild BC starts
    and write run directories under the first one."""
    out.mkdir(parents=True, exist_ok=True)
    handle = hold_lock(out / LOCK_FILE, f"another `ogpo sweep` ({{holder}}) is running on {out}; wait for it to end, "
                       "or stop it (SIGTERM checkpoints its runs), then run this command again")
    try:
        yield
    finally:
        handle.close()  # releases the lock


def run_sweep(grid: Grid, out: Path, local: bool = False, address: str | None = None, cpus_per_run: int = 1,
              dry_run: bool = False, retry_failed: bool = False, gpus_per_run: float | None = None) -> list[Outcome]:
    """Validate the grid, then skip, resume or start each run; prints one line per run and a summary table."""
    if cpus_per_run < 1:
        raise OGPOError(f"--cpus-per-run must be at least 1, got {cpus_per_run}")
    if local and address:
        raise OGPOError("--address names a Ray cluster; drop it or --local")
    plan = make_plan(grid, out, retry_failed)
    address = None if local else address or os.environ.get("RAY_ADDRESS")  # `ray job submit` sets RAY_ADDRESS
    gpus = max((run_gpus(j.spec.overrides, gpus_per_run) for j in plan.jobs), default=0.0)
    per_run = f"{cpus_per_run} CPU(s)" + (f" and {gpus:g} GPU(s)" if gpus else "")
    where = "in this process" if local else f"on Ray ({address or 'local'}, {per_run} per run)"
    labels = len(dict.fromkeys(j.spec.label for j in plan.jobs))
    print(f"sweep {out}: {len(plan.jobs)} runs ({len(plan.starts)} task(s) x {labels} label(s) x "
          f"{len(dict.fromkeys(grid.seeds))} seed(s)), preset {grid.preset}, {where}")
    if dry_run:
        print("\n".join(plan_lines(plan)))
        return []
    if not local:
        import_ray()  # a missing Ray is reported before the sweep directory is created
    with sweep_lock(out):
        outcomes = (run_local(plan, grid, out, cpus_per_run) if local
                    else run_ray(plan, grid, cpus_per_run, address, out, gpus_per_run))
    print(summary_table(outcomes))
    counts = {status: sum(o.status == status for o in outcomes)
              for status in ("finished", "skipped", "failed", "interrupted")}
    print(", ".join(f"{n} {status}" for status, n in counts.items()))
    return outcomes


def sweep_from_args(args: argparse.Namespace) -> list[Outcome]:
    """`ogpo sweep`: OGPOError (exit code 2) if any run failed."""
    grid = grid_from_args(args)
    outcomes = run_sweep(grid, Path(args.out), args.local, args.address, args.cpus_per_run, args.dry_run,
                         args.retry_failed, args.gpus_per_run)
    failed = [o for o in outcomes if o.status == "failed"]
    stopped = [o for o in outcomes if o.status == "interrupted"]
    if stopped and not failed:
        raise Interrupted(f"{len(stopped)} of {len(outcomes)} runs stopped on a signal after a checkpoint; the same "
                          "command resumes them")
    if failed:
        raise OGPOError(f"{len(failed)} of {len(outcomes)} runs failed (see above; errors in "
                        f"{Path(args.out) / STATE_FILE}); the same command resumes the others, and with "
                        "--retry-failed reruns the failed ones")
    return outcomes
