"""Demonstration readers: one module per file format, each returning a `DemoSet`.

`read_demos` picks the reader from what is at the path, so `--demos` takes any supported file or directory, or
a data-set root under which a task's public data sets (`Task.datasets`) are looked up.
"""

from __future__ import annotations

import importlib
import os
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

if TYPE_CHECKING:
    from ogpo.envs.registry import Task

@contextmanager
def replacing(path: str | os.PathLike) -> Iterator[str]:
    """A temporary path beside `path` for a writer to write the whole file to; once written it is fsynced and
    renamed over `path`, and if writing fails it is deleted: a reader never sees half a file, and a file already
    at `path` survives a failed write."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    # The same directory, so os.replace is a rename on one file system; a unique name, so writers don't clash.
    tmp_path = os.path.join(directory, f".{os.path.basename(path)}.{uuid.uuid4().hex}.tmp")
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        if os.path.exists(tmp_path):
            os.unlink(tmp_path)
        raise


READERS = {
    # format: (module under ogpo.data, reader function, description for messages)
    "ogbench": ("ogbench_npz", "read_ogbench_npz", "OGBench npz"),
    "robomimic": ("robomimic_hdf5", "read_robomimic_hdf5", "robomimic hdf5"),
    "minari": ("minari", "read_minari", "Minari data set"),
    "dp_zarr": ("dp_zarr", "read_diffusion_policy_zarr", "diffusion_policy zarr"),
    "lerobot": ("lerobot", "read_lerobot", "LeRobot data set"),
}
SUPPORTED = ("an OGBench .npz, a robomimic .hdf5, a Minari data-set dir (data/main_data.hdf5), a diffusion_policy "
             ".zarr store or a LeRobot dir (meta/info.json)")


def _hdf5_format(path: Path) -> str:
    """robomimic (group `data` with attr `env_args`) or Minari (`episode_<i>` groups), read from the file's top."""
    try:
        import h5py
    except ModuleNotFoundError as exc:
        raise OGPOError(f"reading {path} needs h5py: `pip install h5py`") from exc
    try:
        with h5py.File(path, "r") as file:
            keys = list(file)
            if isinstance(file.get("data"), h5py.Group) and "env_args" in file["data"].attrs:
                return "robomimic"
    except OSError as exc:
        raise OGPOError(f"{path} is not a readable hdf5 file (truncated, corrupt or another format); "
                        f"download it again.") from exc
    if any(key.startswith("episode_") for key in keys):
        return "minari"
    raise OGPOError(
        f"{path} is an hdf5 file in neither robomimic layout (group `data` with attribute `env_args`) nor Minari "
        f"layout (`episode_<i>` groups); its top-level keys are {', '.join(keys) or 'none'}."
    )


def _detect(path: Path) -> str | None:
    """The format of an existing file or directory, or None when it is a directory of none of them."""
    if path.is_file():
        if path.suffix == ".npz":
            return "ogbench"
        if path.suffix in (".hdf5", ".h5"):
            return _hdf5_format(path)
        if path.name.endswith(".zarr.zip"):
            return "dp_zarr"
        raise OGPOError(f"{path}: unknown demonstration format {path.suffix!r}; pass {SUPPORTED}.")
    if (path / "meta" / "info.json").is_file():
        return "lerobot"
    if (path / "data" / "main_data.hdf5").is_file() or (path / "main_data.hdf5").is_file():
        return "minari"
    is_zarr_group = any((path / marker).is_file() for marker in (".zgroup", "zarr.json"))
    if path.suffix == ".zarr" or (is_zarr_group and (path / "data" / "state").is_dir()):
        return "dp_zarr"
    return None


def _image_arguments(path: Path, fmt: str, description: str, images: tuple[str, ...]) -> dict:
    """The reader's own argument for the requested cameras: robomimic `cameras`, the zarr's single `image`, LeRobot
    `image_keys`; formats without camera frames refuse."""
    if not images:
        return {}
    if fmt == "robomimic":
        return {"cameras": images}
    if fmt == "lerobot":
        return {"image_keys": images}
    if fmt == "dp_zarr" and images == ("image",):
        return {"images": True}
    if fmt == "dp_zarr":
        raise OGPOError(f"{path} is a {description}, whose one camera is `data/img`: ask for images=('image',)")
    raise OGPOError(f"{path} is a {description}, which stores no camera frames; image observations need a robomimic "
                    f"image hdf5, a diffusion_policy zarr with data/img or a LeRobot data set with image or video "
                    f"features.")


def _read(path: Path, fmt: str, filter: str | None, images: tuple[str, ...] = ()) -> DemoSet:
    module_name, function, description = READERS[fmt]
    if filter is not None and fmt != "robomimic":
        raise OGPOError(f"{path} is a {description}; filters (mask/<filter>) exist only in robomimic files, "
                        f"so drop the filter {filter!r}.")
    options = _image_arguments(path, fmt, description, tuple(images))
    try:
        reader = getattr(importlib.import_module(f"ogpo.data.{module_name}"), function)
    except ModuleNotFoundError as exc:
        raise OGPOError(f"reading a {description} needs the `{exc.name}` package: `pip install {exc.name}`") from exc
    return reader(path, filter=filter, **options) if fmt == "robomimic" else reader(path, **options)


