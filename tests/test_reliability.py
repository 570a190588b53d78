"""Runs that survive what machines do: damaged checkpoints are skipped on resume, a chosen checkpoint can be
resumed, a full disk loses nothing already saved, and SIGTERM stops with a checkpoint and a distinct exit code."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.envs.registry import get_task
from ogpo.train import checkpoint as checkpoint_module
from ogpo.train.checkpoint import find_checkpoint, load_checkpoint
from ogpo.train.online import finetune
from test_pipeline import POINTMAZE_SMALL, _comparable, pointmaze_bc_start

RELIABLE = {**POINTMAZE_SMALL, "train.checkpoint_every": 300, "train.keep_checkpoints": 3}


@pytest.fixture(scope="module")
def bc(tmp_path_factory):
    return pointmaze_bc_start(tmp_path_factory, RELIABLE)


@pytest.fixture(scope="module")
def full_run(bc, tmp_path_factory):
    cfg, bc_path = bc
    path = tmp_path_factory.mktemp("full") / "run"
    return finetune(cfg, path, init_checkpoint=bc_path, progress=False), path


def rows(path: Path) -> list[dict]:
    return _comparable([json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()])


def numbered(path: Path) -> list[str]:
    return sorted((p.name for p in (path / "checkpoints").iterdir() if p.name.isdigit()), key=int)


def test_checkpoints_record_checksums_and_a_truncated_file_is_skipped_on_resume(bc, full_run, tmp_path, capsys):
    cfg, bc_path = bc
    full, full_path = full_run
    out = finetune(cfg, tmp_path / "cut", init_checkpoint=bc_path, progress=False, stop_after_env_steps=700)
    names = numbered(tmp_path / "cut")
    assert len(names) >= 2
    shutil.copytree(tmp_path / "cut", tmp_path / "chosen")
    newest = tmp_path / "cut" / "checkpoints" / names[-1]
    meta = json.loads((newest / "meta.json").read_text())
    assert set(meta["files"]) == {f"{g}.safetensors" for g in meta["state_skeletons"]}
    buffer = newest / "buffer.safetensors"
    buffer.write_bytes(buffer.read_bytes()[: buffer.stat().st_size // 2])  # a half-written file
    assert find_checkpoint(tmp_path / "cut").path.name == names[-2]
    resumed = finetune(None, tmp_path / "cut", resume=True, progress=False)
    err = capsys.readouterr().err
    assert f"skipping damaged checkpoint {newest}" in err and "does not match its recorded checksum" in err
    assert out["interrupted_at"] >= int(names[-1]) and resumed["env_steps"] == full["env_steps"]
    # the fallback is exactly a resume from that older checkpoint: its later rows are dropped and replayed
    finetune(None, tmp_path / "chosen", resume=True, progress=False, checkpoint=names[-2])
    assert rows(tmp_path / "cut") == rows(tmp_path / "chosen")


def test_eval_export_and_load_policy_name_the_damaged_checkpoint_they_skip(full_run, tmp_path, capsys):
    import ogpo
    from ogpo.cli import main

    _, full_path = full_run
    shutil.copytree(full_path, tmp_path / "run")
    names = numbered(tmp_path / "run")
    newest, older = (tmp_path / "run" / "checkpoints" / n for n in (names[-1], names[-2]))
    policy = newest / "policy.safetensors"
    policy.write_bytes(policy.read_bytes()[: policy.stat().st_size // 2])  # a truncated policy file
    assert main(["eval", "--checkpoint", str(tmp_path / "run"), "--episodes", "2", "--envs", "2"]) == 0
    out, err = capsys.readouterr()
    assert f"skipping damaged checkpoint {newest}" in err and f"using {older.name}" in err
    assert json.loads(out.strip().splitlines()[-1])["checkpoint"] == str(older)
    assert main(["export", "--checkpoint", str(tmp_path / "run"), "--out", str(tmp_path / "export")]) == 0
    assert f"skipping damaged checkpoint {newest}" in capsys.readouterr().err
    assert json.loads((tmp_path / "export" / "config.json").read_text())["source_checkpoint"] == str(older)
    assert ogpo.load_policy(tmp_path / "run").meta["checkpoint_path"] == str(older)
    assert f"skipping damaged checkpoint {newest}" in capsys.readouterr().err


def test_resume_from_a_chosen_checkpoint(bc, full_run, tmp_path):
    cfg, bc_path = bc
    full, full_path = full_run
    first = numbered(full_path)[0]
    for copy in ("a", "b"):
        shutil.copytree(full_path, tmp_path / copy)
    with pytest.raises(OGPOError, match="has no checkpoint '123'.*it has"):
        finetune(None, tmp_path / "a", resume=True, progress=False, checkpoint="123")
    resumed = finetune(None, tmp_path / "a", resume=True, progress=False, checkpoint=first)
    assert resumed["env_steps"] == full["env_steps"]
    kept = [r for r in rows(full_path)][: load_checkpoint(full_path / "checkpoints" / first)[0]["metric_rows"]]
    assert rows(tmp_path / "a")[: len(kept)] == kept  # the rows up to that checkpoint are the original's
    finetune(None, tmp_path / "b", resume=True, progress=False, checkpoint=first)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")  # and what follows is deterministic


def test_full_disk_keeps_the_previous_checkpoint_and_rows(bc, tmp_path, monkeypatch):
    cfg, bc_path = bc
    real = checkpoint_module._write_group
    checkpoints: list[Path] = []

    def filling(path, tensors):
        if path.parent not in checkpoints:
            checkpoints.append(path.parent)
        if len(checkpoints) > 1:  # the first checkpoint fits, the second fills the disk
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, tensors)

    monkeypatch.setattr(checkpoint_module, "_write_group", filling)
    with pytest.raises(OGPOError, match="No space left on device.*previous checkpoint and `latest` are intact"):
        finetune(cfg, tmp_path / "run", init_checkpoint=bc_path, progress=False)
    root = tmp_path / "run" / "checkpoints"
    assert not [p for p in root.iterdir() if p.name.startswith(".tmp")]  # the partial write is gone
    meta, _ = load_checkpoint(tmp_path / "run")
    assert (root / "latest").read_text() == numbered(tmp_path / "run")[-1] == str(meta["loop"]["env_steps"])
    assert len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()) >= meta["metric_rows"]
    monkeypatch.setattr(checkpoint_module, "_write_group", real)
    assert finetune(None, tmp_path / "run", resume=True, progress=False)["env_steps"] >= cfg.train.env_steps


def test_sigterm_writes_a_checkpoint_and_exits_with_a_distinct_code(bc, tmp_path):
    cfg, bc_path = bc
    run = tmp_path / "run"
    # a budget the run never reaches, so it is still running when signalled; eager, because `train.compile auto`
    # compiles runs this long, which on a loaded machine outlasts the wait for the first checkpoint
    settings = {**RELIABLE, "train.env_steps": 100_000, "train.threads": 1, "train.compile": "none"}
    flags = [f"--{k}={v}" for k, v in settings.items() if not k.startswith("pretrain.")]
    proc = subprocess.Popen([sys.executable, "-m", "ogpo.cli", "finetune", "--policy", str(bc_path), "--run-dir",
                             str(run), "--algo", "ogpo+", *flags], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (run / "checkpoints" / "latest").exists() and time.time() < deadline:
        time.sleep(0.2)
    if not (run / "checkpoints" / "latest").exists():
        proc.kill()
        pytest.fail(f"no first checkpoint within 2 minutes: {proc.communicate()[1][-2000:]}")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 75 and "stopped by SIGTERM" in err and f"--resume {run}" in err
    meta, _ = load_checkpoint(run)
    stopped_at = meta["loop"]["env_steps"]
    assert not meta["loop"]["complete"] and (run / "checkpoints" / str(stopped_at)).is_dir()
    # resuming from the stop is deterministic: two copies resumed give the same rows
    cfg_short = json.loads((run / "config.json").read_text())
    cfg_short["train"]["env_steps"] = stopped_at + 400
    for copy in ("a", "b"):
        shutil.copytree(run, tmp_path / copy)
        (tmp_path / copy / "config.json").write_text(json.dumps(cfg_short))
        finetune(None, tmp_path / copy, resume=True, progress=False)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")


# --------------------------------------------------------------------------------------------------------------
# Bad demonstrations: each a clear error naming the file, the episode and the fix


def demos(**changes):
    from ogpo.data.demoset import DemoSet

    rng = np.random.default_rng(0)
    arrays = {"observations": rng.normal(size=(9, 3)), "actions": rng.uniform(-1, 1, size=(9, 2)),
              "rewards": -np.ones(9), "episode_ends": np.array([3, 6, 9]), "success": np.array([True, False, True])}
    for name, (index, value) in changes.items():
        arrays[name] = arrays[name].copy()
        arrays[name][index] = value
    return DemoSet(**arrays, source="/data/my_demos.hdf5")


@pytest.mark.parametrize("changes, message", [
    ({"observations": ((4, 1), np.nan)}, r"my_demos.hdf5: observations contain NaN or inf in episode\(s\) \[1\] "
                                         r"\(first at step 4\); drop those episodes"),
    ({"actions": ((8, 0), np.inf)}, r"actions contain NaN or inf in episode\(s\) \[2\]"),
    ({"episode_ends": (1, 3)}, r"my_demos.hdf5: episode ends .* \(episodes \[1\] have no steps\); drop empty episodes"),
])
def test_bad_demonstrations_name_file_episode_and_fix(changes, message):
    with pytest.raises(OGPOError, match=message):
        demos(**changes)


def test_mismatched_lengths_and_out_of_bounds_actions(tmp_path):
    from ogpo.data.demoset import DemoSet

    with pytest.raises(OGPOError, match="my.npz: 9 observations but 8 actions and 9 rewards.*re-record"):
        DemoSet(np.zeros((9, 3)), np.zeros((8, 2)), np.zeros(9), [9], [True], source="my.npz")
    wild = demos(actions=((5, 1), 1.7))
    wild.check_action_bounds(-2.0, 2.0, "mine")  # inside wider bounds
    with pytest.raises(OGPOError, match=r"my_demos.hdf5: actions leave the bounds of task 'mine' \[-1, 1\] in "
                                        r"episode\(s\) \[1\] \(1 steps; first at step 5.*clip the actions"):
        wild.check_action_bounds(-1.0, 1.0, "mine")
    demos(actions=((5, 1), 1.0 + 1e-5)).check_action_bounds(-1.0, 1.0, "mine")  # float rounding is tolerated


def test_a_demo_file_with_nan_is_refused_by_pretrain_naming_the_file(tmp_path):
    """Through a real file and the pipeline: nothing is written for a refused data set."""
    from ogpo.data.ogbench_npz import write_ogbench_npz

    task = get_task("toy-pointmaze")
    good = task.expert(3, 0)
    obs = good.observations.copy()
    obs[good.episode_ends[0] + 2, 0] = np.nan  # episode 1
    bad = type(good).__new__(type(good))
    bad.__dict__.update(good.__dict__)
    bad.observations = obs
    write_ogbench_npz(tmp_path / "bad.npz", bad)
    with pytest.raises(OGPOError, match=r"bad.npz.*observations contain NaN or inf in episode\(s\) \[1\]"):
        ogpo_pretrain(tmp_path)


def ogpo_pretrain(tmp_path):
    import ogpo

    return ogpo.pretrain("toy-pointmaze", tmp_path / "bc", demos=tmp_path / "bad.npz", overrides=RELIABLE, progress=False)


# --------------------------------------------------------------------------------------------------------------
# SIGKILL at any moment: the resumed run's rows equal the uninterrupted run's


KILL_AFTER_FILES = """
import os, signal, sys
from ogpo.cli import main
from ogpo.train import checkpoint

