"""`ogpo` command line: tasks, algos, demos, pretrain, finetune, eval, config, export, demo, report, analyze, sweep."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ogpo import Interrupted, OGPOError


def positive_int(text: str) -> int:
    """argparse type: an integer of at least 1, or a one-line error naming the allowed range."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _named_in_argv(argv: list[str], *flags: str) -> str | None:
    """The value given to any of `flags` in `argv` (`--flag V` or `--flag=V`)."""
    for i, arg in enumerate(argv):
        name, _, value = arg.partition("=")
        if name in flags:
            return value or (argv[i + 1] if i + 1 < len(argv) else None)
    return None


def _algo_argument(parser: argparse.ArgumentParser) -> None:
    from ogpo.config import choices

    parser.add_argument("--algo", help=f"fine-tuning method (= --train.algo; default ogpo+; `ogpo algos` describes "
                                       f"them): {', '.join(choices('train.algo'))}")


def _config_parser(parser: argparse.ArgumentParser, sections=("train", "policy", "critic", "actor", "pretrain"),
                   argv: list[str] = (), notes: dict[str, str] | None = None) -> None:
    from ogpo.config import PRESETS, add_config_arguments

    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS),
                        help="cpu: sized for a 2-core machine (default); paper: the reference defaults (needs a GPU)")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML of [section] tables (as `ogpo config` prints); flags given on the command line win")
    add_config_arguments(parser, sections, _named_in_argv(argv, "--task", "--train.task"),
                         _named_in_argv(argv, "--algo", "--train.algo"), notes)


def _overrides(args: argparse.Namespace) -> dict:
    """Config overrides: a `--config FILE`'s, then the `--section.field` flags and shorthands on top."""
    from ogpo.config import overrides_from_args, overrides_from_toml

    out = overrides_from_toml(args.config) if getattr(args, "config", None) else {}
    preset = out.pop("preset", None)
    if preset is not None and _named_in_argv(args.argv, "--preset") is None:  # the file's preset unless one is given
        args.preset = preset
    out.update(overrides_from_args(args))
    for flag in ("task", "algo", "seed", "device"):
        if getattr(args, flag, None) is not None:
            out[f"train.{flag}"] = getattr(args, flag)
    return out


def cmd_tasks(args) -> None:
    from ogpo.envs.registry import all_tasks

    print(f"{'task':<18}{'suite':<11}{'obs':>5}{'act':>5}{'limit':>7}  reward / demonstrations / public data sets")
    for task in all_tasks():
        print(f"{task.name:<18}{task.suite:<11}{task.obs_dim:>5}{task.act_dim:>5}{task.max_episode_steps:>7}  "
              f"{task.reward}")
        print(f"{'':<46}demos: {task.demo_source}")
        if task.datasets:
            print(f"{'':<46}data sets (under a root passed to --demos): {', '.join(task.datasets)}")
        if task.frames is not None:
            f = task.frames
            seen = "all" if task.actor_state is None else f"{len(task.actor_state)} of the {task.obs_dim}"
            print(f"{'':<46}frames: {' + '.join(f.cameras)} {f.size}x{f.size}" + (f", {f.stack} stacked" if f.stack > 1
                  else "") + f"; the actor sees them and {seen} state entries (critic.obs full_state: all)")
        if args.show_defaults:
            for preset, values in task.defaults.items():
                print(f"{'':<46}defaults ({preset}): {_settings(values)}")
            for algo, by_preset in task.algo_defaults.items():
                for preset, values in by_preset.items():
                    print(f"{'':<46}--algo {algo} ({preset}): {_settings(values)}")


def _settings(values: dict) -> str:
    return ", ".join(f"{key}={value}" for key, value in values.items()) or "none"


def add_tasks(sub, argv: list[str]) -> None:
    p = sub.add_parser("tasks", help="list registered tasks")
    p.add_argument("--show-defaults", action="store_true",
                   help="also print each task's config defaults per preset, and per method where its launch script differs")
    p.set_defaults(func=cmd_tasks)


