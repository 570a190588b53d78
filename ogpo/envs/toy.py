"""Two fast toy tasks that isolate what the paper claims, in pure numpy.

toy-bimodal: the paper's one-step value landscape. Actions a in [-1, 1]^2; two equally optimal modes at
(+-0.6, 0) (reward 1) are joined by a high-value corridor along y = 0 (reward 0.7). The scripted demonstrator is
two noisy clusters, each short of one optimum and off the corridor, so the BC start is weak (a few %
success) and symmetric. Methods that cannot leave the BC support, or that clone a single best sample, end on
one mode or none; full-policy fine-tuning should sharpen both. Success: reward >= 0.8 (within ~0.1 of a mode).

toy-pointmaze: a point in [-1, 1]^2 starts bottom-left and must reach a goal disc top-left; a wall along
y = 0 from x = -1 to x = 0.5 forces a detour through the gap on the right. Sparse reward -1 per step until
success, termination at success, 100 steps. The scripted expert follows waypoints with action noise.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import gymnasium as gym
import numpy as np

from ogpo.data.demoset import DemoSet
from ogpo.envs.frames import image_env
from ogpo.envs.registry import RENDER_SIZE, FrameSpec, Task, episode_seed, get_task, register

MODES = np.array([[-0.6, 0.0], [0.6, 0.0]])
MODE_WIDTH, CORRIDOR_VALUE, CORRIDOR_WIDTH = 0.15, 0.7, 0.1
SUCCESS_REWARD = 0.8
DEMO_OFFSET, DEMO_STD = (0.6, 0.15), (0.12, 0.06)  # demo clusters above the optima, off the corridor


def bimodal_reward(actions: np.ndarray) -> np.ndarray:
    """Value landscape r(a) for actions [..., 2]: max of the two mode bumps and the corridor."""
    actions = np.asarray(actions, dtype=np.float64)
    sq_dist = ((actions[..., None, :] - MODES) ** 2).sum(-1)  # [..., 2]
    modes = np.exp(-sq_dist / (2 * MODE_WIDTH**2)).max(-1)
    in_span = np.abs(actions[..., 0]) <= MODES[1, 0]
    corridor = CORRIDOR_VALUE * np.exp(-actions[..., 1] ** 2 / (2 * CORRIDOR_WIDTH**2)) * in_span
    return np.maximum(modes, corridor)


class BimodalEnv(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.ones(1, np.float32), {}

    def step(self, action):
        reward = float(bimodal_reward(np.clip(action, -1, 1)))
        return np.ones(1, np.float32), reward, True, False, {"success": reward >= SUCCESS_REWARD}


def bimodal_expert(num_episodes: int, seed: int) -> DemoSet:
    """Two noisy clusters, one short of each optimum and above the corridor: weak (a few % success), symmetric."""
    rng = np.random.default_rng(seed)
    side = rng.choice([-1.0, 1.0], size=num_episodes)
    centres = np.stack([side * DEMO_OFFSET[0], np.full(num_episodes, DEMO_OFFSET[1])], axis=1)
    actions = np.clip(centres + rng.normal(0.0, DEMO_STD, size=(num_episodes, 2)), -1, 1).astype(np.float32)
    rewards = bimodal_reward(actions)
    return DemoSet(np.ones((num_episodes, 1)), actions, rewards, np.arange(1, num_episodes + 1),
                   rewards >= SUCCESS_REWARD, source="toy-bimodal scripted demonstrator")


START, GOAL, GOAL_RADIUS, STEP_SIZE = np.array([-0.7, -0.7]), np.array([-0.7, 0.7]), 0.15, 0.08
WALL_Y, WALL_X_END = 0.0, 0.5
WAYPOINTS = np.array([[0.75, -0.2], [0.75, 0.2], GOAL])


class PointMazeEnv(gym.Env):
    """obs = (x, y, goal_x - x, goal_y - y); action = displacement direction, scaled by STEP_SIZE."""

    observation_space = gym.spaces.Box(-2.0, 2.0, (4,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    metadata = {"render_modes": ["rgb_array"]}

    def render(self) -> np.ndarray:
        return self.draw(RENDER_SIZE)

    def draw(self, size: int) -> np.ndarray:
        """Top view [size, size, 3] uint8: the wall (grey), the goal disc (green), the point (blue); wall and point
        are at least a pixel wide, so they show at the image task's small sizes too."""
        pixel = 2.0 / size
        pixels = (np.arange(size) + 0.5) * pixel - 1
        x, y = np.meshgrid(pixels, -pixels)  # image rows run top (y = 1) to bottom
        frame = np.full((size, size, 3), 255, np.uint8)
        frame[(np.abs(y - WALL_Y) < max(0.02, pixel / 2)) & (x <= WALL_X_END)] = (120, 120, 120)
        frame[np.hypot(x - GOAL[0], y - GOAL[1]) < GOAL_RADIUS] = (90, 190, 90)
        frame[np.hypot(x - self.pos[0], y - self.pos[1]) < max(0.04, pixel)] = (40, 80, 220)
        return frame

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, GOAL - self.pos]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = START + self.np_random.uniform(-0.1, 0.1, 2)
        return self._obs(), {}

    def step(self, action):
        new = np.clip(self.pos + STEP_SIZE * np.clip(action, -1, 1), -1, 1)
        crosses_wall = (self.pos[1] - WALL_Y) * (new[1] - WALL_Y) <= 0 and self.pos[1] != new[1]
        if crosses_wall:
            x_at_wall = self.pos[0] + (new[0] - self.pos[0]) * (WALL_Y - self.pos[1]) / (new[1] - self.pos[1])
            if x_at_wall <= WALL_X_END:
                new[1] = self.pos[1]  # blocked: slide along the wall
        self.pos = new
        success = bool(np.linalg.norm(self.pos - GOAL) < GOAL_RADIUS)
        return self._obs(), 0.0 if success else -1.0, success, False, {"success": success}


