"""Checkpoints as safetensors plus JSON, written atomically.

A checkpoint is a directory `checkpoints/<name>/` holding one `<group>.safetensors` per state group and
`meta.json` (config, normalisation stats, env metadata, counters, and the non-tensor skeleton of each group).
It is first written under a temporary name and renamed into place; the `latest` pointer file is replaced
last, so a crash at any moment leaves the previous checkpoint usable.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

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


def write_json_atomic(path: Path, data: Any) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def save_checkpoint(root: Path, name: str, groups: dict[str, Any], meta: dict, keep: int = 0) -> Path:
    """Write groups (nested states with tensors) and meta to `root/name`, point `root/latest` at it."""
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".tmp-{name}-"))
    skeletons = {}
    for group, state in groups.items():
        tensors: dict[str, Tensor] = {}
        skeletons[group] = flatten_state(state, tensors)
        save_file(tensors, tmp / f"{group}.safetensors")
    write_json_atomic(tmp / "meta.json", {**meta, "state_skeletons": skeletons})
    final = root / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    (root / "latest.tmp").write_text(name)
    os.replace(root / "latest.tmp", root / "latest")
    if keep > 0:
        _prune(root, keep, protect=name)
    return final


def _prune(root: Path, keep: int, protect: str) -> None:
    numbered = sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
    for old in numbered[:-keep]:
        if old.name != protect:
            shutil.rmtree(old, ignore_errors=True)


def resolve_checkpoint(path: Path | str) -> Path:
    """Accept a checkpoint dir, a `checkpoints/` dir or a run dir; return the checkpoint dir."""
    path = Path(path)
    if not path.exists():
        raise OGPOError(f"checkpoint {path} does not exist; pass a run directory or a checkpoints/<name> directory")
    for candidate in (path, path / "checkpoints"):
        if (candidate / "meta.json").exists():
            return candidate
        if (candidate / "latest").exists():
            return candidate / (candidate / "latest").read_text().strip()
    raise OGPOError(f"{path} holds no checkpoint (no meta.json and no checkpoints/latest); has the run saved one yet?")


def load_checkpoint(path: Path | str, groups: tuple[str, ...] | None = None) -> tuple[dict, dict[str, Any]]:
    """Return (meta, {group: state}) of a checkpoint; `groups` limits what is read."""
    ckpt = resolve_checkpoint(path)
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
        skeletons = meta.pop("state_skeletons")
        wanted = groups if groups is not None else tuple(skeletons)
        states = {g: unflatten_state(skeletons[g], load_file(ckpt / f"{g}.safetensors")) for g in wanted}
    except (json.JSONDecodeError, KeyError, FileNotFoundError, SafetensorError, OSError) as err:
        raise OGPOError(f"checkpoint {ckpt} is corrupt or incomplete ({type(err).__name__}: {err}); "
                        "use an earlier checkpoint of the run or re-run the phase that wrote it") from err
    return meta, states
