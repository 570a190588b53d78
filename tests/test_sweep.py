"""`ogpo sweep`: grid layout from one shared BC start, skip / resume / restart on a rerun, validation, the Ray path."""

import json
import os
import re
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from ogpo.cli import main
from ogpo.config import RunConfig
from ogpo.sweep import bc_finished
from ogpo.train.checkpoint import load_checkpoint
from ogpo.train.online import finetune

# toy-bimodal in seconds: 100 BC steps, 192 env steps (checkpoint and evaluation every 96), tiny networks.
SMALL = {
    "pretrain.max_steps": 100, "pretrain.eval_every": 100, "pretrain.eval_episodes": 16, "pretrain.num_demos": 200,
    "train.env_steps": 192, "train.num_envs": 8, "train.warmup_env_steps": 32, "train.checkpoint_every": 96,
    "train.eval_every": 96, "train.eval_episodes": 16, "train.eval_envs": 8, "train.log_every": 48,
    "policy.hidden_dim": 32, "policy.num_layers": 2, "critic.hidden_dim": 32, "critic.num_layers": 2,
    "critic.num_critics": 2, "actor.num_states": 8, "actor.group_size": 4, "critic.batch_size": 32,
    "actor.bc_batch_size": 16,
}
GRID = "\n".join([
    'tasks = ["toy-bimodal"]', 'algos = ["ogpo+", "calql"]', "seeds = [0, 1]", "", "[set]",
    *(f'"{key}" = {value}' for key, value in SMALL.items()), "",
    "[variants.bon]", 'algos = ["ogpo+"]', 'actor.extraction = "best_of_n"', "",
])
RUNS = {f"{label}/seed{seed}" for label in ("ogpo+", "ogpo+/bon", "calql") for seed in (0, 1)}


def sweep_args(grid: Path, out: Path, *extra: str) -> list[str]:
    # calql's offline critic pretraining, shortened by a flag on top of the grid file's [set] table
    return ["sweep", "--grid", str(grid), "--out", str(out), "--set", "calql.critic_pretrain_steps=20", *extra]


def rows(run: Path) -> list[dict]:
    """metrics.jsonl without wall-clock values."""
    with (run / "metrics.jsonl").open() as f:
        return [{k: v for k, v in json.loads(line).items() if k != "time_s" and not k.startswith("time/")}
                for line in f]