def _not_found(candidates: list[Path], task: Task | None) -> OGPOError:
    looked = ", ".join(str(c) for c in candidates)
    if task is None:
        return OGPOError(f"demonstrations not found: looked for {looked}. Pass {SUPPORTED}.")
    hint = (f"Task '{task.name}' trains on {task.demo_source}"
            + (f"; its public data set(s): {', '.join(task.datasets)} (paths under a data-set root, which you may "
               f"pass instead of the data set itself)" if task.datasets else "") + ".")
    if task.expert is not None:
        hint += f" Or write local demonstrations with `ogpo demos --task {task.name} --out {task.demo_file}`."
    return OGPOError(f"demonstrations not found: looked for {looked}. {hint}")


def read_demos(path: Path | str, task: Task | None = None, filter: str | None = None,
               images: tuple[str, ...] = ()) -> DemoSet:
    """Read demonstrations from a file, data-set directory, or (with `task`) a root holding `task.datasets`.

    `filter` selects a robomimic `mask/<filter>` split; `images` names cameras to load into `DemoSet.images`
    (robomimic camera names, `("image",)` for diffusion_policy's zarr, LeRobot image or video feature keys). With
    `task`, the episodes are mapped by `task.from_dataset` (where it has one) and checked against the task's
    observation and action sizes, and an image task's cameras are loaded unless `images` names others.
    """
    path = Path(path)
    if not images and task is not None and task.frames is not None:
        images = task.frames.cameras
    roots = [path / dataset for dataset in task.datasets] if task is not None else []
    if not path.exists():
        raise _not_found([path, *roots], task)
    fmt = _detect(path)
    if fmt is None:
        found = [candidate for candidate in roots if candidate.exists()]
        if not found:
            if task is None:
                raise OGPOError(f"{path} is a directory in no known demonstration layout; pass {SUPPORTED}.")
            raise _not_found([path, *roots], task)
        path = found[0]
        fmt = _detect(path)
        if fmt is None:
            raise OGPOError(f"{path} is a directory in no known demonstration layout; pass {SUPPORTED}.")
    demos = _read(path, fmt, filter, images)
    if task is not None:
        if task.from_dataset is not None:
            demos = task.from_dataset(demos)
        demos.check_matches(task.obs_dim, task.act_dim, task.name)
    return demos


def train_valid_split(num_episodes: int, valid_ratio: float = 0.1, seed: int = 0) -> dict[str, list[int]]:
    """robomimic's usual `mask/train` / `mask/valid` split (its `split_train_val_from_hdf5`): int(ratio * E)
    episodes drawn at random (fixed seed) for validation, the rest for training."""
    valid = np.sort(np.random.default_rng(seed).permutation(num_episodes)[: int(valid_ratio * num_episodes)])
    return {"train": sorted(set(range(num_episodes)) - set(valid.tolist())), "valid": valid.tolist()}


def write_demos(path: Path | str, demos: DemoSet) -> Path:
    """Write locally generated demonstrations in the format the file suffix names, so `read_demos` reads them back:
    `.npz` OGBench, `.hdf5` robomimic (environment from `demos.env_meta`, with robomimic's 90/10 `mask/train` and
    `mask/valid`), `.zarr` diffusion_policy, and no suffix a Minari data-set directory (`.../D4RL/kitchen/mixed-v2`;
    only for a `MinariDemoSet`, which keeps the final observations and infos a Minari episode holds)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        from ogpo.data.ogbench_npz import write_ogbench_npz

        write_ogbench_npz(path, demos)
    elif path.suffix == ".hdf5":
        from ogpo.data.robomimic_hdf5 import low_dim_obs_keys, write_robomimic_hdf5

        if demos.env_meta is None:
            raise OGPOError(f"cannot write {path}: a robomimic file needs the environment's env_args (DemoSet.env_meta)")
        robots = demos.env_meta["env_kwargs"]["robots"]
        states = None
        if demos.sim_states is not None:
            states = [demos.sim_states[s:e] for s, e in zip(demos.episode_starts, demos.episode_ends)]
        keys = low_dim_obs_keys(1 if isinstance(robots, str) else len(robots), demos.obs_dim)
        write_robomimic_hdf5(path, demos, demos.env_meta, keys, states, train_valid_split(demos.num_episodes))
    elif path.suffix == ".zarr":
        from ogpo.data.dp_zarr import write_diffusion_policy_zarr

        write_diffusion_policy_zarr(path, demos)
    elif not path.suffix:
        from ogpo.data.minari import MinariDemoSet, write_minari

        if not isinstance(demos, MinariDemoSet):
            raise OGPOError(f"cannot write {path} as a Minari data set: a Minari episode keeps its final observation "
                            f"and infos, which only demonstrations recorded as a MinariDemoSet (the Kitchen expert's) "
                            f"carry; write a .npz, .hdf5 or .zarr file instead")
        write_minari(path, demos.episodes, demos.env_meta or {})
    else:
        raise OGPOError(f"cannot write demonstrations to {path}: use a .npz, .hdf5 or .zarr file name, or a "
                        f"directory name without a suffix for a Minari data set")
    return path


__all__ = ["DemoSet", "read_demos", "write_demos"]