def cmd_algos(args) -> None:
    from ogpo.algos import ALGORITHMS

    for name, spec in ALGORITHMS.items():
        print(f"{name:<10} [{'|'.join(spec.policies)}] [{'|'.join(spec.observations)}] {spec.description}")


def add_algos(sub, argv: list[str]) -> None:
    sub.add_parser("algos", help="list fine-tuning methods (the registry, ogpo/algos/registry.py)").set_defaults(
        func=cmd_algos)


def cmd_demos(args) -> None:
    start = time.time()
    from ogpo.envs.registry import get_task

    from ogpo.pipeline import generate_demos

    out = Path(args.out or get_task(args.task).demo_file)
    demos = generate_demos(args.task, args.episodes, args.seed, out)
    print(json.dumps({"out": str(out), "episodes": demos.num_episodes, "steps": len(demos.observations),
                      "expert_success_rate": float(demos.success.mean()), "seconds": round(time.time() - start, 1)}))


def add_demos(sub, argv: list[str]) -> None:
    p = sub.add_parser("demos", help="generate scripted-expert demonstrations, written in the suite's own format")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=positive_int, default=100, help="demonstration episodes to record (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the expert's resets and action noise (default 0)")
    p.add_argument("--out", help="output file (.npz OGBench, .hdf5 robomimic, .zarr diffusion_policy); default: "
                   "the task's demo_file in the current directory")
    p.set_defaults(func=cmd_demos)


def cmd_pretrain(args) -> dict:
    from ogpo.pipeline import pretrain

    overrides = _overrides(args)  # first: a --config file may set the preset
    summary = pretrain(run_dir=args.run_dir, demos=args.demos, demo_filter=args.filter, preset=args.preset,
                       overrides=overrides, resume=args.resume)
    print(json.dumps(summary))
    return summary


def add_pretrain(sub, argv: list[str]) -> None:
    p = sub.add_parser("pretrain", help="clip-BC pretraining of a flow or diffusion policy (--policy.kind)")
    p.add_argument("--task")
    p.add_argument("--demos", help="demonstration file, data-set dir or data-set root (see `ogpo tasks`); default: "
                   "generate with the task's scripted expert")
    p.add_argument("--filter", help="robomimic mask/<filter> split to train on, e.g. train")
    p.add_argument("--run-dir")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue a BC run that SIGTERM / SIGINT stopped (its own config and demonstrations)")
    p.add_argument("--seed", type=int)
    p.add_argument("--device")
    _config_parser(p, ("policy", "pretrain", "train"), argv)
    p.set_defaults(func=cmd_pretrain)


def cmd_finetune(args) -> dict:
    from ogpo.pipeline import finetune

    overrides = _overrides(args)
    summary = finetune(args.policy, args.run_dir, preset=args.preset, overrides=overrides, demos=args.demos,
                       demo_filter=args.filter, resume=args.resume, checkpoint=args.checkpoint)
    print(json.dumps(summary))
    return summary


