"""The pipeline as plain functions: demonstrations -> clip-BC -> online fine-tuning -> evaluation. The command
line (`cli.py`) and sweeps (`sweep.py`) call these; so can users:

    import ogpo
    bc = ogpo.pretrain("cube-single", run_dir="runs/bc")                 # scripted demos, clip-BC
    ft = ogpo.finetune("runs/bc", run_dir="runs/ft", algo="ogpo+",
                       overrides={"train.env_steps": 20_000})
    policy = ogpo.load_policy("runs/ft")

Each returns the summary the matching command prints (with `run_dir`). `overrides` are `section.field` keys,
applied last (as `--section.field` flags are).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ogpo import OGPOError
from ogpo.config import RunConfig, apply_overrides, build_config
from ogpo.data.demoset import DemoSet

# Demonstrations, training envs (seed), evaluation (seed + 1) and the final demo evaluation use disjoint reset
# seeds, so no evaluated episode starts from a demonstrated initial state.
DEMO_SEED_OFFSET = 2
FINAL_EVAL_SEED_OFFSET = 1000


def generate_demos(task_name: str, episodes: int, seed: int, out: Path | None) -> DemoSet:
    """Roll a task's scripted expert.

    Arguments: `task_name` a task with a scripted expert (`ogpo tasks`); `episodes` how many; `seed` of the
    expert's resets and action noise; `out` None (keep them in memory), a file (its suffix picks the format:
    `.npz` OGBench, `.hdf5` robomimic, `.zarr` diffusion_policy) or a directory (the task's `demo_file` in it).

    Returns the `DemoSet`: flat per-step `observations` [N, O], `actions` [N, A] and `rewards` [N] in env units,
    `episode_ends` [E] and per-episode `success` [E]. A task without an expert raises OGPOError.

    Example:

        demos = ogpo.generate_demos("toy-pointmaze", 20, seed=0, out=None)
        print(demos.num_episodes, demos.success.mean())
    """
    from ogpo.envs.registry import get_task

    task = get_task(task_name)
    if task.expert is None:
        raise OGPOError(f"task {task_name!r} has no local scripted expert; pass a demonstration file with --demos")
    demos = task.expert(episodes, seed)
    if out is not None:
        from ogpo.data import write_demos

        write_demos(out / task.demo_file if out.is_dir() or not out.suffix else out, demos)
    return demos


def load_or_generate_demos(cfg: RunConfig, demos: str | Path | None, demo_filter: str | None,
                           run_dir: Path) -> DemoSet:
    """The demonstrations at `demos`, or (None) the task's scripted expert's, written into `run_dir`."""
    from ogpo.data import read_demos
    from ogpo.envs.registry import get_task

    if demos:
        return read_demos(demos, get_task(cfg.train.task), demo_filter)
    run_dir.mkdir(parents=True, exist_ok=True)
    return generate_demos(cfg.train.task, cfg.pretrain.num_demos, cfg.train.seed + DEMO_SEED_OFFSET, run_dir)


def _run_dir(run_dir: str | Path | None, default: str) -> Path:
    return Path(run_dir or f"runs/{default}-{time.strftime('%Y%m%d-%H%M%S')}")


def pretrain(task: str | None = None, run_dir: str | Path | None = None, *, demos: str | Path | DemoSet | None = None,
             demo_filter: str | None = None, preset: str = "cpu", overrides: dict[str, Any] | None = None,
             resume: str | Path | None = None, progress: bool = True) -> dict:
    """Clip-BC: train a flow or diffusion policy on demonstrations until its evaluated success reaches the weak
    start (`pretrain.clip_threshold`), or `resume` a BC run a signal stopped.

    Arguments: `task` a task name or spec (`get_task`); `run_dir` the run directory to create (default
    `runs/<task>-bc-<time>`); `demos` a file, a folder, a data-set root, a `DemoSet`, or None for the task's
    scripted expert (episodes written into `run_dir`); `demo_filter` a robomimic `mask/<filter>` split; `preset`
    "cpu" or "paper"; `overrides` {"section.field": value}, applied last; `resume` a stopped BC run to continue
    (on the demonstrations it recorded, unless `demos` is given); `progress` show a progress bar.

    Returns the summary `ogpo pretrain` prints, a dict with keys `run_dir`, `policy_kind`, `bc_steps`,
    `bc_success`, `clipped`, `bc_overshoot`, `bc_rollbacks` and `checkpoint`; with `pretrain.confirm_episodes`
    (the cpu preset's robomimic tasks) also `bc_check_success` and `bc_confirmed`, and `bc_success` is then the
    start's figure on the confirmation's fresh episodes.

    Example:

        bc = ogpo.pretrain("toy-pointmaze", run_dir="runs/bc", overrides={"pretrain.max_steps": 2000})
        print(bc["bc_success"], bc["checkpoint"])
    """
    from ogpo.train.checkpoint import find_checkpoint, load_checkpoint
    from ogpo.train.pretrain import STOPPED, pretrain as train_bc

    if resume:
        meta, _ = load_checkpoint(find_checkpoint(resume, STOPPED).path, groups=())
        cfg, path = RunConfig.from_dict(meta["config"]), Path(resume)
        if demos is None:
            demos, demo_filter = meta["demos"]["file"], meta["demos"]["filter"]
            if demos is None:
                raise OGPOError(f"{resume} was trained on demonstrations passed as a DemoSet; pass them again")
    else:
        cfg = build_config(preset, task=task, overrides=overrides)
        path = _run_dir(run_dir, f"{cfg.train.task}-bc")
    if isinstance(demos, DemoSet):
        demoset, demo_file = demos, None
    else:
        from ogpo.envs.registry import get_task

        demoset = load_or_generate_demos(cfg, demos, demo_filter, path)
        demo_file = str(Path(demos or path / get_task(cfg.train.task).demo_file).resolve())
    return {"run_dir": str(path), **train_bc(cfg, path, demoset, progress=progress, resume=bool(resume),
                                             demo_file=demo_file, demo_filter=demo_filter)}


def finetune_config(policy: str | Path, preset: str = "cpu", algo: str | None = None,
                    overrides: dict[str, Any] | None = None) -> RunConfig:
    """The fine-tuning config from BC checkpoint `policy`: its task and network, the preset, `algo`, overrides."""
    from ogpo.train.checkpoint import load_checkpoint

    meta, _ = load_checkpoint(policy, groups=())
    overrides = dict(overrides or {})
    overrides.setdefault("train.task", meta["task"]["name"])
    policy_overrides = {k: overrides.pop(k) for k in list(overrides) if k.startswith("policy.")}
    cfg = build_config(preset, algo=algo, overrides=overrides)
    cfg.policy = RunConfig.from_dict(meta["config"]).policy  # the network must be the one the checkpoint holds
    return apply_overrides(cfg, policy_overrides)


def finetune(policy: str | Path | None = None, run_dir: str | Path | None = None, *, algo: str | None = None,
             preset: str = "cpu", overrides: dict[str, Any] | None = None, demos: str | Path | None = None,
             demo_filter: str | None = None, resume: str | Path | None = None, checkpoint: str | None = None,
             progress: bool = True) -> dict:
    """Fine-tune a BC policy online, or `resume` a fine-tuning run.

    Arguments: `policy` a BC run or checkpoint directory (the task, network and normaliser come from it);
    `run_dir` the run directory to create (default `runs/<task>-<algo>-<time>`); `algo` the method (default
    "ogpo+"; `ogpo algos`); `preset` "cpu" or "paper"; `overrides` {"section.field": value}, applied last;
    `demos` / `demo_filter` the demonstrations for `train.demos_in_buffer` and the offline critic pretraining of
    calql and wsrl (default: the BC run's demonstration file); `resume` a run to continue under its own config;
    `checkpoint` with `resume`, the checkpoint to continue from (a name under RUN/checkpoints; default the newest
    intact one); `progress` show a progress bar.

    Returns the summary `ogpo finetune` prints, a dict with keys `run_dir`, `env_steps`, `start_success`,
    `final_success`, `eval_episodes`, `checkpoint`, `updates`, `timing` (seconds per phase) and `draining`. A run
    stopped by SIGTERM / SIGINT raises `ogpo.Interrupted` after writing its checkpoint.

    Example:

        ft = ogpo.finetune("runs/bc", run_dir="runs/ft", algo="ogpo+", overrides={"train.env_steps": 20_000})
        ogpo.finetune(resume="runs/ft")        # continue it later
    """
    from ogpo.algos import pretrains_critic_offline
    from ogpo.train.online import finetune as train_online

    if resume:
        return {"run_dir": str(resume), **train_online(None, resume, resume=True, checkpoint=checkpoint,
                                                       progress=progress)}
    if checkpoint:
        raise OGPOError("--checkpoint picks the checkpoint to resume from: pass it with --resume RUN_DIR")
    if not policy:
        raise OGPOError("pass --policy BC_RUN_DIR (from `ogpo pretrain`) or --resume RUN_DIR")
    cfg = finetune_config(policy, preset, algo, overrides)
    path = _run_dir(run_dir, f"{cfg.train.task}-{cfg.train.algo}")
    # Demonstrations are read when they go into the replay buffer, or when the method pretrains its critic offline
    # on them (calql, wsrl); by default the BC run's own demonstration file.
    offline_critic = pretrains_critic_offline(cfg)
    demoset = None
    if cfg.train.demos_in_buffer or offline_critic:
        from ogpo.data import read_demos
        from ogpo.envs.registry import get_task

        task = get_task(cfg.train.task)
        demoset = read_demos(demos or Path(policy) / task.demo_file, task, demo_filter)
    return {"run_dir": str(path), **train_online(cfg, path, init_checkpoint=policy, demos=demoset, progress=progress)}


DEMO_TASK = "lift"
"""`ogpo demo`'s task: robomimic lift, where the recipe takes every seed from a clip-BC start of 0.3-0.5 to >= 0.9
by 15k env steps (docs/results/robomimic). On cube-single it moves far less in 40k (docs/results/demo)."""

DEMO_SETTINGS = {"train.precision": "fp32"}
"""What `ogpo demo` pins on top of the preset: fp32, because `train.precision auto` picks bf16 on CPUs with native
bf16 and fp32 elsewhere, and the demo's figure should not depend on which machine runs it."""

DEMO_BUDGETS = {"lift": {"train.env_steps": 15_000}}
"""The demo's fine-tuning budget per task, where it is not the preset's (cpu: 40k env steps)."""

DEMO_RULES = {"acting": "acting rule", "online": "online actor"}
"""The two ways a fine-tuned OGPO+ policy acts, which `ogpo demo` evaluates on the same fresh episodes: the acting
rule is how training rollouts act (the best of `actor.act_best_of_n` EMA-actor SDE chunks under the target critic,
`ogpo eval --mode acting`, `load_policy(how="acting")`), the online actor its ODE (`ogpo eval`, the `eval/*`
metrics). `ogpo demo` also evaluates the BC start on the same episodes: its "bc" figure."""


def demo_config(task: str = DEMO_TASK, preset: str = "cpu", overrides: dict[str, Any] | None = None) -> RunConfig:
    """The config `ogpo demo` runs: the preset's OGPO+ for `task`, its demo budget (`DEMO_BUDGETS`), fp32
    (`DEMO_SETTINGS`), then `overrides`."""
    pins = {**DEMO_SETTINGS, **DEMO_BUDGETS.get(task, {})}
    return build_config(preset, task=task, algo="ogpo+", overrides={**pins, **(overrides or {})})


def demo(task: str = DEMO_TASK, run_dir: str | Path | None = None, *, preset: str = "cpu",
         overrides: dict[str, Any] | None = None, final_episodes: int = 50, final_rule: str = "acting",
         log=print) -> dict:
    """The whole pipeline (`ogpo demo`): scripted demonstrations -> clip-BC -> OGPO+ fine-tuning -> a slim export
    (`policy/`) -> a final evaluation on the same fresh episodes of the BC start and of both rules (`DEMO_RULES`),
    `final_rule` last. The config is `demo_config`'s.

    Arguments: `task` a task with a scripted expert; `run_dir` the folder for its `bc`, `ogpo+` and `policy`
    (default `runs/demo-<time>`); `preset` "cpu" or "paper"; `overrides` {"section.field": value};
    `final_episodes` episodes of each final evaluation; `final_rule` "acting" or "online", the rule the headline
    `final_success` is; `log` receives one line per stage and the closing summary line (default print).

    Returns the summary `ogpo demo` prints, a dict with keys `task`, `bc_success` (clip-BC's figure: its
    confirmation where it runs one, else its check),
    `finetune_start_success`, `final_rule`, `final_success` (that rule's), `final_success_bc` (the BC start on the
    final episodes), `final_success_online`, `final_success_acting`,
    `final_episodes`, `env_steps`, `wall_time_s`, `run_dir`, `policy` (the export) and `plot` (the PNG of both
    rules' success against env steps).

    Example:

        summary = ogpo.demo("toy-pointmaze", run_dir="runs/demo", log=lambda line: None)
        print(summary["bc_success"], "->", summary["final_success"], summary["final_rule"])
    """
    from ogpo.deploy import export_policy
    from ogpo.envs.registry import get_task, task_from_metadata
    from ogpo.train.evaluate import evaluate, evaluate_acting_rule, load_acting_policy
    from ogpo.train.online import finetune as train_online
    from ogpo.train.pretrain import pretrain as train_bc

    if final_rule not in DEMO_RULES:
        raise OGPOError(f"final_rule {final_rule!r}: choose one of {', '.join(DEMO_RULES)}")
    start = time.time()
    root = _run_dir(run_dir, "demo")
    cfg = demo_config(task, preset, overrides)
    log(f"[1/4] {cfg.pretrain.num_demos} demonstrations of {cfg.train.task} from {get_task(cfg.train.task).demo_source}")
    (root / "bc").mkdir(parents=True, exist_ok=True)
    demos = generate_demos(cfg.train.task, cfg.pretrain.num_demos, cfg.train.seed + DEMO_SEED_OFFSET, root / "bc")
    log(f"      expert success {demos.success.mean():.2f}, {len(demos.observations)} steps")
    log(f"[2/4] clip-BC until success >= {cfg.pretrain.clip_threshold}")
    bc = train_bc(cfg, root / "bc", demos)
    fallback = " (the check before an overshoot past the ceiling)" if bc["bc_overshoot"] else ""
    if "bc_confirmed" in bc:
        verdict = "confirmed" if bc["bc_confirmed"] else f"above the ceiling {cfg.pretrain.clip_ceiling} on every try"
        log(f"      BC start: {bc['bc_steps']} steps, success {bc['bc_check_success']:.2f} on its "
            f"{cfg.pretrain.eval_episodes}-episode check{fallback}, {bc['bc_success']:.2f} on "
            f"{cfg.pretrain.confirm_episodes} fresh episodes ({verdict})")
    else:
        log(f"      BC stopped after {bc['bc_steps']} steps at success {bc['bc_success']:.2f} on "
            f"{cfg.pretrain.eval_episodes} episodes{fallback}")
    log(f"[3/4] OGPO+ fine-tuning for {cfg.train.env_steps} env steps")
    ft = train_online(cfg, root / "ogpo+", init_checkpoint=root / "bc")
    policy_dir = export_policy(root / "ogpo+", root / "policy")
    log(f"[4/4] exported {policy_dir}; final evaluation of the BC start and of the exported networks "
        f"({final_episodes} fresh episodes, the same for each)")
    seed = cfg.train.seed + FINAL_EVAL_SEED_OFFSET
    finals = {}
    for rule in ["bc", *sorted(DEMO_RULES, key=lambda r: r == final_rule)]:  # the headline rule last
        actor, normalizer, meta = load_acting_policy(root / ("bc" if rule == "bc" else "ogpo+"), cfg.train.device,
                                                     rule=rule == "acting")
        env_task = task_from_metadata(meta["task"])
        result = (evaluate_acting_rule(env_task, actor, normalizer, final_episodes, cfg.train.eval_envs, seed,
                                       cfg.train.device) if rule == "acting" else
                  evaluate(env_task, actor, normalizer, final_episodes, cfg.train.eval_envs, seed,
                           cfg.train.eval_mode, cfg.train.device))
        finals[rule] = result["eval/success_rate"]
    wall = time.time() - start
    other = next(rule for rule in DEMO_RULES if rule != final_rule)
    log(f"{env_task.name}: BC start {finals['bc']:.2f} -> {finals[final_rule]:.2f} success of the "
        f"{DEMO_RULES[final_rule]} on the same {final_episodes} fresh episodes (the {DEMO_RULES[other]}: "
        f"{finals[other]:.2f}), {ft['env_steps']} env steps, {int(wall // 60)} min {int(wall % 60)} s")
    return {"task": env_task.name, "bc_success": bc["bc_success"], "finetune_start_success": ft["start_success"],
            "final_rule": final_rule, "final_success": finals[final_rule], "final_success_bc": finals["bc"],
            "final_success_online": finals["online"],
            "final_success_acting": finals["acting"], "final_episodes": final_episodes,
            "env_steps": ft["env_steps"], "wall_time_s": round(wall, 1), "run_dir": str(root),
            "policy": str(policy_dir), "plot": str(root / "ogpo+" / "success_vs_env_steps.png")}


__all__ = ["DEMO_BUDGETS", "DEMO_RULES", "DEMO_SEED_OFFSET", "DEMO_SETTINGS", "DEMO_TASK", "FINAL_EVAL_SEED_OFFSET",
           "demo", "demo_config", "finetune", "finetune_config", "generate_demos", "load_or_generate_demos", "pretrain"]
