"""Read LeRobot data sets (e.g. `lerobot/pusht`) from their parquet files, without the `lerobot` package.

LeRobot v3.0 keeps `meta/info.json` (`codebase_version`, `fps`, `features` {name: {dtype, shape}}, ...),
`meta/stats.json`, `meta/episodes/chunk-000/file-000.parquet` and the frames in `data/chunk-XXX/file-YYY.parquet`,
several episodes per file, one row per frame: `observation.state` (a list of floats), `action`,
`episode_index`, `frame_index`, `index` (global frame number), `timestamp` and optionally `next.reward`,
`next.done`, `next.success`. v2.x has the same columns with one file per episode
(`data/chunk-000/episode_000000.parquet`), so both read the same way: every data file, rows sorted by `index`.

Camera features (`image_keys`) come in two kinds, named by their `dtype` in `info.json`'s `features`:

- `image`: a parquet column of structs {`bytes`: the PNG file, `path`: its name}, one frame per row;
- `video`: MP4s beside the data, several episodes per file in v3 (`videos/<key>/chunk-XXX/file-YYY.mp4`, where
  `meta/episodes/chunk-*/file-*.parquet` gives each episode's `videos/<key>/{chunk_index, file_index,
  from_timestamp}`), one per episode in v2.x (`videos/chunk-XXX/<key>/episode_NNNNNN.mp4`). Row r shows the
  frame at the episode's `from_timestamp` (0 in v2.x) + its `timestamp`, at the data set's `fps`; LeRobot encodes
  AV1 by default, which imageio's bundled ffmpeg decodes.

Push-T caveat: `lerobot/pusht`'s `observation.state` is only the 2-D agent position, so it does not match the
5-D Push-T state task (the dimension check reports that); `lerobot/pusht_keypoints` adds the block's keypoints
as `observation.environment_state`, selectable through `obs_keys`.
"""

from __future__ import annotations

import glob
import io
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

SUPPORTED_VERSIONS = ("v2.", "v3.")
BOOKKEEPING_COLUMNS = ("episode_index", "frame_index", "index", "timestamp", "task_index")
CAMERA_DTYPES = ("image", "video")
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
"""Where the videos are when `info.json` has no `video_path` template."""
FRAME_TOLERANCE = 0.1
"""How far (in frames) a row's time may be from the nearest video frame: LeRobot's timestamps are frame/fps."""


def _read_info(path: str) -> dict:
    info_path = os.path.join(path, "meta", "info.json")
    if not os.path.isfile(info_path):
        raise OGPOError(
            f"LeRobot data set not found: expected {info_path}. Download it with "
            f"`huggingface-cli download --repo-type dataset lerobot/pusht --local-dir {path}` and pass that dir."
        )
    try:
        with open(info_path) as f:
            info = json.load(f)
    except ValueError as exc:
        raise OGPOError(f"{info_path} is not valid JSON; download the data set again.") from exc
    version = str(info.get("codebase_version", "unknown"))
    if not version.startswith(SUPPORTED_VERSIONS):
        raise OGPOError(
            f"{path} is a LeRobot {version} data set; only v2.x and v3.x are read. Convert it with LeRobot's "
            f"scripts (lerobot/datasets/v2/convert_dataset_v1_to_v2.py, then "
            f"lerobot/datasets/v30/convert_dataset_v21_to_v30.py) or download the current version from the hub."
        )
    return info


def _column(table: pa.Table, name: str) -> np.ndarray:
    """A column as [rows, width]: list (or nested list) cells are flattened into the row."""
    column = table.column(name).combine_chunks()
    while isinstance(column, (pa.ListArray, pa.LargeListArray, pa.FixedSizeListArray)):
        column = column.flatten()
    values = column.to_numpy(zero_copy_only=False)
    if len(values) % len(table):
        raise OGPOError(f"column `{name}` has cells of different lengths; LeRobot features have a fixed shape.")
    return values.reshape(len(table), -1)


def _camera_kinds(path: str, info: dict, image_keys: tuple[str, ...]) -> dict[str, str]:
    """key -> `image` or `video` for every requested camera feature, refusing keys that are not camera features."""
    features = info.get("features", {})
    cameras = {name: spec.get("dtype") for name, spec in features.items() if spec.get("dtype") in CAMERA_DTYPES}
    unknown = [key for key in image_keys if key not in cameras]
    if unknown:
        have = ", ".join(f"{name} ({kind})" for name, kind in cameras.items()) or "none (a state-only data set)"
        raise OGPOError(f"{path}: {', '.join(unknown)} is not an image or video feature of this data set; its camera "
                        f"features are {have}. Pass image_keys= from those.")
    return {key: cameras[key] for key in image_keys}


