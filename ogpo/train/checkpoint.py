"""Checkpoints as safetensors plus JSON, written atomically and verified on read.

A checkpoint is a directory `checkpoints/<name>/` holding one `<group>.safetensors` per state group and
`meta.json` (config, normalisation stats, env metadata, counters, the non-tensor skeleton of each group, and
the SHA-256 and size of every group file). Writing follows SQLite's and etcd's order: the files are written
under a temporary directory and fsynced, the directory is renamed into place and its parent fsynced, and only
then is the `latest` pointer replaced (and fsynced). A crash or a full disk at any moment leaves the previous
checkpoint and `latest` intact; a failed write removes its temporary directory.

Reading verifies the checksums of the groups it reads. A run directory resolves to its newest intact
checkpoint: `latest` first, then the numbered checkpoints newest first, each damaged one reported with why
(`find_checkpoint`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from ogpo import OGPOError


def flatten_state(obj: Any, tensors: dict[str, Tensor], prefix: str = "") -> Any:
    """Move every tensor of a nested state (dicts with any keys, lists) into `tensors`; return a JSON skeleton."""
    if isinstance(obj, Tensor):
        tensors[prefix] = obj.detach().cpu().contiguous()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {"__items__": [[k, flatten_state(v, tensors, f"{prefix}/{k}")] for k, v in obj.items()]}
    if isinstance(obj, (list, tuple)):
        return [flatten_state(v, tensors, f"{prefix}/{i}") for i, v in enumerate(obj)]
    return obj


def unflatten_state(skeleton: Any, tensors: dict[str, Tensor]) -> Any:
    if isinstance(skeleton, dict) and "__tensor__" in skeleton:
        return tensors[skeleton["__tensor__"]]
    if isinstance(skeleton, dict) and "__items__" in skeleton:
        return {k: unflatten_state(v, tensors) for k, v in skeleton["__items__"]}
    if isinstance(skeleton, list):
        return [unflatten_state(v, tensors) for v in skeleton]
    return skeleton


def fsync_path(path: Path) -> None:
    """fsync a file or a directory (a directory's entry list: renames and new files in it)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json_atomic(path: Path, data: Any, durable: bool = False) -> None:
    """Write JSON under a temporary name and rename it into place; `durable` also fsyncs file and directory."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if durable:
        fsync_path(path.parent)


def file_digest(path: Path) -> dict[str, Any]:
    """SHA-256 and size of a file, as checkpoints record them."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"sha256": digest.hexdigest(), "bytes": path.stat().st_size}


def _write_group(path: Path, tensors: dict[str, Tensor]) -> None:
    """Write one group file: the seam tests replace to simulate a full disk, or a kill between two files."""
    save_file(tensors, path)


def save_checkpoint(root: Path, name: str, groups: dict[str, Any], meta: dict, keep: int = 0) -> Path:
    """Write groups (nested states with tensors) and meta to `root/name`, point `root/latest` at it.

    On any error (a full disk: ENOSPC, EDQUOT) the partial write is removed and the previous checkpoint and
    `latest` are left as they were; the error is raised as an OGPOError naming the cause."""
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):  # a write a killed process left half done (one writer per run)
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".tmp-{name}-"))
    try:
        skeletons, files = {}, {}
        for group, state in groups.items():
            tensors: dict[str, Tensor] = {}
            skeletons[group] = flatten_state(state, tensors)
            _write_group(tmp / f"{group}.safetensors", tensors)
            fsync_path(tmp / f"{group}.safetensors")
            files[f"{group}.safetensors"] = file_digest(tmp / f"{group}.safetensors")
        write_json_atomic(tmp / "meta.json", {**meta, "state_skeletons": skeletons, "files": files}, durable=True)
        final = root / name
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        fsync_path(root)
        replace_text_durably(root / "latest", name)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise OGPOError(f"writing checkpoint {root / name} failed ({err.strerror or err}); the previous checkpoint "
                        f"and `latest` are intact. Free space under {root} (or point --run-dir elsewhere), then "
                        f"resume the run") from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep > 0:
        _prune(root, keep, protect=name)
    return final


