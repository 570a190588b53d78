"""The self-describing run directory: resolved config, metrics.jsonl, TensorBoard events, checkpoints, plots."""

from __future__ import annotations

import errno
import fcntl
import functools
import json
import math
import os
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

from ogpo import OGPOError
from ogpo.config import RunConfig
from ogpo.train.checkpoint import write_json_atomic


def hold_lock(path: Path, busy: str):
    """An exclusive flock on `path` (the OS releases it however the process ends), holding this process's pid; the
    open file, to close when done. Raises OGPOError with `busy`, formatted with the holder, if another holds it."""
    handle = open(path, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "pid unknown"
        handle.close()
        raise OGPOError(busy.format(holder=holder)) from None
    handle.truncate(0)
    handle.write(f"pid {os.getpid()}")
    handle.flush()
    return handle


RUN_LOCK = ".run.lock"
_RUN_LOCKS: dict[Path, object] = {}
"""This process's run locks by run directory. A later RunDir of the same run in this process takes over the lock (an
earlier one may linger in a traceback); the lock keeps other processes out."""


def lock_run(path: Path):
    key = path.resolve()
    if key in _RUN_LOCKS:
        _RUN_LOCKS.pop(key).close()
    _RUN_LOCKS[key] = hold_lock(path / RUN_LOCK, f"another process ({{holder}}) is training in {path}; wait for it to "
                                "end, or stop it (SIGTERM checkpoints it), then resume")
    return _RUN_LOCKS[key]


def unlock_run(path: Path, handle) -> None:
    handle.close()
    if _RUN_LOCKS.get(path.resolve()) is handle:
        del _RUN_LOCKS[path.resolve()]


PROVENANCE_FILE = "provenance.json"
"""RUN/provenance.json: {"ogpo_version", "commits", "start"}: the version the run started with, the git commits of
the code that trained it, one more each time a resume runs other code (`source_commit`; empty where ogpo is no git
checkout), and for a fine-tuning run the BC start it loaded, {"policy_sha256"} (the start checkpoint's own
checksum of its policy file): runs that report one start started from the same network, on any machine."""


@functools.cache
def source_commit() -> str | None:
    """The git commit of the ogpo source this process runs, with "+dirty" where tracked files differ from it; None
    where ogpo is not a git checkout (an installed package, or no git)."""
    package = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(package), *args], capture_output=True, text=True, timeout=30,
                              check=True).stdout.strip()

    try:
        git("ls-files", "--error-unmatch", "__init__.py")  # ogpo's own checkout, not a repository around a venv
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def checkout_relative(path: str) -> str:
    """`path` relative to the root of the git checkout that holds it (`docs/results/grids/lift.toml`), so that what a
    run records names no machine's directories; as given where no checkout holds it."""
    resolved = Path(path).resolve()
    root = next((parent for parent in resolved.parents if (parent / ".git").exists()), None)
    return path if root is None else resolved.relative_to(root).as_posix()


def record_provenance(path: Path, start: dict | None = None) -> None:
    """Add this process's `source_commit` to `path/provenance.json` (written at a run's start, extended by a
    resume that runs other code), and the run's BC `start` where given (a new run; a resume keeps the first)."""
    from ogpo import __version__

    file = path / PROVENANCE_FILE
    record = json.loads(file.read_text()) if file.exists() else {"commits": []}
    commit = source_commit()
    if commit is not None and record["commits"][-1:] != [commit]:
        record["commits"].append(commit)
    record.setdefault("ogpo_version", __version__)  # the version the run started with
    if start is not None:
        record.setdefault("start", start)
    write_json_atomic(file, record)


def read_provenance(path: Path) -> dict | None:
    """A run's provenance.json, or None for a run written before runs recorded it."""
    file = path / PROVENANCE_FILE
    return json.loads(file.read_text()) if file.exists() else None


def to_float(value) -> float:
    return float(value.item() if hasattr(value, "item") else value)