def add_finetune(sub, argv: list[str]) -> None:
    from ogpo.config import METHOD_SECTIONS

    p = sub.add_parser("finetune", help="online fine-tuning from a BC checkpoint (or --resume a run)")
    _algo_argument(p)
    p.add_argument("--policy", help="BC run directory or checkpoint")
    p.add_argument("--resume", help="run directory to continue from its newest intact checkpoint")
    p.add_argument("--checkpoint", help="with --resume: continue from this checkpoint (a name under RUN/checkpoints, "
                                        "e.g. 40000) instead of the newest intact one")
    p.add_argument("--demos", help="demonstrations for train.demos_in_buffer and for the offline critic pretraining "
                   "of calql, wsrl and qc; default: the BC run's demonstration file (<policy>/<task demo_file>)")
    p.add_argument("--filter", help="robomimic mask/<filter> split of --demos")
    p.add_argument("--run-dir", help="the run directory to create (default runs/<task>-<algo>-<time>)")
    p.add_argument("--task", help="the task (default: the BC checkpoint's; `ogpo tasks` lists them)")
    p.add_argument("--seed", type=int, help="seed of networks, sampling and env resets (= --train.seed; default 0)")
    p.add_argument("--device", help="torch device, cpu or cuda (= --train.device; default cpu)")
    _config_parser(p, ("train", "policy", "critic", "actor", *METHOD_SECTIONS), argv, notes={
        "policy": "Fine-tuning takes these from the BC checkpoint (the defaults below are the preset's, not the "
                  "checkpoint's); a flag changes how the network samples (sigma, clipping), a different network "
                  "shape is refused."})
    p.set_defaults(func=cmd_finetune)


def cmd_eval(args) -> dict:
    import torch

    from ogpo.envs.registry import task_from_metadata
    from ogpo.sweep import parse_assignments
    from ogpo.train.evaluate import evaluate, evaluate_acting_rule, load_acting_policy
    from ogpo.train.rundir import write_q_vs_mc
    from ogpo.video import VideoRequest, prepare_rendering

    rule = args.mode == "acting"
    overrides = parse_assignments(args.set or [], "--set")
    policy, normalizer, meta = load_acting_policy(args.checkpoint, args.device, rule=rule or bool(args.q_vs_mc),
                                                  overrides=overrides)
    probe = None
    if args.q_vs_mc:  # the whole method was loaded: its critic scores what the chosen policy executes
        probe = policy.value_probe()
        if probe is None:
            raise OGPOError(f"{meta['config']['train']['algo']} has no Q critic of what it executes (DPPO learns a "
                            "V(s)): there is no Q-vs-Monte-Carlo diagnostic; drop --q-vs-mc")
        policy = policy if rule else policy.evaluation_policy()
        existing = Path(args.q_vs_mc) / "q_vs_mc" / f"{meta['loop']['env_steps']}.json"
        if existing.exists():  # a run's own evaluation, or an earlier --q-vs-mc: never overwritten
            raise OGPOError(f"{existing} already holds Q-vs-Monte-Carlo pairs of this checkpoint's env step; pass "
                            "--q-vs-mc another directory (or delete that file to replace it)")
    task = task_from_metadata(meta["task"])
    video = None
    if args.video:
        prepare_rendering(task)  # before the simulator is imported
        video = VideoRequest(Path(args.video), min(args.video_episodes, args.episodes))
    if args.threads:
        torch.set_num_threads(args.threads)
    if rule:
        result = evaluate_acting_rule(task, policy, normalizer, args.episodes, args.envs, args.seed, args.device,
                                      probe=probe, video=video)
    else:
        result = evaluate(task, policy, normalizer, args.episodes, args.envs, args.seed, args.mode, args.device,
                          probe=probe, video=video)
    out = {"task": task.name, "checkpoint": meta["checkpoint_path"], "mode": args.mode,
           "success_rate": result["eval/success_rate"], "episodes": result["eval/episodes"],
           "return": result["eval/return"], "length": result["eval/length"],
           **({"overrides": overrides} if overrides else {}),
           **({"q_vs_mc": {k.split("/", 1)[1]: v for k, v in result.items() if k.startswith("q_vs_mc/")},
               "q_vs_mc_file": str(write_q_vs_mc(Path(args.q_vs_mc), meta["loop"]["env_steps"], probe.pairs))}
              if probe is not None else {}),
           **({"videos": [str(path) for path in video.written]} if video else {})}
    print(json.dumps(out))
    return out