limit, written, write = int(sys.argv[1]), [0], checkpoint._write_group

def write_then_die_at_the_limit(path, tensors):
    write(path, tensors)
    written[0] += 1
    if written[0] == limit:
        os.kill(os.getpid(), signal.SIGKILL)

checkpoint._write_group = write_then_die_at_the_limit
sys.exit(main(sys.argv[2:]))
"""
"""`ogpo ARGS` in a process that SIGKILLs itself right after writing its N-th checkpoint group file (argv[1]),
i.e. inside `save_checkpoint`, between two files."""


def cli_finetune(bc_path: Path, run: Path, kill_after_files: int | None = None,
                 kill_after_s: float | None = None) -> int:
    settings = {**RELIABLE, "train.threads": 1}
    flags = [f"--{k}={v}" for k, v in settings.items() if not k.startswith("pretrain.")]
    ogpo = ["-m", "ogpo.cli"] if kill_after_files is None else ["-c", KILL_AFTER_FILES, str(kill_after_files)]
    proc = subprocess.Popen([sys.executable, *ogpo, "finetune", "--policy", str(bc_path), "--run-dir", str(run),
                             *flags], stderr=subprocess.DEVNULL)
    if kill_after_s is not None:
        deadline = time.time() + 120
        while not (run / "checkpoints" / "latest").exists() and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(kill_after_s)  # somewhere between checkpoints, mid-episode
        proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=300)


def test_sigkill_anywhere_then_resume_equals_the_uninterrupted_run(bc, tmp_path):
    _, bc_path = bc
    assert cli_finetune(bc_path, tmp_path / "full") == 0
    reference = rows(tmp_path / "full")
    # 7 group files per checkpoint: killed after the 10th file, i.e. between two files of the second checkpoint
    killed_in_save = cli_finetune(bc_path, tmp_path / "in-save", kill_after_files=10)
    killed_mid_run = cli_finetune(bc_path, tmp_path / "mid-run", kill_after_s=1.5)
    assert killed_in_save == killed_mid_run == -signal.SIGKILL
    leftovers = [p.name for p in (tmp_path / "in-save" / "checkpoints").iterdir() if p.name.startswith(".tmp")]
    assert leftovers and numbered(tmp_path / "in-save") == numbered(tmp_path / "full")[:1]  # the half-written one
    for name in ("in-save", "mid-run"):
        finetune(None, tmp_path / name, resume=True, progress=False)
        assert rows(tmp_path / name) == reference, name
    assert not [p for p in (tmp_path / "in-save" / "checkpoints").iterdir() if p.name.startswith(".tmp")]


def test_ctrl_c_to_the_whole_process_group_with_env_workers_checkpoints_and_a_sigterm_before_the_loop_exits_cleanly(
        bc, tmp_path):
    """A terminal's Ctrl-C reaches every process of the group, env workers included: they leave stopping to the
    learner, which drains them to episode boundaries and checkpoints. A SIGTERM before the loop (while the BC start
    is evaluated) stops at once, with no worker tracebacks."""
    cfg, bc_path = bc
    settings = {**RELIABLE, "train.env_steps": 100_000, "train.threads": 1, "train.compile": "none",
                "train.env_workers": 2}
    flags = [f"--{k}={v}" for k, v in settings.items() if not k.startswith("pretrain.")]

    def start(run: Path, *extra: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "ogpo.cli", "finetune", "--policy", str(bc_path), "--run-dir",
                                 str(run), "--algo", "ogpo+", *flags, *extra], stderr=subprocess.PIPE, text=True,
                                start_new_session=True)

    run = tmp_path / "run"
    proc = start(run)
    deadline = time.time() + 120
    while not (run / "checkpoints" / "latest").exists() and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 75 and "stopped by SIGINT" in err and "Traceback" not in err, err[-3000:]
    meta, _ = load_checkpoint(run)
    assert not meta["loop"]["complete"]

    early = tmp_path / "early"
    proc = start(early, "--train.endpoint_eval_episodes=100000")  # a start evaluation that outlasts the wait
    while not (early / "config.json").exists() and time.time() < deadline + 120:
        time.sleep(0.05)
    time.sleep(2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted (SIGTERM)" in err and "Traceback" not in err, err[-3000:]
    assert not (early / "checkpoints").exists()


# --------------------------------------------------------------------------------------------------------------
# Pretraining stops gracefully too, and its resume equals the uninterrupted run


def cli_pretrain(run: Path, stop_after_first_eval: bool = False) -> subprocess.CompletedProcess:
    settings = {"pretrain.max_steps": 4000, "pretrain.eval_every": 1000, "pretrain.eval_episodes": 4,
                "pretrain.clip_threshold": 0.0, "pretrain.num_demos": 20, "train.eval_envs": 4, "train.threads": 1,
                "policy.hidden_dim": 32, "policy.num_layers": 2}
    command = [sys.executable, "-m", "ogpo.cli", "pretrain", "--task", "toy-pointmaze", "--run-dir", str(run),
               *(f"--{k}={v}" for k, v in settings.items())]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if stop_after_first_eval:
        deadline = time.time() + 120
        while not (run / "checkpoints" / "latest").exists() and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(command, proc.returncode, out, err)


def test_sigterm_stops_pretraining_with_a_checkpoint_and_resume_equals_the_uninterrupted_run(tmp_path):
    import ogpo
    from safetensors.torch import load_file

    assert cli_pretrain(tmp_path / "full").returncode == 0
    stopped = cli_pretrain(tmp_path / "stopped", stop_after_first_eval=True)
    assert stopped.returncode == 75 and "stopped by SIGTERM at BC step" in stopped.stderr
    assert f"ogpo pretrain --resume {tmp_path / 'stopped'}" in stopped.stderr
    meta, _ = load_checkpoint(tmp_path / "stopped", groups=())
    assert meta["kind"] == "bc-stopped" and 1000 <= meta["loop"]["done"] < 4000
    with pytest.raises(OGPOError, match="stopped before clip-BC finished.*ogpo pretrain --resume"):
        ogpo.finetune(tmp_path / "stopped", tmp_path / "ft", progress=False)
    ogpo.pretrain(resume=tmp_path / "stopped", progress=False)
    assert rows(tmp_path / "stopped") == rows(tmp_path / "full")
    assert not (tmp_path / "stopped" / "checkpoints" / "stopped").exists()
    final = [load_file(tmp_path / name / "checkpoints" / "bc" / "policy.safetensors") for name in ("full", "stopped")]
    assert final[0].keys() == final[1].keys() and all((final[0][k] == final[1][k]).all() for k in final[0])


def test_a_full_disk_while_writing_metrics_leaves_whole_rows_and_a_clear_error(tmp_path, monkeypatch):
    from ogpo.config import build_config
    from ogpo.train import rundir as rundir_module

    run = rundir_module.RunDir(tmp_path / "run", build_config("cpu", task="toy-pointmaze"))
    run.log("online", 0, {"eval/success_rate": 0.5})
    before = (tmp_path / "run" / "metrics.jsonl").read_bytes()

    class HalfWrite:  # the disk fills up halfway through the row
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    real_open = open
    monkeypatch.setattr(rundir_module, "open", lambda *a, **k: HalfWrite(real_open(*a, **k)), raising=False)
    with pytest.raises(OGPOError, match=r"writing a metric row .* failed \(No space left on device\); the rows before "
                                        r"it and the last checkpoint are intact.*--resume"):
        run.log("online", 100, {"eval/success_rate": 0.75})
    assert (tmp_path / "run" / "metrics.jsonl").read_bytes() == before and run.num_rows == 1
    run.close()


def test_a_run_that_another_process_trains_is_refused_until_it_ends(tmp_path):
    from ogpo.config import build_config
    from ogpo.train.rundir import RunDir

    cfg = build_config("cpu", task="toy-pointmaze")
    holder = subprocess.Popen(  # a second process training in the run directory (it stays in RunDir until killed)
        [sys.executable, "-c", "import sys, time; from ogpo.config import build_config; from ogpo.train.rundir import "
         "RunDir; run = RunDir(sys.argv[1], build_config('cpu', task='toy-pointmaze')); print('in', flush=True); "
         "time.sleep(600)", str(tmp_path / "run")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "in"
        with pytest.raises(OGPOError, match=rf"another process \(pid {holder.pid}\) is training in .*run; wait"):
            RunDir.open_existing(tmp_path / "run")  # a resume would truncate its metric rows
        with pytest.raises(OGPOError, match=rf"pid {holder.pid}"):
            RunDir(tmp_path / "run", cfg, resume=True)
    finally:
        holder.kill()
        holder.wait()
    run = RunDir.open_existing(tmp_path / "run")  # the OS released the lock with the process
    again = RunDir.open_existing(tmp_path / "run")  # within one process a later RunDir takes the run over
    run.close()
    again.log("online", 0, {"eval/success_rate": 0.5})
    again.close()
    assert len(again.rows()) == 1
