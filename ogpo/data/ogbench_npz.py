"""Read and write demonstrations in OGBench's npz dataset layout.

OGBench stores a data set as flat per-step arrays over concatenated trajectories: `observations (N, O)`,
`actions (N, A)`, `terminals (N,)` (1.0 on the last step of each trajectory), `qpos`, `qvel` and, for button
environments, `button_states`. Every row is an observation together with the action executed from it, so the
layout maps one-to-one onto `DemoSet` with episode ends taken from `terminals`.

OGBench's released files carry no rewards or success flags (its single-task loader relabels them from `qpos`
against one fixed task). Files written here add two optional arrays, `rewards (N,)` in the task's convention and
`successes (N,)`, 1.0 on every step of an episode that reached success, so a demonstration file keeps what the
trainers need while staying loadable by `ogbench.utils.load_dataset` (which, as for its own files, drops each
trajectory's last row when building transitions, since that row's next observation is not stored).
"""

from __future__ import annotations

import os
import zipfile
import zlib

import numpy as np

from ogpo import OGPOError
from ogpo.data import replacing
from ogpo.data.demoset import DemoSet

REQUIRED_KEYS = ("observations", "actions", "terminals")
EXTRA_KEYS = ("rewards", "successes")
"""Our optional additions; `qpos`, `qvel` and `button_states` are never read (a released data set's `qpos` alone
decompresses to hundreds of MB)."""

# Everything np.load and the lazy member reads raise on a damaged or foreign file.
_UNREADABLE = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def _missing_file_message(path: str) -> str:
    return (
        f"demonstration file not found: expected an OGBench-layout npz at {path}. Write one with "
        f"`ogpo demos --task cube-single --out {path}`, or download one of OGBench's public data sets with "
        f"`ogbench.download_datasets([...])` (they land in ~/.ogbench/data) and pass its path."
    )


def read_ogbench_npz(path: str | os.PathLike) -> DemoSet:
    """Load an OGBench-layout npz (a released OGBench data set or one written by `write_ogbench_npz`).

    Files without `rewards`/`successes` (OGBench's own) load with zero rewards and no successful episodes;
    `DemoSet.source` says so, since trainers that relabel or filter by success must not trust those values.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise OGPOError(f"{path} is a directory; pass the path of an OGBench-layout .npz file inside it.")
    if not os.path.isfile(path):
        raise OGPOError(_missing_file_message(path))

    corrupt = (
        f"{path} is not a readable npz archive (truncated or corrupt, or not an npz file at all). "
        f"Regenerate it with `ogpo demos --task <task> --out {path}` or download it again."
    )
    # The underlying error stays chained for the traceback; its text (e.g. numpy's hint to allow pickles for a
    # foreign file) would only mislead here.
    try:
        archive = np.load(path, allow_pickle=False)
    except _UNREADABLE as exc:
        raise OGPOError(corrupt) from exc
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise OGPOError(
            f"{path} holds a single .npy array, not an npz archive of named arrays; pass an OGBench-layout .npz "
            f"({', '.join(REQUIRED_KEYS)}, ...) such as one written by `ogpo demos --task <task> --out PATH`."
        )

    with archive:
        missing = [key for key in REQUIRED_KEYS if key not in archive.files]
        if missing:
            raise OGPOError(
                f"{path} lacks the required array(s) {', '.join(missing)}; "
                f"it has {', '.join(archive.files) or 'none'}. "
                f"An OGBench-layout file needs {', '.join(REQUIRED_KEYS)}; rewrite it with `write_ogbench_npz` "
                f"or `ogpo demos --task <task> --out {path}`."
            )
        try:
            arrays = {key: archive[key] for key in REQUIRED_KEYS + EXTRA_KEYS if key in archive.files}
        except _UNREADABLE as exc:
            raise OGPOError(corrupt) from exc

    # A 0-d array counts as zero rows, so it is reported as inconsistent rather than crashing len().
    lengths = {key: value.shape[0] if value.ndim else 0 for key, value in arrays.items()}
    num_steps = lengths["observations"]
    if any(length != num_steps for length in lengths.values()):
        raise OGPOError(
            f"{path} has arrays of inconsistent length ({', '.join(f'{k}: {n}' for k, n in lengths.items())}); "
            f"every array must have one row per step. The file is damaged or was assembled by hand: regenerate it."
        )

    terminals = np.asarray(arrays["terminals"], dtype=np.float32) > 0.5
    if num_steps == 0 or not terminals[-1]:
        raise OGPOError(
            f"{path}: `terminals` must be 1 on the last step of every trajectory, including the file's final step "
            f"({num_steps} steps, last terminal {bool(terminals[-1]) if num_steps else 'absent'}); the file looks "
            f"truncated. Regenerate it."
        )
    episode_ends = np.flatnonzero(terminals) + 1
    episode_starts = np.concatenate([[0], episode_ends[:-1]])

    notes = []
    if "rewards" in arrays:
        rewards = arrays["rewards"]
    else:
        rewards = np.zeros(num_steps, dtype=np.float32)
        notes.append("no `rewards` array: rewards set to 0")
    if "successes" in arrays:
        # Any successful step marks the episode, which also accepts files that flag only the success step.
        success = np.maximum.reduceat(np.asarray(arrays["successes"], dtype=np.float32), episode_starts) > 0.5
    else:
        success = np.zeros(len(episode_ends), dtype=bool)
        notes.append("no `successes` array: every episode marked unsuccessful")

    source = f"{path} (OGBench npz" + "".join(f"; {note}" for note in notes) + ")"
    return DemoSet(arrays["observations"], arrays["actions"], rewards, episode_ends, success, source)


def write_ogbench_npz(
    path: str | os.PathLike,
    demos: DemoSet,
    qpos: np.ndarray | None = None,
    qvel: np.ndarray | None = None,
) -> None:
    """Write `demos` to exactly `path` in OGBench's layout plus `rewards` and per-step `successes`.

    `qpos`/`qvel` ([N, ...] simulator states, row-aligned with the steps) are stored when given; `DemoSet` does
    not carry them, and OGBench's loader only reads them when asked to (`add_info=True`). The file appears
    atomically, so an interrupted write never leaves a truncated archive at `path`.
    """
    path = os.fspath(path)
    num_steps = len(demos.observations)
    for name, states in (("qpos", qpos), ("qvel", qvel)):
        if states is not None and len(states) != num_steps:
            raise OGPOError(
                f"cannot write {path}: {name} has {len(states)} rows but the demonstrations have {num_steps} steps; "
                f"pass one {name} row per step (the state each observation was taken in)."
            )

    terminals = np.zeros(num_steps, dtype=np.float32)
    terminals[demos.episode_ends - 1] = 1.0
    lengths = np.diff(np.concatenate([[0], demos.episode_ends]))
    arrays = {
        "observations": demos.observations,
        "actions": demos.actions,
        "terminals": terminals,
        "rewards": demos.rewards,
        "successes": np.repeat(demos.success.astype(np.float32), lengths),
    }
    if qpos is not None:
        arrays["qpos"] = np.asarray(qpos, dtype=np.float32)
    if qvel is not None:
        arrays["qvel"] = np.asarray(qvel, dtype=np.float32)

    with replacing(path) as tmp_path, open(tmp_path, "xb") as f:
        np.savez_compressed(f, **arrays)  # through a file object: np.savez would append ".npz" to a name