def _decode_png_column(table: pa.Table, key: str, root: str) -> np.ndarray:
    """An `image` column as [N, H, W, 3] uint8: each cell's PNG `bytes`, or the file at its `path` (relative to the
    data set) where the bytes were not embedded."""
    from PIL import Image

    column = table.column(key).combine_chunks()
    if not isinstance(column, pa.StructArray) or column.type.get_field_index("bytes") < 0:
        raise OGPOError(f"{root}: column `{key}` is {column.type}, not image structs {{bytes, path}}; the data set's "
                        f"info.json and data files disagree.")
    has_path = column.type.get_field_index("path") >= 0
    paths = column.field("path").to_pylist() if has_path else [None] * len(column)
    frames = []
    for data, name in zip(column.field("bytes").to_pylist(), paths):
        if data is None and name is None:
            raise OGPOError(f"{root}: a `{key}` cell has neither image bytes nor a path; the data set is damaged.")
        with Image.open(io.BytesIO(data) if data is not None else os.path.join(root, name)) as image:
            frames.append(np.asarray(image.convert("RGB")))  # [H, W, 3]
    return _stack_frames(frames, key, root)


def _stack_frames(frames: list[np.ndarray], key: str, root: str) -> np.ndarray:
    """[N, H, W, 3] from per-row frames, refusing frames of different sizes (which np.stack reports obscurely)."""
    sizes = sorted({frame.shape for frame in frames})
    if len(sizes) > 1:
        raise OGPOError(f"{root}: `{key}` has frames of different sizes {sizes[:3]}; a feature has one shape.")
    return np.stack(frames)


def _v3_video_files(root: str, info: dict, key: str, episodes: np.ndarray) -> dict[int, tuple[str, float]]:
    """episode -> (video file, from_timestamp) from v3's `meta/episodes` parquet files."""
    columns = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
    files = sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))
    tables = [pq.read_table(f) for f in files]
    if not tables or any(c not in t.column_names for t in tables for c in ["episode_index", *columns]):
        raise OGPOError(f"{root}: reading video `{key}` needs meta/episodes/chunk-*/file-*.parquet with columns "
                        f"episode_index, {', '.join(columns)}; the download is incomplete (fetch meta/ again).")
    meta = pa.concat_tables([t.select(["episode_index", *columns]) for t in tables]).to_pydict()
    template = info.get("video_path") or V3_VIDEO_PATH
    by_episode = {
        int(episode): (template.format(video_key=key, chunk_index=int(chunk), file_index=int(file)), float(start))
        for episode, chunk, file, start in zip(meta["episode_index"], *(meta[c] for c in columns))
    }
    missing = sorted(set(episodes.tolist()) - set(by_episode))
    if missing:
        raise OGPOError(f"{root}: meta/episodes has no video entry for episode(s) {missing[:5]}; the data set's "
                        f"metadata is incomplete.")
    return by_episode