def pointmaze_expert(num_episodes: int, seed: int, noise: float = 0.5, max_steps: int = 100,
                     frame_size: int | None = None) -> DemoSet:
    """Waypoint follower around the wall with Gaussian action noise (std `noise`); with `frame_size`, each step's
    top view at that size is recorded too, as `images["image"]` (the camera name of diffusion_policy's zarr)."""
    rng = np.random.default_rng(seed)
    env = PointMazeEnv()
    obs_l, act_l, rew_l, ends, success, frames = [], [], [], [], [], []
    for episode in range(num_episodes):
        obs, _ = env.reset(seed=episode_seed(seed, 0, episode))
        waypoint, done, steps = 0, False, 0
        while not done and steps < max_steps:
            if waypoint < len(WAYPOINTS) - 1 and np.linalg.norm(env.pos - WAYPOINTS[waypoint]) < 0.1:
                waypoint += 1
            direction = WAYPOINTS[waypoint] - env.pos
            action = np.clip(direction / max(np.linalg.norm(direction), 1e-6) + rng.normal(0, noise, 2), -1, 1)
            obs_l.append(obs)
            act_l.append(action)
            if frame_size is not None:
                frames.append(env.draw(frame_size))
            obs, reward, done, _, info = env.step(action)
            rew_l.append(reward)
            steps += 1
        ends.append(len(obs_l))
        success.append(done)
    return DemoSet(np.array(obs_l), np.array(act_l), np.array(rew_l), np.array(ends), np.array(success),
                   source=f"toy-pointmaze waypoint expert (action noise std {noise})",
                   images={"image": np.array(frames)} if frame_size is not None else None)


# Toy tasks train small networks in seconds; these overrides apply on top of either preset.
_TOY_NETS = {"policy.hidden_dim": 128, "policy.num_layers": 3, "policy.denoising_steps": 10, "pretrain.lr": 3e-4,
             "critic.hidden_dim": 128, "critic.num_layers": 2, "critic.num_critics": 4, "train.eval_envs": 16,
             "train.eval_episodes": 64}