class RunDir:
    """Owns one run's files. Metric rows always carry `env_steps`, `phase` and `time_s`."""

    def __init__(self, path: Path | str, cfg: RunConfig, resume: bool = False, purge_step: int | None = None,
                 start: dict | None = None):
        self.path = Path(path)
        self.cfg = cfg
        self.path.mkdir(parents=True, exist_ok=True)
        self.checkpoints = self.path / "checkpoints"
        self.metrics_path = self.path / "metrics.jsonl"
        if not resume and self.metrics_path.exists() and self.metrics_path.stat().st_size:
            raise OGPOError(f"{self.path} already holds a run; pass --resume to continue it or choose a new --run-dir")
        # Two processes on one run would interleave metric rows, and a resume truncates them under the other.
        self._lock = lock_run(self.path)
        if not resume:
            write_json_atomic(self.path / "config.json", cfg.to_dict())
        record_provenance(self.path, start)
        self.num_rows = self._count_rows()
        self._start = time.time()
        self._writer = None
        self._purge_step = purge_step
        self._tracker = None

    @classmethod
    def open_existing(cls, path: Path | str, purge_step: int | None = None) -> "RunDir":
        path = Path(path)
        if not (path / "config.json").exists():
            raise OGPOError(f"{path} is not a run directory (no config.json); nothing to resume")
        return cls(path, RunConfig.from_dict(json.loads((path / "config.json").read_text())), resume=True,
                   purge_step=purge_step)

    @property
    def writer(self):
        if self._writer is None:  # TensorBoard is imported only when a run actually logs
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.path), purge_step=self._purge_step)
        return self._writer

    @property
    def tracker(self):
        """The Weights & Biases run mirroring this directory (`train.wandb`), opened on first use; None when off."""
        if self._tracker is None and self.cfg.train.wandb:
            self._tracker = open_wandb(self.path, self.cfg)
        return self._tracker

    def _count_rows(self) -> int:
        if not self.metrics_path.exists():
            return 0
        with self.metrics_path.open() as f:
            return sum(1 for _ in f)

    def rows(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        with self.metrics_path.open() as f:
            return [json.loads(line) for line in f if line.strip()]

    def truncate_rows(self, num_rows: int) -> None:
        """Drop rows written after a checkpoint so a resumed run neither loses nor repeats one."""
        kept = self.rows()[:num_rows]
        fd, tmp = tempfile.mkstemp(dir=self.path, prefix=".metrics.")
        with os.fdopen(fd, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in kept)
        os.replace(tmp, self.metrics_path)
        self.num_rows = len(kept)

    def log(self, phase: str, env_steps: int, values: dict, step: int | None = None, time_offset: float = 0.0) -> dict:
        """Append a metric row (flushed at once) and mirror its numbers to TensorBoard at `step` (default env_steps)."""
        row = {"phase": phase, "env_steps": int(env_steps), "time_s": round(time_offset + time.time() - self._start, 3)}
        row.update({k: (to_float(v) if not isinstance(v, (str, bool)) else v) for k, v in values.items()})
        try:
            append_whole(self.metrics_path, (json.dumps(row) + "\n").encode())
        except OSError as err:
            raise OGPOError(f"writing a metric row to {self.metrics_path} failed ({err.strerror or err}); the rows "
                            f"before it and the last checkpoint are intact. Free space under {self.path}, then "
                            f"resume the run (--resume {self.path})") from err
        self.num_rows += 1
        scalars = {f"{phase}/{key}": value for key, value in row.items()
                   if key not in ("phase", "env_steps", "time_s") and isinstance(value, float) and math.isfinite(value)}
        for key, value in scalars.items():
            self.writer.add_scalar(key, value, step if step is not None else env_steps)
        self.writer.flush()
        if self.tracker is not None:
            self.tracker.log({**scalars, "env_steps": row["env_steps"], "time_s": row["time_s"]})
        return row

    def elapsed(self) -> float:
        return time.time() - self._start

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        if self._tracker is not None:
            self._tracker.finish()
            self._tracker = None
        unlock_run(self.path, self._lock)  # releases the run for a later resume


def append_whole(path: Path, data: bytes) -> None:
    """Append `data` to `path` entirely or not at all: a failed or short write (a full disk) is cut off again, so
    the file never ends in half a row."""
    with open(path, "ab", buffering=0) as f:
        size = f.tell()
        try:
            if f.write(data) != len(data):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        except OSError:
            f.truncate(size)
            raise


def wandb_mode() -> str:
    """WANDB_MODE if set; else online only where credentials exist (WANDB_API_KEY, or a ~/.netrc entry for the
    W&B host), offline otherwise. No connection is tried to decide, so machines without network never wait."""
    if os.environ.get("WANDB_MODE"):
        return os.environ["WANDB_MODE"]
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    has_netrc = netrc.exists() and "api.wandb.ai" in netrc.read_text(errors="ignore")
    return "online" if os.environ.get("WANDB_API_KEY") or has_netrc else "offline"


def open_wandb(path: Path, cfg: RunConfig):
    """A W&B run for run directory `path`: its config, one id kept in `path/wandb_id` so a resumed run continues
    the same W&B run, files under `path/wandb/`; offline runs sync later with `wandb sync PATH/wandb`."""
    try:
        import wandb
    except ImportError as err:
        raise OGPOError("train.wandb needs Weights & Biases: pip install 'ogpo[track]'") from err
    id_file = path / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.exists() else uuid.uuid4().hex[:8]
    id_file.write_text(run_id)
    return wandb.init(project=cfg.train.wandb, id=run_id, resume="allow", name=path.name, dir=str(path),
                      config=cfg.to_dict(), mode=wandb_mode())


SUCCESS_CURVES = (("eval/success_rate", "online actor (ODE)"), ("eval_acting/success_rate", "acting rule (best-of-N SDE)"))
"""The success metrics a run's plot draws, and their labels: the two rules OGPO evaluates (`train.eval_acting`)."""


def success_curves(rows: list[dict], x_key: str) -> dict[str, list[tuple[float, float]]]:
    """{label: [(x, success rate), ...]} of each rule of `SUCCESS_CURVES` that `rows` evaluate."""
    curves = {label: [(r[x_key], r[key]) for r in rows if key in r and x_key in r] for key, label in SUCCESS_CURVES}
    return {label: points for label, points in curves.items() if points}


def plot_success(rows: list[dict], path: Path, x_key: str, title: str) -> Path | None:
    """Success rate against x_key of each evaluated rule (`success_curves`: the online actor, and the acting rule
    where the run evaluates it), one labelled line each; returns the file or None when nothing was evaluated."""
    curves = success_curves(rows, x_key)
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = next((r["eval/episodes"] for r in rows if "eval/episodes" in r), None)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, points in curves.items():
        xs, ys = zip(*points)
        ax.plot(xs, ys, marker="o", label=label)
    ax.set_xlabel(x_key.replace("_", " "))
    ax.set_ylabel(f"success rate ({int(episodes)} eval episodes)" if episodes else "success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend(loc="lower right")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_q_vs_mc(run_path: Path, env_steps: int, pairs: list[tuple[float, float]]) -> Path:
    """One evaluation's (Q, Monte-Carlo return) pairs as `q_vs_mc/<env_steps>.json` (rewritten if re-evaluated)."""
    q, mc = (list(column) for column in zip(*pairs)) if pairs else ([], [])
    path = Path(run_path) / "q_vs_mc" / f"{env_steps}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {"env_steps": env_steps, "q": [round(v, 4) for v in q], "mc": [round(v, 4) for v in mc]})
    return path


def read_q_vs_mc(run_path: Path) -> list[dict]:
    """Every evaluation's Q-vs-Monte-Carlo pairs of a run, by env steps."""
    files = sorted((Path(run_path) / "q_vs_mc").glob("*.json"), key=lambda p: int(p.stem))
    return [json.loads(p.read_text()) for p in files]


def q_vs_mc_figure(series: dict[str, tuple[list[float], list[float]]], path: Path, title: str) -> Path | None:
    """Scatter of critic Q against the Monte-Carlo return of the same decision points, one colour per series."""
    series = {k: v for k, v in series.items() if len(v[0])}
    if not series:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 5))
    values = [x for q, mc in series.values() for x in (*q, *mc)]
    low, high = min(values), max(values)
    ax.plot([low, high], [low, high], color="grey", lw=1, ls="--", label="Q = return")
    for label, (q, mc) in series.items():
        ax.scatter(mc, q, s=4, alpha=0.35, label=label)
    ax.set_xlabel("Monte-Carlo discounted return from the decision point")
    ax.set_ylabel("critic Q of the executed chunk")
    ax.grid(alpha=0.3)
    ax.legend(markerscale=3, fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_q_vs_mc(run_path: Path, title: str) -> Path | None:
    """`q_vs_mc.png` of a run: its first (BC start) and last evaluation."""
    evals = read_q_vs_mc(run_path)
    if not evals:
        return None
    chosen = {f"env step {e['env_steps']}": (e["q"], e["mc"]) for e in (evals[0], evals[-1])}
    return q_vs_mc_figure(chosen, Path(run_path) / "q_vs_mc.png", f"{title}: critic vs Monte-Carlo")