def _v2_video_files(info: dict, key: str, episodes: np.ndarray) -> dict[int, tuple[str, float]]:
    """episode -> (video file, 0.0): v2.x keeps one video per episode, starting at the episode's first frame."""
    template, chunk = info.get("video_path") or V2_VIDEO_PATH, int(info.get("chunks_size", 1000))
    return {int(e): (template.format(episode_chunk=int(e) // chunk, video_key=key, episode_index=int(e)), 0.0)
            for e in np.unique(episodes)}


def _decode_video(path: str, wanted: np.ndarray) -> dict[int, np.ndarray]:
    """Frame number -> [H, W, 3] uint8 for the `wanted` frame numbers of an MP4, decoding up to the last of them."""
    import imageio.v2 as imageio

    if not os.path.isfile(path):
        raise OGPOError(f"video not found: {path}. Download the data set with its videos/ directory.")
    wanted_set, last, frames, decoded = set(wanted.tolist()), int(wanted.max()), {}, 0
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        for frame in reader.iter_data():
            if decoded in wanted_set:
                frames[decoded] = frame
            decoded += 1
            if decoded > last:
                break
    finally:
        reader.close()
    if len(frames) < len(wanted_set):
        raise OGPOError(f"{path} has {decoded} frames, but the data rows need frame {last}; the video is "
                        f"truncated or belongs to another version of the data set.")
    return frames


def _video_column(root: str, info: dict, key: str, episode: np.ndarray, timestamp: np.ndarray) -> np.ndarray:
    """A `video` feature as [N, H, W, 3] uint8 aligned with the (sorted) data rows: row r is the frame at its
    episode's offset in the video file + its `timestamp`. Each video file is decoded once."""
    locate = (_v3_video_files(root, info, key, episode) if str(info["codebase_version"]).startswith("v3.")
              else _v2_video_files(info, key, episode))
    files = np.array([locate[int(e)][0] for e in episode])  # [N]
    times = np.array([locate[int(e)][1] for e in episode]) + timestamp.astype(np.float64)  # [N] seconds
    position = times * float(info["fps"])
    number = np.rint(position).astype(np.int64)  # [N] frame in its file
    off = np.abs(position - number) > FRAME_TOLERANCE
    if off.any():
        row = int(np.flatnonzero(off)[0])
        raise OGPOError(f"{root}: row {row} of `{key}` is at {times[row]:.4f} s in {files[row]}, between frames at "
                        f"{info['fps']} fps; the timestamps or the fps in info.json are wrong.")
    frames = [None] * len(files)
    for name in np.unique(files):
        rows = np.flatnonzero(files == name)
        decoded = _decode_video(os.path.join(root, name), number[rows])
        for row in rows:
            frames[row] = decoded[number[row]]
    return _stack_frames(frames, key, root)


def read_lerobot(path: str | os.PathLike, obs_keys: tuple[str, ...] = ("observation.state",),
                 image_keys: tuple[str, ...] = ()) -> DemoSet:
    """Load a LeRobot v3.x (or v2.x) data set dir; observations concatenate the `obs_keys` columns in order.

    Rewards come from `next.reward` (0 when absent), success[e] from any `next.success` in the episode (True
    when absent: LeRobot data sets are recorded demonstrations). `env_meta` is `meta/info.json`. `image_keys`
    (e.g. ("observation.image",)) are camera features read into `images[key]`, one frame per row; none by
    default, since decoding every frame is slow.
    """
    path = os.fspath(path)
    info = _read_info(path)
    cameras = _camera_kinds(path, info, image_keys)
    files = sorted(glob.glob(os.path.join(path, "data", "*", "*.parquet")))
    if not files:
        raise OGPOError(f"{path} has meta/info.json but no data/chunk-*/*.parquet files; the download is incomplete.")
    camera_columns = [key for key, kind in cameras.items() if kind == "image"]
    if "video" in cameras.values():
        camera_columns.append("timestamp")  # where each row's frame is in its video
    wanted = [*obs_keys, "action", "episode_index", "index", "next.reward", "next.success", *camera_columns]
    try:
        tables = [pq.read_table(f, columns=[c for c in wanted if c in pq.read_schema(f).names]) for f in files]
        table = pa.concat_tables(tables)
    except (OSError, pa.ArrowException) as exc:
        raise OGPOError(f"{path}: a data parquet file is unreadable or the files disagree on columns "
                        f"({exc}); download the data set again.") from exc
    if len(table) == 0:
        raise OGPOError(f"{path}: the data parquet files hold no frames; the download is incomplete.")
    missing = [c for c in (*obs_keys, "action", "episode_index", "index", *camera_columns)
               if c not in table.column_names]
    if missing:
        features = [name for name in info.get("features", {}) if name not in BOOKKEEPING_COLUMNS]
        raise OGPOError(
            f"{path}: the data files lack column(s) {', '.join(missing)}; its features are {', '.join(features)}. "
            f"Pass obs_keys= a tuple of those (e.g. ('observation.state', 'observation.environment_state'))."
        )

    table = table.take(pa.array(np.argsort(_column(table, "index")[:, 0], kind="stable")))
    episode = _column(table, "episode_index")[:, 0]  # [N]
    ends = np.append(np.flatnonzero(np.diff(episode) != 0) + 1, len(episode))  # [E]
    if len(np.unique(episode)) != len(ends):
        raise OGPOError(f"{path}: frames of one episode are not contiguous in `index`; the data set is damaged.")
    starts = np.concatenate([[0], ends[:-1]])
    observations = np.concatenate([_column(table, key) for key in obs_keys], axis=1)  # [N, O]
    if "next.reward" in table.column_names:
        rewards = _column(table, "next.reward")[:, 0]
    else:
        rewards = np.zeros(len(table), dtype=np.float32)
    if "next.success" in table.column_names:
        success = np.maximum.reduceat(_column(table, "next.success")[:, 0].astype(bool), starts)
    else:
        success = np.ones(len(ends), dtype=bool)
    images = {
        key: (_decode_png_column(table, key, path) if kind == "image"
              else _video_column(path, info, key, episode, _column(table, "timestamp")[:, 0]))
        for key, kind in cameras.items()
    }
    source = (f"{path} (LeRobot {info['codebase_version']}, obs {' + '.join(obs_keys)}"
              + (f", images {', '.join(image_keys)}" if image_keys else "") + ")")
    return DemoSet(observations, _column(table, "action"), rewards, ends, success, source, info,
                   images=images or None)