register(Task(
    name="toy-bimodal", suite="toy", obs_dim=1, act_dim=2, max_episode_steps=1, make_env=BimodalEnv,
    reward="one step, r(a) in [0, 1]: 1 at two modes, 0.7 along the corridor joining them",
    demo_source="scripted demonstrator: two noisy clusters above the optima (weak, symmetric start)", expert=bimodal_expert,
    defaults={preset: {**_TOY_NETS, "policy.horizon": 1, "policy.sigma": 0.3, "pretrain.clip_threshold": 0.0,
                       "pretrain.max_steps": 1500, "pretrain.num_demos": 2000, "train.num_envs": 16,
                       "train.env_steps": 1500, "train.warmup_env_steps": 160, "train.utd": 1.0,
                       "train.eval_every": 500, "train.checkpoint_every": 500, "train.log_every": 100,
                       "critic.discount": 0.0, "actor.num_states": 32, "actor.group_size": 32,
                       "actor.lr": 3e-4, "actor.lr_warmup": 10, "actor.lr_end": 3e-4, "actor.clip_eps": 0.01,
                       "actor.tau": 0.02, "critic.batch_size": 128, "actor.bc_batch_size": 64,
                       "train.eval_episodes": 256, "train.eval_envs": 64,
                       # A one-step bandit that tests whether the actor update keeps both optimal modes. Best-of-N
                       # acting makes the rollouts, hence the success buffer, greedy: measured at seed 0 it ends
                       # with 0.79 / 0.10 of the mass on the two optima, against 0.17 / 0.62 with one SDE sample.
                       "actor.act_best_of_n": 1}
              for preset in ("cpu", "paper")},
))

register(Task(
    name="toy-pointmaze", suite="toy", obs_dim=4, act_dim=2, max_episode_steps=100, make_env=PointMazeEnv,
    make_render_env=PointMazeEnv,
    reward="-1 per step until the goal disc is reached, episode ends at success",
    demo_source="scripted waypoint expert with action noise", expert=pointmaze_expert,
    defaults={preset: {**_TOY_NETS, "pretrain.max_steps": 3000, "pretrain.eval_every": 250,
                       "pretrain.eval_episodes": 32, "pretrain.num_demos": 100, "train.num_envs": 8,
                       "train.env_steps": 8000, "train.warmup_env_steps": 500, "train.utd": 0.25,
                       "train.eval_every": 2000, "train.checkpoint_every": 4000, "train.log_every": 500,
                       "actor.num_states": 32, "actor.group_size": 8}
              for preset in ("cpu", "paper")},
    # The actor's learning rate, warm-up and EMA are the preset's (paper: 4.5e-5, 2000 updates, 0.005; cpu: 1e-4,
    # 200, 0.02), so the toy tests the method as specified; it used to run 3e-4, 50 and 0.05, with which plain
    # OGPO collapsed.
    # DSRL keeps the toy's UTD with its square script's tau 0.05. Measured at 4k env steps (BC 0.25 on 32 episodes):
    # 0.50 so; at the cpu preset's 1 update per env step with tau 0.005 it fell to 0.03 (also with a target entropy of
    # 0), and with a soft backup and the min of 2 heads added it reached 0.34.
    algo_defaults={"dsrl": {preset: {"train.utd": 0.25, "critic.tau": 0.05} for preset in ("cpu", "paper")}},
))

POINTMAZE_IMAGE_SIZE = 32


def _pointmaze_image_env() -> gym.Env:
    return image_env(PointMazeEnv(), lambda env: env.unwrapped.draw(POINTMAZE_IMAGE_SIZE)[None])


# toy-pointmaze seen from above at 32x32 pixels: the actor sees the frame and the point's position, the privileged
# critic (critic.obs full_state) also the goal offset. Small enough for the test suite to fine-tune from pixels.
# Its demonstrations are a diffusion_policy image zarr (one camera, `data/img`).
register(replace(
    get_task("toy-pointmaze"), name="toy-pointmaze-image", make_env=_pointmaze_image_env,
    make_render_env=_pointmaze_image_env, frames=FrameSpec(("image",), POINTMAZE_IMAGE_SIZE), actor_state=(0, 1),
    expert=functools.partial(pointmaze_expert, frame_size=POINTMAZE_IMAGE_SIZE), demo_file="demos.zarr",
    demo_source="toy-pointmaze's scripted waypoint expert, with each step's 32x32 top view",
))