def run_lines(text: str) -> dict[str, list[str]]:
    """`<task> <label> seed<k>: <word> ...` output lines as {"<label>/seed<k>": [word, ...]}."""
    out = {}
    for line in text.splitlines():
        head, sep, rest = line.partition(": ")
        if sep and head.startswith("toy-bimodal ") and " seed" in head:
            _, label, seed = head.split(" ")
            out.setdefault(f"{label}/{seed}", []).append(rest.split(" ")[0])
    return out


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The grid run once with --local: (grid file, sweep dir, stdout)."""
    root = tmp_path_factory.mktemp("sweep")
    (root / "grid.toml").write_text(GRID)
    capture = root / "stdout.txt"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as conftest's function-scoped fixture does, which a module fixture precedes
    try:
        with capture.open("w") as f, pytest.MonkeyPatch.context() as mp:
            mp.setattr(sys, "stdout", f)
            assert main(sweep_args(root / "grid.toml", root / "out", "--local")) == 0
    finally:
        torch.set_num_threads(threads)
    return root / "grid.toml", root / "out", capture.read_text()


def test_local_grid_writes_one_run_dir_per_cell_from_one_shared_bc(local_sweep):
    _, out, text = local_sweep
    task = out / "toy-bimodal"
    assert {str(p.parent.relative_to(task)) for p in task.rglob("sweep.json")} == RUNS
    assert sorted(p.name for p in out.iterdir()) == [".sweep.lock", "sweep_state.json", "toy-bimodal"]
    assert text.count("bc: building") == 1
    assert bc_finished(task / "bc") and (task / "bc" / "demos.npz").exists()
    record = json.loads((task / "ogpo+" / "bon" / "seed1" / "sweep.json").read_text())
    assert {k: record[k] for k in ("task", "method", "variant", "seed", "label")} == {
        "task": "toy-bimodal", "method": "ogpo+", "variant": "bon", "seed": 1, "label": "ogpo+/bon"}
    assert record["overrides"] == {**SMALL, "calql.critic_pretrain_steps": 20, "actor.extraction": "best_of_n"}
    bc_policy = json.loads((task / "bc" / "config.json").read_text())["policy"]
    for run in RUNS:
        cfg = json.loads((task / run / "config.json").read_text())
        assert cfg["train"]["seed"] == int(run[-1]) and cfg["policy"] == bc_policy
        assert load_checkpoint(task / run, groups=())[0]["loop"]["complete"]
    assert json.loads((task / "ogpo+/bon/seed0/config.json").read_text())["actor"]["extraction"] == "best_of_n"
    assert any(r["phase"] == "critic_pretrain" for r in rows(task / "calql/seed0"))  # on the BC run's demos
    for seed in (0, 1):  # one BC start: both OGPO+ labels evaluate the same policy at env step 0
        assert rows(task / f"ogpo+/seed{seed}")[0] == rows(task / f"ogpo+/bon/seed{seed}")[0]
    assert run_lines(text) == {run: ["started", "finished"] for run in RUNS}
    assert "6 finished, 0 skipped, 0 failed, 0 interrupted" in text


def test_rerun_skips_every_finished_run(local_sweep, capsys):
    grid, out, _ = local_sweep
    assert main(sweep_args(grid, out, "--local")) == 0
    text = capsys.readouterr().out
    assert run_lines(text) == {run: ["skipped"] for run in RUNS}
    assert "building" not in text and "0 finished, 6 skipped, 0 failed" in text
    # a changed override would silently mix two configurations under one label
    assert main(sweep_args(grid, out, "--local", "--set", "train.env_steps=400")) == 2
    assert "was started with overrides" in capsys.readouterr().err


@pytest.mark.parametrize("variants, runs", [
    (["base"], {"ogpo+/seed0", "ogpo+/seed1", "calql/seed0", "calql/seed1"}),
    (["bon"], {"ogpo+/bon/seed0", "ogpo+/bon/seed1"}),
])
def test_variants_picks_which_of_the_grid_runs(local_sweep, capsys, variants, runs):
    grid, out, _ = local_sweep
    assert main(sweep_args(grid, out, "--local", "--variants", *variants)) == 0
    assert run_lines(capsys.readouterr().out) == {run: ["skipped"] for run in runs}


def test_interrupted_run_resumes_and_dead_run_restarts(local_sweep, tmp_path, capsys):
    grid, finished, _ = local_sweep
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    task = out / "toy-bimodal"
    cut, dead = task / "ogpo+/seed1", task / "calql/seed0"
    full_rows, full_steps = rows(cut), load_checkpoint(cut, groups=())[0]["loop"]["env_steps"]
    cfg, record = RunConfig.from_dict(json.loads((cut / "config.json").read_text())), (cut / "sweep.json").read_text()
    shutil.rmtree(cut)
    cut.mkdir()
    (cut / "sweep.json").write_text(record)
    stop = finetune(cfg, cut, init_checkpoint=task / "bc", progress=False, stop_after_env_steps=96)["interrupted_at"]
    assert 96 <= stop < full_steps
    shutil.rmtree(dead / "checkpoints")  # died before its first checkpoint

    assert main(sweep_args(grid, out, "--local", "--dry-run")) == 0
    text = capsys.readouterr().out
    assert f"ogpo+ seed1: resume from env step {stop}" in text and "calql seed0: start again" in text
    assert load_checkpoint(cut, groups=())[0]["loop"]["env_steps"] == stop  # the dry run changed nothing

    assert main(sweep_args(grid, out, "--local")) == 0
    lines = run_lines(capsys.readouterr().out)
    assert lines.pop("ogpo+/seed1") == ["resumed", "finished"] and lines.pop("calql/seed0") == ["started", "finished"]
    assert lines == {run: ["skipped"] for run in RUNS - {"ogpo+/seed1", "calql/seed0"}}
    meta, _ = load_checkpoint(cut, groups=())
    assert meta["loop"]["complete"] and meta["loop"]["env_steps"] == full_steps
    kept = [r for r in full_rows if r["env_steps"] <= stop]
    assert rows(cut)[: len(kept)] == kept  # the rows before the interruption, neither lost nor repeated
    assert [r["env_steps"] for r in rows(cut) if "eval/success_rate" in r] == [
        r["env_steps"] for r in full_rows if "eval/success_rate" in r]
    assert rows(dead) == rows(finished / "toy-bimodal/calql/seed0")


def test_a_retried_task_continues_from_what_its_first_try_left(local_sweep, tmp_path):
    """Ray retries the task of a worker that died (a killed or stopped process): the retry must resume from the
    checkpoint its first try wrote, or restart a run that died before one, not fail on the run directory."""
    from ogpo.cli import build_parser
    from ogpo.sweep import BCResult, as_on_disk, execute, execution_overrides, grid_from_args, make_plan

    grid_file, finished, _ = local_sweep
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    argv = sweep_args(grid_file, out)
    grid = grid_from_args(build_parser(argv).parse_args(argv))
    jobs = {str(job.path.relative_to(out / "toy-bimodal")): job for job in make_plan(grid, out).jobs}
    dead, cut = jobs["calql/seed0"], jobs["ogpo+/seed1"]
    shutil.rmtree(dead.path / "checkpoints")  # the first try died before its first checkpoint
    meta, _ = load_checkpoint(cut.path, groups=())
    for job, expected in ((dead, "restart"), (cut, "skip")):
        first_try = replace(job, action="start")  # what the task was planned as before its first try
        assert as_on_disk(first_try).action == expected
        extra = execution_overrides("toy-bimodal", job.spec.overrides, 1)
        outcome = execute(first_try, BCResult("toy-bimodal", out / "toy-bimodal" / "bc"), grid.preset, extra)
        assert outcome.status == ("finished" if expected == "restart" else "skipped"), outcome.message
    assert rows(dead.path) == rows(finished / "toy-bimodal/calql/seed0")
    assert load_checkpoint(cut.path, groups=())[0]["loop"] == meta["loop"]


def test_a_resumed_run_takes_new_bookkeeping_overrides_and_learns_the_same(local_sweep, tmp_path, capsys):
    grid, finished, _ = local_sweep
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    cut = out / "toy-bimodal/ogpo+/seed0"
    full_rows = rows(cut)
    cfg, record = RunConfig.from_dict(json.loads((cut / "config.json").read_text())), (cut / "sweep.json").read_text()
    shutil.rmtree(cut)
    cut.mkdir()
    (cut / "sweep.json").write_text(record)
    finetune(cfg, cut, init_checkpoint=out / "toy-bimodal/bc", progress=False, stop_after_env_steps=96)

    assert main(sweep_args(grid, out, "--local", "--set", "train.checkpoint_every=48",
                           "--set", "train.keep_checkpoints=9")) == 0
    lines = run_lines(capsys.readouterr().out)
    assert lines.pop("ogpo+/seed0") == ["resumed", "finished"] and set(map(tuple, lines.values())) == {("skipped",)}
    train = json.loads((cut / "config.json").read_text())["train"]
    assert (train["checkpoint_every"], train["keep_checkpoints"]) == (48, 9)
    overrides = json.loads((cut / "sweep.json").read_text())["overrides"]
    assert (overrides["train.checkpoint_every"], overrides["train.keep_checkpoints"]) == (48, 9)
    assert rows(cut) == full_rows  # checkpointing more often changes nothing the run learns or logs


def test_a_second_sweep_on_a_running_sweeps_directory_is_refused(local_sweep, tmp_path, capsys):
    from ogpo.sweep import LOCK_FILE, sweep_lock

    grid, _, _ = local_sweep
    with sweep_lock(tmp_path / "out"):  # as a running sweep holds it
        assert main(sweep_args(grid, tmp_path / "out", "--local")) == 2
        assert f"another `ogpo sweep` (pid {os.getpid()}) is running on" in capsys.readouterr().err
        assert main(sweep_args(grid, tmp_path / "out", "--local", "--dry-run")) == 0  # looking is allowed
    assert not (tmp_path / "out" / "toy-bimodal").exists()  # nothing was built under the running sweep
    assert (tmp_path / "out" / LOCK_FILE).exists()


def test_unfinished_bc_start_is_rebuilt(tmp_path, capsys):
    (tmp_path / "grid.toml").write_text(GRID)
    bc = tmp_path / "out" / "toy-bimodal" / "bc"
    bc.mkdir(parents=True)
    (bc / "metrics.jsonl").write_text("{}\n")  # an attempt killed before its first checkpoint
    assert main(sweep_args(tmp_path / "grid.toml", tmp_path / "out", "--local", "--dry-run")) == 0
    assert "bc: rebuild" in capsys.readouterr().out


class SignalAfter30Steps:
    """Stands in for `StopSignals`: a SIGTERM arrives before BC step 31."""

    def __init__(self):
        self.checks = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @property
    def requested(self):
        self.checks += 1
        return "SIGTERM" if self.checks > 30 else None


def test_a_bc_start_stopped_by_a_signal_is_rebuilt(tmp_path, monkeypatch, capsys):
    from ogpo import Interrupted
    from ogpo.config import build_config
    from ogpo.pipeline import generate_demos
    from ogpo.train import pretrain as bc_module

    (tmp_path / "grid.toml").write_text(GRID)
    bc = tmp_path / "out" / "toy-bimodal" / "bc"
    bc.mkdir(parents=True)
    cfg = build_config("cpu", task="toy-bimodal", overrides={k: v for k, v in SMALL.items() if k.startswith(("pretrain", "policy"))})
    demos = generate_demos("toy-bimodal", 50, 0, bc)
    monkeypatch.setattr(bc_module, "StopSignals", SignalAfter30Steps)
    with pytest.raises(Interrupted):
        bc_module.pretrain(cfg, bc, demos, progress=False)
    assert load_checkpoint(bc, groups=())[0]["kind"] == "bc-stopped"
    assert main(sweep_args(tmp_path / "grid.toml", tmp_path / "out", "--local", "--dry-run")) == 0
    assert "bc: rebuild" in capsys.readouterr().out


def test_a_signal_during_the_bc_start_leaves_its_runs_for_the_next_sweep(tmp_path, monkeypatch, capsys):
    from ogpo.train import pretrain as bc_module

    (tmp_path / "grid.toml").write_text(GRID)
    monkeypatch.setattr(bc_module, "StopSignals", SignalAfter30Steps)
    main(sweep_args(tmp_path / "grid.toml", tmp_path / "out", "--local"))
    out = capsys.readouterr().out
    assert "toy-bimodal bc: interrupted (stopped by SIGTERM at BC step 30" in out
    assert run_lines(out) == {run: ["interrupted"] for run in RUNS}  # none started, none held as failed
    assert not (tmp_path / "out" / "sweep_state.json").exists()  # no run recorded as failed (or as anything)
    bc = tmp_path / "out" / "toy-bimodal" / "bc"
    assert json.loads((bc / "config.json").read_text())["train"]["threads"] == 1  # --cpus-per-run, also --local
    monkeypatch.undo()
    assert main(sweep_args(tmp_path / "grid.toml", tmp_path / "out", "--local", "--dry-run")) == 0
    plan = capsys.readouterr().out
    assert "bc: rebuild" in plan and "held" not in plan


def test_a_failed_run_does_not_stop_the_others(local_sweep, tmp_path, monkeypatch, capsys):
    from ogpo import sweep

    _, finished, _ = local_sweep
    real = sweep.finetune

    def finetune_failing_seed0(cfg, run_path, **kwargs):
        if cfg.train.seed == 0:
            raise RuntimeError("boom")
        return real(cfg, run_path, **kwargs)

    monkeypatch.setattr(sweep, "finetune", finetune_failing_seed0)
    args = ["sweep", "--out", str(tmp_path / "out"), "--local", "--tasks", "toy-bimodal", "--algos", "ogpo+",
            "--seeds", "0", "1", "--bc", f"toy-bimodal={finished / 'toy-bimodal' / 'bc'}",
            *(f"--set={key}={value}" for key, value in SMALL.items())]
    assert main(args) == 2
    out, err = capsys.readouterr()
    assert run_lines(out) == {"ogpo+/seed0": ["started", "failed"], "ogpo+/seed1": ["started", "finished"]}
    assert "failed (RuntimeError: boom (traceback in" in out and "1 finished, 0 skipped, 1 failed" in out
    assert "1 of 2 runs failed" in err and not (tmp_path / "out" / "toy-bimodal" / "bc").exists()
    assert "raise RuntimeError" in (tmp_path / "out/toy-bimodal/ogpo+/seed0/sweep_error.txt").read_text()
    state = json.loads((tmp_path / "out" / "sweep_state.json").read_text())["runs"]
    assert state["toy-bimodal/ogpo+/seed0"]["status"] == "failed" and "boom" in state["toy-bimodal/ogpo+/seed0"]["error"]
    assert state["toy-bimodal/ogpo+/seed1"]["status"] == "finished"
    # A plain rerun leaves the failed run failed (and says how to rerun it); --retry-failed reruns it too.
    monkeypatch.setattr(sweep, "finetune", real)
    more = [*args[:args.index("--seeds") + 1], "0", "1", "2", *args[args.index("--seeds") + 3:]]
    assert main(more) == 2
    out, err = capsys.readouterr()
    assert run_lines(out) == {"ogpo+/seed0": ["failed"], "ogpo+/seed1": ["skipped"], "ogpo+/seed2": ["started", "finished"]}
    assert "rerun it with --retry-failed" in out and "with --retry-failed reruns the failed ones" in err
    assert main([*more, "--retry-failed", "--dry-run"]) == 0
    assert "seed2: skip (finished)" in capsys.readouterr().out
    assert main([*more, "--retry-failed"]) == 0
    out, _ = capsys.readouterr()
    assert run_lines(out) == {"ogpo+/seed0": ["started", "finished"], "ogpo+/seed1": ["skipped"],
                              "ogpo+/seed2": ["skipped"]}
    assert json.loads((tmp_path / "out" / "sweep_state.json").read_text())["runs"]["toy-bimodal/ogpo+/seed0"]["status"] == "finished"


@pytest.mark.parametrize("flags, grid, message", [
    (["--tasks", "nope", "--algos", "ogpo+"], "", "unknown task 'nope'"),
    (["--tasks", "toy-bimodal", "--algos", "nope"], "", "unknown algorithm 'nope'"),
    (["--tasks", "toy-bimodal"], "", "no algos"),
    (["--tasks", "toy-bimodal", "--algos", "ogpo+", "--set", "train.nope=1"], "", "unknown config key 'train.nope'"),
    (["--tasks", "toy-bimodal", "--algos", "ogpo+", "--set", "train.env_steps"], "", "KEY=VALUE"),
    (["--tasks", "toy-bimodal", "--algos", "ogpo+", "--set", "train.seed=3"], "", "sets train.seed.*seeds"),
    (["--algos", "ogpo+"], 'tasks = ["toy-bimodal"]\n[variants.x]\n"actor.extraction" = "awr"',
     "toy-bimodal ogpo\\+/x seed0: actor.extraction: unknown value 'awr'"),
    ([], 'tasks = ["toy-bimodal"]\nalgos = ["ogpo+"]\nsteps = 3', "unknown key\\(s\\) steps"),
    (["--variants", "y"], 'tasks = ["toy-bimodal"]\nalgos = ["ogpo+"]\n[variants.x]\n"actor.tau" = 0.1',
     "--variants names y, which the grid does not define; it has base, x"),
    ([], 'tasks = ["toy-bimodal"]\nalgos = ["ogpo+"]\n[variants.base]\n"actor.tau" = 0.1', "'base' is reserved"),
    ([], 'tasks = ["toy-bimodal"]\nalgos = ["ogpo+"]\n[variants.x]\nalgos = ["ogpo++"]', "unknown algorithm\\(s\\)"),
    (["--tasks", "toy-bimodal", "--algos", "ogpo+", "--bc", "toy-bimodal=missing"], "", "missing does not exist"),
    (["--tasks", "toy-bimodal", "--algos", "ogpo+", "--bc", "cube-single=x"], "", "not in the grid's tasks"),
])
def test_grid_errors_are_reported_before_anything_starts(tmp_path, capsys, flags, grid, message):
    if grid:
        (tmp_path / "grid.toml").write_text(grid)
        flags = [*flags, "--grid", str(tmp_path / "grid.toml")]
    assert main(["sweep", "--out", str(tmp_path / "out"), "--local", *flags]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_ray_runs_give_the_same_run_dirs(local_sweep, tmp_path, capsys):
    ray = pytest.importorskip("ray")
    grid, local, _ = local_sweep
    ray.init(address="local", num_cpus=2, include_dashboard=False)  # the sweep uses the Ray this process started
    try:
        assert main(sweep_args(grid, tmp_path / "out", "--algos", "calql")) == 0
    finally:
        ray.shutdown()
    assert run_lines(capsys.readouterr().out) == {f"calql/seed{s}": ["started", "finished"] for s in (0, 1)}
    for run in ("bc", "calql/seed0", "calql/seed1"):
        assert rows(tmp_path / "out/toy-bimodal" / run) == rows(local / "toy-bimodal" / run)
    for seed in (0, 1):
        ray_cfg = json.loads((tmp_path / f"out/toy-bimodal/calql/seed{seed}/config.json").read_text())
        assert ray_cfg["train"]["threads"] == 1  # --cpus-per-run
        assert (tmp_path / f"out/toy-bimodal/calql/seed{seed}/sweep.json").read_text() == (
            local / f"toy-bimodal/calql/seed{seed}/sweep.json").read_text()


def test_missing_ray_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert main(["sweep", "--out", str(tmp_path / "out"), "--tasks", "toy-bimodal", "--algos", "ogpo+"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'ogpo[sweep]'" in err and "--local" in err
    assert not (tmp_path / "out").exists()


def test_a_run_stopped_by_a_signal_is_resumed_not_held_as_failed(local_sweep, tmp_path, monkeypatch, capsys):
    from ogpo import Interrupted, sweep

    _, finished, _ = local_sweep
    real = sweep.finetune
    monkeypatch.setattr(sweep, "finetune", lambda *a, **k: (_ for _ in ()).throw(Interrupted("stopped by SIGTERM")))
    args = ["sweep", "--out", str(tmp_path / "out"), "--local", "--tasks", "toy-bimodal", "--algos", "ogpo+",
            "--seeds", "0", "--bc", f"toy-bimodal={finished / 'toy-bimodal' / 'bc'}",
            *(f"--set={key}={value}" for key, value in SMALL.items())]
    assert main(args) == Interrupted.EXIT_CODE
    out, err = capsys.readouterr()
    assert run_lines(out) == {"ogpo+/seed0": ["started", "interrupted"]} and "the same command resumes them" in err
    assert not (tmp_path / "out" / "sweep_state.json").exists()  # nothing recorded as failed
    monkeypatch.setattr(sweep, "finetune", real)
    assert main(args) == 0 and run_lines(capsys.readouterr().out)["ogpo+/seed0"][-1] == "finished"


def test_cuda_runs_request_a_share_of_a_gpu_from_ray(tmp_path, monkeypatch, capsys):
    from ogpo import sweep as sweep_module

    assert sweep_module.run_gpus({}) == 0.0 and sweep_module.run_gpus({"train.device": "cpu"}, 1.0) == 0.0
    assert sweep_module.run_gpus({"train.device": "cuda"}) == sweep_module.GPU_SHARE == 0.25
    assert sweep_module.run_gpus({"train.device": "cuda:1"}, 0.5) == 0.5
    requested = []

    class RayError(Exception):
        pass

    class FakeRay:  # records the resources of every task; each task "dies", so the sweep records failures
        exceptions = type("exceptions", (), {"RayError": RayError})

        def is_initialized(self):
            return True

        def remote(self, num_cpus):
            class Task:
                def options(self, **resources):
                    requested.append({"num_cpus": num_cpus, **resources})
                    return self

                def remote(self, *args):
                    return object()
            return lambda fn: Task()

        def wait(self, refs, num_returns):
            return [refs[0]], refs[1:]

        def get(self, ref):
            raise RayError("no GPU here")

    monkeypatch.setattr(sweep_module, "import_ray", lambda: FakeRay())
    args = ["sweep", "--out", str(tmp_path / "out"), "--tasks", "toy-bimodal", "--algos", "ogpo+", "--seeds", "0", "1",
            "--set", "train.device=cuda"]
    assert main(args) == 2
    assert "on Ray (local, 1 CPU(s) and 0.25 GPU(s) per run)" in capsys.readouterr().out
    assert requested == [{"num_cpus": 1, "num_gpus": 0.25}] * 3  # the BC start and both runs
    requested.clear()
    assert main([*args, "--gpus-per-run", "1"]) == 2 and {r["num_gpus"] for r in requested} == {1.0}


def test_each_run_records_the_grid_file_it_came_from(tmp_path):
    """sweep.json names the --grid file (what `ogpo report` prints as the runs' provenance): as given, or relative
    to the git checkout holding it."""
    from ogpo.cli import build_parser
    from ogpo.sweep import expand, grid_from_args

    (tmp_path / "grid.toml").write_text(GRID)

    def records(argv):
        return [spec.record() for spec in expand(grid_from_args(build_parser(argv).parse_args(argv)))]

    from_file = records(sweep_args(tmp_path / "grid.toml", tmp_path / "out"))
    assert len(from_file) == len(RUNS) and {r["grid_file"] for r in from_file} == {str(tmp_path / "grid.toml")}
    assert from_file[0]["overrides"] == {**SMALL, "calql.critic_pretrain_steps": "20"}  # [set] and --set
    flags_only = records(["sweep", "--tasks", "toy-bimodal", "--algos", "ogpo+", "--out", str(tmp_path / "out")])
    assert [r["grid_file"] for r in flags_only] == [None]
    # a grid inside a git checkout is named from the checkout's root, whichever directory the sweep ran from
    (tmp_path / "repo" / ".git").mkdir(parents=True)
    (tmp_path / "repo" / "grids").mkdir()
    (tmp_path / "repo" / "grids" / "grid.toml").write_text(GRID)
    in_checkout = records(sweep_args(tmp_path / "repo" / "grids" / "grid.toml", tmp_path / "out"))
    assert {r["grid_file"] for r in in_checkout} == {"grids/grid.toml"}