def add_eval(sub, argv: list[str]) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint; prints JSON with success_rate and episodes",
                       description="Evaluate a run's newest intact checkpoint (or a checkpoint directory) on fresh "
                                   "episodes; prints JSON with the task, the checkpoint used, the mode, success_rate, "
                                   "episodes, return and length.")
    p.add_argument("--checkpoint", required=True, help="run directory (its newest intact checkpoint) or checkpoint directory")
    p.add_argument("--episodes", type=positive_int, default=50, help="evaluation episodes (default 50)")
    p.add_argument("--envs", type=positive_int, default=10,
                   help="environments stepped in parallel; the episodes are spread over them (default 10)")
    p.add_argument("--mode", default="ode", choices=("ode", "sde", "acting"),
                   help="what acts: ode, the evaluated policy by deterministic ODE sampling, as the run's eval/* "
                        "metrics (OGPO: the online actor; default); sde, the same policy by SDE sampling; acting, "
                        "the rollout acting rule, as the run's eval_acting/* metrics (OGPO: the best of "
                        "actor.act_best_of_n EMA-actor SDE chunks under the target critic; fine-tuning runs only)")
    p.add_argument("--seed", type=int, default=12345,
                   help="seed of the episodes' initial states and of the policy's noise; a run's own evaluations "
                        "use its train.seed + 1 (default 12345)")
    p.add_argument("--device", default="cpu", help="torch device, cpu or cuda (default cpu)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's own choice)")
    p.add_argument("--video", metavar="DIR", help="write MP4s of the first episodes here (offscreen rendering)")
    p.add_argument("--video-episodes", type=int, default=4, help="episodes to film with --video")
    p.add_argument("--q-vs-mc", metavar="DIR",
                   help="also score every executed decision with the run's target critic and pair it with its "
                        "Monte-Carlo return, as a run's own evaluations do (q_vs_mc/*); writes the pairs to "
                        "DIR/q_vs_mc/<env steps>.json (a run directory: where `ogpo report` reads them; an existing file is "
                        "never overwritten) and prints "
                        "their bias and correlation (fine-tuning checkpoints of methods with a Q critic)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="change how the checkpoint acts, not its networks (repeatable), e.g. qc.best_of_n=1 for QC's "
                        "acting rule with one candidate")
    p.set_defaults(func=cmd_eval)


def cmd_config(args) -> str:
    from ogpo.config import build_config, to_toml

    overrides = _overrides(args)  # first: a --config file may set the preset
    text = to_toml(build_config(args.preset, overrides=overrides))
    print(text, end="")
    return text


def add_config(sub, argv: list[str]) -> None:
    from ogpo.config import METHOD_SECTIONS

    p = sub.add_parser("config", help="print the fully resolved config (preset, task, algo, flags) as TOML")
    p.add_argument("--task", help="the task (= --train.task; `ogpo tasks` lists them, or gym:ID, MODULE:FACTORY)")
    _algo_argument(p)
    _config_parser(p, ("train", "policy", "critic", "actor", "pretrain", *METHOD_SECTIONS), argv)
    p.set_defaults(func=cmd_config)


def cmd_export(args) -> dict:
    from ogpo.deploy import export_policy

    out = export_policy(args.checkpoint, args.out)
    summary = {"export": str(out), "files": sorted(p.name for p in out.iterdir())}
    print(json.dumps(summary))
    return summary


def add_export(sub, argv: list[str]) -> None:
    p = sub.add_parser("export", help="a slim policy folder (model.safetensors + config.json) for ogpo.load_policy")
    p.add_argument("--checkpoint", required=True, help="run directory or checkpoint directory")
    p.add_argument("--out", required=True, help="folder to write")
    p.set_defaults(func=cmd_export)


def cmd_demo(args) -> dict:
    """demos -> clip-BC -> OGPO+ fine-tuning -> export -> 50-episode evaluation of BC and both rules -> summary."""
    from ogpo.pipeline import demo

    overrides = _overrides(args)
    summary = demo(overrides.pop("train.task", args.task), args.run_dir, preset=args.preset, overrides=overrides,
                   final_episodes=args.final_episodes, final_rule=args.final_rule)
    print(json.dumps(summary, indent=2))
    return summary