def replace_text_durably(path: Path, text: str) -> None:
    """Replace a small text file (the `latest` pointer) atomically and durably."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def _prune(root: Path, keep: int, protect: str) -> None:
    numbered = sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
    for old in numbered[:-keep]:
        if old.name != protect:
            shutil.rmtree(old, ignore_errors=True)


def verify_checkpoint(ckpt: Path, groups: tuple[str, ...] | None = None) -> str | None:
    """Why checkpoint directory `ckpt` cannot be used (None if intact): meta.json unreadable, or a group file
    missing or not matching its recorded size and SHA-256. Checkpoints written before checksums existed are
    checked for readability only."""
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        return f"meta.json is unreadable ({type(err).__name__}: {err})"
    if "state_skeletons" not in meta:
        return "meta.json lacks state_skeletons (an incomplete write)"
    wanted = groups if groups is not None else tuple(meta["state_skeletons"])
    for group in wanted:
        file = ckpt / f"{group}.safetensors"
        if not file.exists():
            return f"{file.name} is missing"
        recorded = meta.get("files", {}).get(file.name)
        if recorded is not None and file_digest(file) != recorded:
            return f"{file.name} does not match its recorded checksum (size {file.stat().st_size}, recorded {recorded['bytes']})"
    return None


@dataclass
class Resolved:
    path: Path
    """The checkpoint directory to read."""
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    """Newer checkpoints of the run that were damaged, with why."""


def find_checkpoint(path: Path | str, name: str | None = None, groups: tuple[str, ...] | None = None) -> Resolved:
    """The checkpoint to read from a checkpoint dir, a `checkpoints/` dir or a run dir. In a run, `name` picks one
    (e.g. "40000"); otherwise `latest`, falling back to the newest intact numbered checkpoint."""
    path = Path(path)
    if not path.exists():
        raise OGPOError(f"checkpoint {path} does not exist; pass a run directory or a checkpoints/<name> directory")
    if (path / "meta.json").exists() and name is None:
        return Resolved(path)
    root = path if path.name == "checkpoints" or (path / "latest").exists() else path / "checkpoints"
    if not root.is_dir():
        raise OGPOError(f"{path} holds no checkpoint (no meta.json and no checkpoints/latest); has the run saved one yet?")
    available = sorted((p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")),
                       key=lambda p: (not p.name.isdigit(), -int(p.name) if p.name.isdigit() else 0, p.name))
    if name is not None:
        chosen = root / name
        if not chosen.is_dir():
            raise OGPOError(f"{root} has no checkpoint {name!r}; it has {', '.join(p.name for p in available) or 'none'}")
        problem = verify_checkpoint(chosen, groups)
        if problem:
            raise OGPOError(f"checkpoint {chosen} is damaged: {problem}; choose another with --checkpoint "
                            f"({', '.join(p.name for p in available)})")
        return Resolved(chosen)
    latest = (root / "latest").read_text().strip() if (root / "latest").exists() else None
    order = ([root / latest] if latest and (root / latest).is_dir() else []) + [p for p in available if p.name != latest]
    skipped = [] if latest is None or (root / latest).is_dir() else [(root / latest, "`latest` names a missing checkpoint")]
    for candidate in order:
        problem = verify_checkpoint(candidate, groups)
        if problem is None:
            return Resolved(candidate, skipped)
        skipped.append((candidate, problem))
    reasons = "; ".join(f"{p.name}: {why}" for p, why in skipped)
    raise OGPOError(f"{path} has no intact checkpoint ({reasons}); re-run the phase that wrote it")


def report_skipped(resolved: Resolved, doing: str) -> None:
    """Name on stderr each newer checkpoint `resolved` skipped as damaged, and the one `doing` (e.g. "using") instead."""
    for skipped, why in resolved.skipped:
        print(f"ogpo: skipping damaged checkpoint {skipped}: {why}; {doing} {resolved.path.name}", file=sys.stderr)


def load_intact(path: Path | str, groups_of: Callable[[dict], tuple[str, ...]]) -> tuple[dict, dict[str, Any]]:
    """(meta, states) of the newest checkpoint of `path` whose metadata and groups `groups_of(meta)` are intact, for
    the readers of a run (eval, export, load_policy); damaged newer ones are named on stderr, and
    `meta["checkpoint_path"]` is the checkpoint read."""
    meta, _ = load_checkpoint(path, groups=())
    groups = groups_of(meta)
    resolved = find_checkpoint(path, groups=groups)
    report_skipped(resolved, "using")
    meta, states = load_checkpoint(path, groups, resolved=resolved)
    meta["checkpoint_path"] = str(resolved.path)
    return meta, states


def resolve_checkpoint(path: Path | str) -> Path:
    """Accept a checkpoint dir, a `checkpoints/` dir or a run dir; return the newest intact checkpoint dir."""
    return find_checkpoint(path).path


def group_sha256(path: Path | str, group: str) -> str | None:
    """The SHA-256 that the checkpoint `path` resolves to records for its `group` file (None for a checkpoint
    written before checksums existed): what makes two runs' starts comparable without their files."""
    ckpt = find_checkpoint(path, groups=(group,)).path
    return json.loads((ckpt / "meta.json").read_text()).get("files", {}).get(f"{group}.safetensors", {}).get("sha256")


def load_checkpoint(path: Path | str, groups: tuple[str, ...] | None = None,
                    resolved: Resolved | None = None) -> tuple[dict, dict[str, Any]]:
    """Return (meta, {group: state}) of a checkpoint; `groups` limits what is read (and verified)."""
    ckpt = (resolved or find_checkpoint(path, groups=groups)).path
    problem = verify_checkpoint(ckpt, groups)
    try:
        if problem:
            raise OGPOError(problem)
        meta = json.loads((ckpt / "meta.json").read_text())
        skeletons = meta.pop("state_skeletons")
        meta.pop("files", None)
        wanted = groups if groups is not None else tuple(skeletons)
        states = {g: unflatten_state(skeletons[g], load_file(ckpt / f"{g}.safetensors")) for g in wanted}
    except (OGPOError, json.JSONDecodeError, KeyError, FileNotFoundError, SafetensorError, OSError) as err:
        raise OGPOError(f"checkpoint {ckpt} is corrupt or incomplete ({err}); pick an earlier one with "
                        f"`--resume RUN --checkpoint N` or re-run the phase that wrote it") from err
    return meta, states
