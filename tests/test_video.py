"""Rollout videos: every simulator suite renders headless, `ogpo eval --video` writes playable MP4s named by outcome
and length, fine-tuning films its evaluations into the run directory and TensorBoard, and a machine without any
offscreen OpenGL gets a clear error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest

import ogpo
from ogpo import OGPOError
from ogpo import video as video_module
from ogpo.envs.registry import RENDER_SIZE, get_task

RENDER_SCRIPT = """
import json, sys
import numpy as np
from ogpo.envs.registry import get_task
from ogpo.envs.vector import VecEnv
from ogpo.video import prepare_rendering
out = {}
for name in sys.argv[1:]:
    task = get_task(name)
    prepare_rendering(task)
    vec = VecEnv(task, 1, seed=0, workers=0, render=True)
    vec.film_episodes = 1
    vec.start(1)
    low, high = (np.broadcast_to(b, (task.act_dim,)) for b in (task.action_low, task.action_high))
    vec.step_chunk(np.random.default_rng(0).uniform(low, high, (1, 3, task.act_dim)).astype(np.float32))
    frames = np.stack(vec._frames[0])
    out[name] = [list(frames.shape), str(frames.dtype), float(frames.std()), float(np.abs(frames[-1] - frames[0]).mean())]
    vec.close()
print("RESULT" + json.dumps(out))
"""


def test_every_simulator_suite_renders_headless():
    # A fresh process without MUJOCO_GL or a display: the backend is probed (egl, then osmesa) before MuJoCo loads.
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    tasks = ["toy-pointmaze", "pusht", "cube-single", "lift", "kitchen-complete", "door"]
    proc = subprocess.run([sys.executable, "-c", RENDER_SCRIPT, *tasks], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.split("RESULT")[-1])
    for name in tasks:
        shape, dtype, spread, _ = result[name]
        assert shape == [4, RENDER_SIZE, RENDER_SIZE, 3] and dtype == "uint8" and spread > 5, (name, result[name])
    assert result["toy-pointmaze"][3] > 0 and result["pusht"][3] > 0  # the frames follow the episode


def test_no_offscreen_backend_is_a_clear_error(monkeypatch):
    for var in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)  # as in a fresh process
    failed = subprocess.CompletedProcess([], 1, "", "RuntimeError: cannot load libEGL.so")
    monkeypatch.setattr(video_module.subprocess, "run", lambda *a, **k: failed)
    with pytest.raises(OGPOError, match=r"no offscreen OpenGL.*egl: RuntimeError: cannot load libEGL.so.*libosmesa6"):
        video_module.select_gl_backend()
    with pytest.raises(OGPOError, match="cannot render"):
        video_module.prepare_rendering(get_task("toy-bimodal"))


def test_ogpo_eval_writes_mp4s_named_by_outcome_and_length(tmp_path):
    from test_pipeline import POINTMAZE_SMALL

    bc = ogpo.pretrain("toy-pointmaze", tmp_path / "bc", overrides={**POINTMAZE_SMALL, "pretrain.num_demos": 20},
                       progress=False)
    proc = subprocess.run([sys.executable, "-m", "ogpo.cli", "eval", "--checkpoint", bc["run_dir"], "--episodes", "6",
                           "--envs", "3", "--video", str(tmp_path / "videos"), "--video-episodes", "4"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    files = sorted(Path(p).name for p in out["videos"])
    assert [f[:5] for f in files] == ["ep000", "ep001", "ep002", "ep003"] and out["episodes"] == 6
    for name in files:
        outcome, steps = name.removesuffix("steps.mp4").split("_")[1:]
        assert outcome in ("success", "failure")
        frames = np.stack(imageio.mimread(tmp_path / "videos" / name, memtest=False))
        assert frames.shape[1:] == (RENDER_SIZE, RENDER_SIZE, 3) and len(frames) == int(steps) + 1  # reset + each step


def test_finetuning_films_its_evaluations_into_the_run_and_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

    from test_pipeline import POINTMAZE_SMALL

    small = {**POINTMAZE_SMALL, "pretrain.num_demos": 20}
    bc = ogpo.pretrain("toy-pointmaze", tmp_path / "bc", overrides=small, progress=False)
    ogpo.finetune(bc["run_dir"], tmp_path / "run", progress=False,
                  overrides={**small, "train.env_steps": 800, "train.video_every": 800, "train.video_episodes": 2})
    filmed = sorted(p.name for p in (tmp_path / "run" / "videos").iterdir())
    assert filmed == ["0", str(max(int(n) for n in filmed))] and int(filmed[1]) >= 800
    assert all(len(list((tmp_path / "run" / "videos" / step).glob("ep00[01]_*.mp4"))) == 2 for step in filmed)
    events = EventAccumulator(str(tmp_path / "run"), size_guidance={IMAGES: 0}).Reload()
    clips = events.Images("video/eval")
    assert [c.step for c in clips] == [int(s) for s in filmed]
    assert clips[0].encoded_image_string[:6] == b"GIF89a" and (clips[0].width, clips[0].height) == (RENDER_SIZE,) * 2