def add_demo(sub, argv: list[str]) -> None:
    from ogpo.pipeline import DEMO_BUDGETS, DEMO_RULES, DEMO_TASK

    p = sub.add_parser("demo", help=f"the whole pipeline on {DEMO_TASK}: demos, clip-BC, OGPO+, evaluation, plot")
    p.add_argument("--task", default=DEMO_TASK,
                   help=f"a task with a scripted expert (default {DEMO_TASK}; its fine-tuning budget: "
                        f"{DEMO_BUDGETS[DEMO_TASK]['train.env_steps']} env steps, other tasks the preset's)")
    p.add_argument("--run-dir")
    p.add_argument("--seed", type=int)
    p.add_argument("--device")
    p.add_argument("--final-episodes", type=positive_int, default=50,
                   help="fresh episodes of the final evaluation of each rule (default 50)")
    p.add_argument("--final-rule", choices=tuple(DEMO_RULES), default="acting",
                   help="the rule the headline final_success is (default acting: how training rollouts act, best-of-N "
                        "under the critic; online: the online actor's ODE); both are evaluated and printed")
    _config_parser(p, argv=argv)
    p.set_defaults(func=cmd_demo)


def cmd_report(args) -> dict:
    from ogpo.report import build_report

    report, text = build_report(args.runs, args.out, args.title, tuple(args.label_by), args.max_env_steps, args.metric,
                                args.keep_records, tuple(args.versus))
    print(text, end="")
    return report


def add_report(sub, argv: list[str]) -> None:
    p = sub.add_parser("report", help="success curves, 95%% bands and steps-to-threshold over seeds of finished runs")
    p.add_argument("runs", nargs="+", help="run directories or folders holding them")
    p.add_argument("--out", default="report", help="output directory (default ./report)")
    p.add_argument("--title")
    p.add_argument("--label-by", nargs="+", default=[], metavar="KEY",
                   help="dotted config keys appended to the label, e.g. actor.extraction")
    p.add_argument("--max-env-steps", type=int, help="only evaluations up to this env step (runs of different lengths)")
    p.add_argument("--metric", default="eval", choices=("eval", "eval_acting"),
                   help="evaluation to report: eval (train.eval_policy's ODE) or eval_acting (the rollout acting rule)")
    p.add_argument("--keep-records", action="store_true",
                   help="also copy what the report reads of each run (configs, metrics, no checkpoints) into OUT/runs, "
                        "so `ogpo report OUT/runs` rebuilds it once the run directories are gone")
    p.add_argument("--versus", nargs="+", default=[], metavar="LABEL",
                   help="compare each LABEL with each other label of its task: final success and area under the "
                        "curve, differences with Welch 95%% intervals and a verdict (holds / does not hold / not shown)")
    p.set_defaults(func=cmd_report)


def cmd_analyze(args) -> dict:
    from ogpo.analysis import analyze

    runs = [*args.runs, *(args.runs_flag or [])]
    if not runs:
        raise OGPOError("ogpo analyze needs the fine-tuning runs to compare: `ogpo analyze RUN [RUN ...] --out DIR`")
    result = analyze(runs, Path(args.out), Path(args.bc) if args.bc else None,
                     Path(args.states) if args.states else None, args.num_states, args.samples, args.embedding, args.seed)
    print(json.dumps({"out": args.out, "stages": [(s["run"], s["stage"]) for s in result["stages"]]}))
    return result


