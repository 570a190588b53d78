"""Image tasks: frames through VecEnv, demonstrations and the replay buffer; visuomotor actor and critic
(own encoder, or the privileged full state); and toy-pointmaze-image from demos to fine-tuning and evaluation."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from ogpo import OGPOError
from ogpo.algos import make_algorithm
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.data import read_demos
from ogpo.data.demoset import DemoSet
from ogpo.deploy import load_policy
from ogpo.envs.frames import StackedFrames, demo_frames, image_env
from ogpo.envs.registry import FrameSpec, get_task
from ogpo.envs.toy import POINTMAZE_IMAGE_SIZE, PointMazeEnv
from ogpo.envs.vector import VecEnv
from ogpo.pipeline import generate_demos
from ogpo.policies import task_policy
from ogpo.train.checkpoint import load_checkpoint
from ogpo.train.online import finetune
from ogpo.train.pretrain import pretrain

TASK = "toy-pointmaze-image"
TINY = {"policy.hidden_dim": 32, "policy.num_layers": 2, "policy.denoising_steps": 3, "policy.image_embed_dim": 8,
        "critic.hidden_dim": 32, "critic.num_layers": 2, "critic.num_critics": 2}


def drawn(position: np.ndarray) -> np.ndarray:
    env = PointMazeEnv()
    env.pos = np.asarray(position, dtype=np.float64)
    return env.draw(POINTMAZE_IMAGE_SIZE)


def test_vecenv_returns_the_frames_of_every_observation():
    envs = VecEnv(get_task(TASK), 3, seed=0)
    envs.start()
    assert envs.frames.shape == (3, 1, POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3)
    for i in range(3):
        np.testing.assert_array_equal(envs.frames[i, 0], drawn(envs.obs[i, :2]))
    before = envs.frames.copy()
    chunk = envs.step_chunk(np.tile([1.0, 0.3], (3, 4, 1)).astype(np.float32))
    np.testing.assert_array_equal(chunk.images[0], before)  # a step's frame is the one of the state it acted in
    for j in range(4):
        for i in range(3):
            np.testing.assert_array_equal(chunk.next_images[j, i, 0], drawn(chunk.next_obs[j, i, :2]))
    np.testing.assert_array_equal(chunk.images[1:], chunk.next_images[:-1])
    np.testing.assert_array_equal(envs.frames, chunk.next_images[-1])


def test_frames_that_do_not_match_the_task_are_a_clear_error():
    task = replace(get_task(TASK), frames=FrameSpec(("image",), 16))
    with pytest.raises(OGPOError, match=r"observes uint8 frames of shape \(1, 16, 16, 3\).*returned uint8 \(1, 32, 32, 3\)"):
        VecEnv(task, 1, seed=0).start()


def test_demo_frames_stack_the_last_states_as_the_env_does():
    spec = FrameSpec(("image",), POINTMAZE_IMAGE_SIZE, stack=3)
    env = StackedFrames(image_env(PointMazeEnv(), lambda e: e.unwrapped.draw(POINTMAZE_IMAGE_SIZE)[None]), 3)
    observations, per_step, stacked, ends = [], [], [], []
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        for _ in range(4 + episode):
            observations.append(obs)
            per_step.append(env.unwrapped.draw(POINTMAZE_IMAGE_SIZE))
            stacked.append(env.observation_frames())
            obs, *_ = env.step(np.array([0.5, 1.0]))
        ends.append(len(observations))
    demos = DemoSet(np.array(observations), np.zeros((len(observations), 2)), np.zeros(len(observations)),
                    np.array(ends), np.array([False, False]), images={"image": np.array(per_step)})
    frames = demo_frames(demos, spec)
    assert frames.shape == (9, 3, POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3)
    np.testing.assert_array_equal(frames, np.array(stacked))
    with pytest.raises(OGPOError, match="hold no frames of camera\\(s\\) agentview"):
        demo_frames(demos, FrameSpec(("agentview",), POINTMAZE_IMAGE_SIZE))


def image_algo(critic_obs: str, algo: str = "ogpo+"):
    cfg = build_config("cpu", task=TASK, algo=algo, overrides={**TINY, "critic.obs": critic_obs})
    torch.manual_seed(0)
    return make_algorithm(task_policy(get_task(TASK), cfg.policy), cfg)


def test_the_actor_sees_frames_and_proprioception_and_a_privileged_critic_the_full_state():
    obs = torch.randn(5, 4)
    frames = torch.randint(0, 256, (5, 1, POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3), dtype=torch.uint8)
    privileged = image_algo("full_state")
    assert privileged.critic.encoder is None and privileged.policy.encoder is not None
    assert not privileged.critic.reads_frames  # so TD does not random-shift frames for it

    def act(o, f):
        return privileged.policy.sample(o, "sde", torch.Generator().manual_seed(3), frames=f)

    goal_moved = obs.clone()
    goal_moved[:, 2:] += 1.0  # the goal offset is privileged state: the actor never reads it
    torch.testing.assert_close(act(goal_moved, frames), act(obs, frames))
    moved = obs.clone()
    moved[:, :2] += 1.0
    assert not torch.allclose(act(moved, frames), act(obs, frames))
    assert not torch.allclose(act(obs, frames.flip(2)), act(obs, frames))
    chunks = torch.rand(5, privileged.policy.chunk_dim) * 2 - 1
    q = privileged.critic(obs, chunks, frames)  # [M, 5]
    assert not torch.allclose(privileged.critic(goal_moved, chunks, frames), q)  # ... which the critic reads
    torch.testing.assert_close(privileged.critic(obs, chunks, frames.flip(2)), q)  # and not the frames

    own = image_algo("image")
    assert own.critic.encoder is not None and own.critic.reads_frames
    assert {id(p) for p in own.critic.encoder.parameters()}.isdisjoint(id(p) for p in own.policy.parameters())
    q = own.critic(obs, chunks, frames)
    torch.testing.assert_close(own.critic(goal_moved, chunks, frames), q)
    assert not torch.allclose(own.critic(obs, chunks, frames.flip(2)), q)


def test_a_shared_critic_reads_the_actors_encoder_which_td_does_not_train():
    algo = image_algo("shared")
    assert algo.critic.encoder is None and algo.critic_target.encoder is None
    assert algo.critic.reads_frames and algo.critic_target.reads_frames
    encoder_params = {id(p) for p in algo.policy.encoder.parameters()}
    assert encoder_params.isdisjoint(id(p) for p in algo.critic.parameters())  # not in the critics' optimiser
    assert not any(key.startswith("encoder") for key in algo.critic.state_dict())
    obs = torch.randn(6, 4)
    frames = torch.randint(0, 256, (6, 1, POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3), dtype=torch.uint8)
    chunks = torch.rand(6, algo.policy.chunk_dim) * 2 - 1
    algo.critic(obs, chunks, frames).sum().backward()
    assert all(p.grad is None for p in algo.policy.encoder.parameters())
    assert any(p.grad is not None for p in algo.critic.parameters())
    before, online = algo.critic_target(obs, chunks, frames), algo.critic(obs, chunks, frames).detach()
    with torch.no_grad():  # the target critic reads the EMA actor's encoder, the online critic the online one's
        for p in algo.policy_target.encoder.parameters():
            p.add_(0.1)
    assert not torch.allclose(algo.critic_target(obs, chunks, frames), before)
    torch.testing.assert_close(algo.critic(obs, chunks, frames).detach(), online)


def test_methods_that_read_states_only_refuse_an_image_task():
    with pytest.raises(OGPOError, match="learns from state vectors only.*ogpo, ogpo\\+ or ogpo\\+ca"):
        image_algo("image", algo="qc")


def test_toy_pointmaze_from_stacked_pixels_demos_to_clip_bc_to_ogpo_plus_to_eval(tmp_path, capsys):
    task = get_task(TASK)
    generate_demos(TASK, 20, 0, tmp_path)
    demos = read_demos(tmp_path / task.demo_file, task)  # a diffusion_policy image zarr, frames in data/img
    assert demos.images["image"].shape == (len(demos.observations), POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3)
    cfg = build_config("cpu", task=TASK, algo="ogpo+", overrides={
        **TINY, "pretrain.max_steps": 40, "pretrain.eval_every": 40, "pretrain.eval_episodes": 4, "train.eval_envs": 4,
        "train.num_envs": 4, "train.env_steps": 300, "train.warmup_env_steps": 100, "train.eval_every": 300,
        "train.eval_episodes": 4, "train.checkpoint_every": 300, "train.utd": 0.25, "actor.num_states": 8,
        "actor.group_size": 4, "actor.act_best_of_n": 2, "critic.batch_size": 16, "actor.bc_batch_size": 8,
        "actor.success_min_steps": 1, "policy.frame_stack": 2})  # each observation: the last 2 states' frames
    pretrain(cfg, tmp_path / "bc", demos, progress=False)
    _, bc = load_checkpoint(tmp_path / "bc", groups=("policy",))
    assert any(key.startswith("encoder.image.") for key in bc["policy"])  # the encoder is cloned with the policy
    result = finetune(cfg, tmp_path / "ft", tmp_path / "bc", progress=False)
    assert result["env_steps"] >= 300 and result["updates"] > 0
    meta, states = load_checkpoint(tmp_path / "ft", groups=("policy", "critic", "buffer"))
    assert meta["task"]["name"] == TASK
    frames = states["buffer"]["frames"]
    assert frames.dtype == torch.uint8 and frames.shape[2:] == (2, POINTMAZE_IMAGE_SIZE, POINTMAZE_IMAGE_SIZE, 3)
    assert meta["task"]["frame_stack"] == 2  # so `ogpo eval` below rebuilds the stacked observation
    moved = [key for key in bc["policy"] if key.startswith("encoder.")
             and not torch.equal(bc["policy"][key], states["policy"][key])]
    assert moved  # fine-tuning trains the actor's encoder (PPO and cloning losses reach it)
    assert any(key.startswith("encoder.image.") for key in states["critic"])  # and the critics have their own
    rows = [json.loads(line) for line in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["critic/loss"]) for r in rows if "critic/loss" in r)
    assert main(["eval", "--checkpoint", str(tmp_path / "ft"), "--episodes", "4", "--envs", "2"]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["task"] == TASK and evaluated["episodes"] == 4
    policy = load_policy(tmp_path / "ft")  # in your own loop: the state and the env's stacked frames
    env = StackedFrames(task.make_env(), 2)
    obs, _ = env.reset(seed=0)
    action = policy.step(obs, env.observation_frames())
    assert action.shape == (2,) and np.isfinite(action).all()
    with pytest.raises(OGPOError, match="observes camera frames"):
        policy.act(obs)


FRAMES_SCRIPT = """
import json, sys
import numpy as np
from ogpo.envs.registry import get_task
from ogpo.envs.vector import VecEnv
out = {}
for name in sys.argv[1:]:
    task = get_task(name)
    vec = VecEnv(task, 2, seed=0, workers=1)  # one worker process: frames cross the pipe
    vec.start()
    low, high = (np.broadcast_to(b, (task.act_dim,)) for b in (task.action_low, task.action_high))
    chunk = vec.step_chunk(np.random.default_rng(0).uniform(low, high, (2, 3, task.act_dim)).astype(np.float32))
    out[name] = [list(chunk.images.shape), str(chunk.images.dtype), float(chunk.images.std()),
                 bool((chunk.images[1:] == chunk.next_images[:-1]).all()),
                 float(np.abs(chunk.next_images[-1].astype(int) - chunk.images[0]).mean())]
    vec.close()
print("RESULT" + json.dumps(out))
"""


def test_robomimic_and_pusht_image_tasks_observe_their_cameras():
    # A fresh process: an image task's VecEnv chooses the offscreen GL backend before robosuite loads MuJoCo.
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    tasks = ["lift-image", "pusht-image"]
    proc = subprocess.run([sys.executable, "-c", FRAMES_SCRIPT, *tasks], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.split("RESULT")[-1])
    for name in tasks:
        shape, dtype, spread, consistent, moved = result[name]
        assert shape == [3, 2, *get_task(name).frame_shape] and dtype == "uint8", (name, result[name])
        assert spread > 5 and consistent and moved > 0, (name, result[name])
