"""Behaviour fixture for refactors: the metrics rows of short seeded runs of every method on toy-pointmaze, and
of OGPO+ on cube-single, recorded from the code before a refactor and compared after it
(`tests/test_regression.py`).

    python tests/regression.py                                # rewrite tests/fixtures/regression.json from the current code
    python tests/regression.py --add toy-pointmaze/ogpo+rank  # add one new run's entry, the others as they are

    python tests/regression.py --platform                     # record this CPU's rows of the platform-bound runs

Rows keep every logged number except wall-clock ones (`time_s`, `time/*`). Bit for bit on the machine and torch
build that recorded the fixture (its `platform` entry); elsewhere CPU kernels may round differently, so the
comparison there allows a relative 1e-3 (`tests/test_regression.py`). Through cube-single's 1,000 updates of the
cpu preset's networks that rounding compounds past any tolerance (a Q-vs-return correlation near zero changes
sign between an Intel and an AMD CPU), so those runs (`PLATFORM_BOUND`) are compared only on a platform the fixture
has rows of: its own, or one of `platforms`, recorded there with `--platform` by code that reproduces the
fixture's other runs.
"""
from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

FIXTURE = Path(__file__).parent / "fixtures" / "regression.json"

SMALL = {
    "pretrain.max_steps": 300, "pretrain.eval_every": 100, "pretrain.eval_episodes": 4,
    "pretrain.clip_threshold": 0.0, "train.warmup_env_steps": 100, "train.checkpoint_every": 100_000,
    "train.eval_every": 200, "train.eval_episodes": 4, "train.eval_envs": 2, "train.log_every": 100,
    "train.num_envs": 2, "train.env_workers": 0, "train.compile": "none", "train.precision": "fp32",
    "policy.hidden_dim": 32, "policy.num_layers": 2, "critic.hidden_dim": 32, "critic.num_layers": 2,
    "critic.num_critics": 2, "actor.num_states": 4, "actor.group_size": 4, "critic.batch_size": 16,
    "actor.bc_batch_size": 8, "calql.critic_pretrain_steps": 20, "dppo.rollout_steps": 20, "dppo.batch_size": 32,
    "dppo.epochs": 2, "qc.best_of_n": 4,
}
"""toy-pointmaze runs of a few hundred env steps: every method's update path, a few seconds each."""

POINTMAZE_ENV_STEPS = {"dppo": 400}  # DPPO updates once per rollout of 20 chunks x 2 envs; the others at 300
CUBE = {"train.env_steps": 1500, "train.warmup_env_steps": 500, "train.eval_every": 1000, "train.eval_episodes": 4,
        "train.eval_envs": 4, "train.log_every": 250, "train.checkpoint_every": 100_000, "train.env_workers": 0,
        "train.compile": "none", "train.precision": "fp32", "pretrain.max_steps": 200, "pretrain.eval_every": 100,
        "pretrain.eval_episodes": 4, "pretrain.clip_threshold": 0.0}
"""OGPO+ on cube-single at the cpu preset's networks (3x256, 5 critics, 64 states x 8 chains), 1,000 updates'
worth of env steps."""
PLATFORM_BOUND = ("cube-single/ogpo+",)
"""Runs whose rows depend on the CPU's rounding beyond a tolerance: compared only where recorded."""


def comparable(rows: list[dict]) -> list[dict]:
    """Rows without their wall-clock entries."""
    return [{k: v for k, v in row.items() if k != "time_s" and not k.startswith("time/")} for row in rows]


def run_rows(task: str, method: str, overrides: dict, root: Path, demos_count: int) -> list[dict]:
    """Pretrain a BC start from the task's scripted expert, fine-tune `method` from it; the comparable rows of
    both, in order."""
    from ogpo.config import build_config
    from ogpo.envs.registry import get_task
    from ogpo.train.online import finetune
    from ogpo.train.pretrain import pretrain

    demos = get_task(task).expert(demos_count, 0)
    cfg = build_config("cpu", task=task, algo=method, overrides=overrides)
    pretrain(cfg, root / "bc", demos, progress=False)
    finetune(cfg, root / method, init_checkpoint=root / "bc", demos=demos, progress=False)
    rows = []
    for part in ("bc", method):
        rows += [json.loads(line) for line in (root / part / "metrics.jsonl").read_text().splitlines()]
    return comparable(rows)


def pointmaze_overrides(method: str) -> dict:
    return {**SMALL, "train.env_steps": POINTMAZE_ENV_STEPS.get(method, 300)}