def add_analyze(sub, argv: list[str]) -> None:
    p = sub.add_parser("analyze", help="how fine-tuning moved the action distribution against the critic (paper section 6)")
    p.add_argument("runs", nargs="*", help="fine-tuning run directories of one task, as `ogpo report` takes them "
                                           "(the first run's critic is the reference)")
    p.add_argument("--runs", nargs="+", dest="runs_flag", metavar="RUN", help="the same, as a flag")
    p.add_argument("--out", required=True, help="folder for the figures, report.md and analysis.json")
    p.add_argument("--bc", help="the BC run they started from (default: recorded in the runs, or a sweep's <task>/bc)")
    p.add_argument("--states", help=".npy of raw observations [K, O] to analyse (default: the most disputed demo states)")
    p.add_argument("--num-states", type=int, default=4, help="critical states picked when --states is not given")
    p.add_argument("--samples", type=int, default=256, help="action chunks drawn per state and stage")
    p.add_argument("--embedding", default="pca", choices=("pca", "umap"), help="pca (default; the gradient arrow) or umap")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_analyze)


def cmd_sweep(args) -> list:
    from ogpo.sweep import sweep_from_args

    return sweep_from_args(args)


def add_sweep(sub, argv: list[str]) -> None:
    p = sub.add_parser("sweep", help="a grid of tasks x methods x seeds from one shared BC start per task (Ray)")
    p.add_argument("--out", required=True, help="sweep directory")
    p.add_argument("--grid", help="TOML file: tasks, algos, seeds, preset, [set], [bc], [variants.NAME]")
    p.add_argument("--tasks", nargs="+")
    p.add_argument("--algos", nargs="+")
    p.add_argument("--seeds", nargs="+", type=int, help="default 0")
    p.add_argument("--variants", nargs="+", metavar="NAME",
                   help="run only these of the grid's [variants] (`base`: the runs without one); default all")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override for every run (repeatable)")
    p.add_argument("--preset", choices=("cpu", "paper"), help="default cpu")
    p.add_argument("--bc", action="append", metavar="TASK=RUN_DIR", help="start TASK from this BC run (repeatable)")
    p.add_argument("--local", action="store_true", help="run one after another in this process, without Ray")
    p.add_argument("--address", help="Ray cluster address (default: $RAY_ADDRESS, else a new local Ray)")
    p.add_argument("--cpus-per-run", type=positive_int, default=1, help="Ray CPUs, torch threads and env workers per run")
    p.add_argument("--gpus-per-run", type=float,
                   help="Ray GPUs per run with train.device cuda (default 0.25: four runs share a GPU; CPU runs ask none)")
    p.add_argument("--dry-run", action="store_true", help="print the grid and what each run would do")
    p.add_argument("--retry-failed", action="store_true",
                   help="also rerun the runs whose last try failed (as SWEEP_DIR/sweep_state.json records); the "
                        "others are skipped or resumed as by a plain rerun")
    p.set_defaults(func=cmd_sweep)


COMMANDS = (add_tasks, add_algos, add_demos, add_pretrain, add_finetune, add_eval, add_config, add_export, add_demo,
            add_report, add_analyze, add_sweep)
"""Each adds its subcommand's parser (`argv` tailors the help's defaults to a given --task / --algo), in help order."""


def build_parser(argv: list[str] = ()) -> argparse.ArgumentParser:
    """The parser; `argv` only tailors the help's defaults to a given --task / --algo."""
    from ogpo import __version__

    parser = argparse.ArgumentParser(prog="ogpo", description=__doc__)
    parser.add_argument("--version", action="version", version=f"ogpo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub, argv)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    args.argv = argv
    from ogpo.utils import interrupt_on_sigterm

    interrupt_on_sigterm()
    try:
        args.func(args)
    except Interrupted as err:
        print(f"ogpo: {err}", file=sys.stderr)
        return Interrupted.EXIT_CODE
    except KeyboardInterrupt as err:  # a second SIGINT / SIGTERM: no checkpoint was written for this stop
        print(f"ogpo: interrupted ({err or 'KeyboardInterrupt'}) before this stop could write a checkpoint; a resume "
              f"continues from the run's last checkpoint, if it has one", file=sys.stderr)
        return 130
    except OGPOError as err:
        print(f"ogpo: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