def recorded_run(name: str, root: Path) -> list[dict]:
    """The comparable rows of the fixture's run `name` ("<task>/<method>"), run now under `root`."""
    task, method = name.split("/")
    if task == "cube-single":
        return run_rows(task, method, CUBE, root, 10)
    return run_rows(task, method, pointmaze_overrides(method), root, 20)


def run_names() -> list[str]:
    """Every registered method on toy-pointmaze, and OGPO+ on cube-single."""
    from ogpo.algos import ALGORITHMS

    return [f"toy-pointmaze/{method}" for method in ALGORITHMS] + ["cube-single/ogpo+"]


def record(root: Path, names: list[str]) -> dict[str, list[dict]]:
    import torch

    torch.set_num_threads(1)
    return {name: recorded_run(name, root / name.replace("/", "-")) for name in names}


def dump(fixture: dict) -> str:
    return json.dumps(fixture, indent=1, sort_keys=True) + "\n"


def add_run(name: str, root: Path) -> None:
    """Record run `name` alone and add it to the fixture, leaving every other entry byte for byte as it was: for a
    method registered after the fixture was recorded. An entry already recorded is never replaced."""
    fixture = json.loads(FIXTURE.read_text())
    if name in fixture["runs"]:
        raise SystemExit(f"{FIXTURE} already records {name}; it is what the code must reproduce, not replaced")
    if not describes(fixture["platform"], platform_id()):
        raise SystemExit(f"{FIXTURE} was recorded on {fixture['platform']}; this is {platform_id()}: record there")
    fixture["runs"].update(record(root, [name]))
    FIXTURE.write_text(dump(fixture))


def add_platform(root: Path) -> None:
    """Record the platform-bound runs on this CPU into the fixture's `platforms`. Only from code whose behaviour
    the fixture records: `tests/test_regression.py` passing here on the other runs says so."""
    fixture = json.loads(FIXTURE.read_text())
    here = platform_id()
    if here == fixture["platform"] or any(p["platform"] == here for p in fixture.get("platforms", [])):  # exactly
        raise SystemExit(f"{FIXTURE} already has rows of {here}")
    fixture.setdefault("platforms", []).append({"platform": here, "runs": record(root, list(PLATFORM_BOUND))})
    FIXTURE.write_text(dump(fixture))


def platform_id() -> dict:
    """This machine as the fixture names platforms. A CPU's name alone can cover several generations ("AMD EPYC"
    on Zen 3 to Zen 5), whose kernels round differently, so the id also holds /proc/cpuinfo's family and model and
    the instruction set torch dispatches to."""
    import torch

    return {"machine": platform.machine(), "processor": _cpuinfo("model name", platform.processor()),
            "cpu_family": _cpuinfo("cpu family"), "cpu_model": _cpuinfo("model"),
            "isa": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "python": platform.python_version()}


def _cpuinfo(field: str, default: str = "") -> str:
    """The first /proc/cpuinfo line of `field` ("model name", "cpu family", "model"), or `default`."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            name, _, value = line.partition(":")
            if name.strip() == field:
                return value.strip()
    except OSError:
        pass
    return default


def describes(recorded: dict, here: dict) -> bool:
    """Whether a platform the fixture recorded is `here`: every key it names agrees (one recorded before ids held
    the CPU family, model and instruction set names any CPU of its name)."""
    return all(here.get(key) == value for key, value in recorded.items())


def platform_rows(fixture: dict, here: dict) -> dict:
    """The platform-bound rows of the most specific `platforms` entry that describes `here` ({} if none)."""
    matches = [p for p in fixture.get("platforms", []) if describes(p["platform"], here)]
    return max(matches, key=lambda p: len(p["platform"]))["runs"] if matches else {}


if __name__ == "__main__":
    import argparse
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--add", metavar="TASK/METHOD", help="record this run alone and add it to the fixture")
    parser.add_argument("--platform", action="store_true",
                        help="record this CPU's rows of the platform-bound runs (PLATFORM_BOUND) into the fixture")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.platform:
            add_platform(Path(tmp))
        elif args.add:
            add_run(args.add, Path(tmp))
        else:
            FIXTURE.parent.mkdir(exist_ok=True)
            FIXTURE.write_text(dump({"platform": platform_id(), "runs": record(Path(tmp), run_names())}))
    fixture = json.loads(FIXTURE.read_text())
    print(f"wrote {FIXTURE}: {len(fixture['runs'])} runs, {sum(len(r) for r in fixture['runs'].values())} rows")
