"""Camera frames as observations: the `observation_frames()` convention of image tasks, and frame stacking.

An image task's env returns its state vector as usual and, from `observation_frames()`, the uint8 frames
[V, H, W, 3] of the state it is in (after `reset` and after every `step`). `VecEnv` collects them with each step
(`ChunkSteps.images`), the replay buffer stores each once (`ReplayBuffer(frame_shape=...)`), and the actor's
image encoder reads them. With `policy.frame_stack` k, `StackedFrames` gives the frames of the last k states.
"""

from __future__ import annotations

from collections import deque

import gymnasium
import numpy as np


class StackedFrames(gymnasium.Wrapper):
    """`observation_frames()` [k*C, H, W, 3]: the wrapped env's C camera frames of each of the last k states, oldest
    state first; after a reset the first state's frames fill the stack (as gymnasium's FrameStackObservation pads)."""

    def __init__(self, env: gymnasium.Env, stack: int):
        super().__init__(env)
        self.stack = stack
        self._frames: deque[np.ndarray] = deque(maxlen=stack)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._frames.extend([self.env.observation_frames()] * self.stack)
        return out

    def step(self, action):
        out = self.env.step(action)
        self._frames.append(self.env.observation_frames())
        return out

    def observation_frames(self) -> np.ndarray:
        return np.concatenate(self._frames)


class FrameObservations(gymnasium.Wrapper):
    """Gives an env `observation_frames()` from `draw(env) -> [C, H, W, 3] uint8` of its current state."""

    def __init__(self, env: gymnasium.Env, draw):
        super().__init__(env)
        self._draw = draw

    def observation_frames(self) -> np.ndarray:
        return self._draw(self.env)


def image_env(env: gymnasium.Env, draw) -> gymnasium.Env:
    """`env` observed through `draw` (see FrameObservations): the frames of its current state."""
    return FrameObservations(env, draw)


def stacked_env(make_env, stack: int) -> gymnasium.Env:
    """`make_env()`'s image env observing its last `stack` states (VecEnv builds envs so for frame stacking)."""
    return StackedFrames(make_env(), stack)


def demo_frames(demos, spec) -> np.ndarray:
    """The frames [N, V, H, W, 3] uint8 an image task (`FrameSpec` spec) observes at each demonstration step: the
    demos' per-step images of each camera, stacked over the last `spec.stack` steps of the episode (its first
    frame repeated before it), as `StackedFrames` stacks them online."""
    from ogpo import OGPOError

    missing = [c for c in spec.cameras if c not in (demos.images or {})]
    if missing:
        held = ", ".join(demos.images) if demos.images else "none"
        raise OGPOError(f"the demonstrations ({demos.source or 'file'}) hold no frames of camera(s) "
                        f"{', '.join(missing)} (they hold: {held}); image tasks train on image demos: write them with "
                        f"`ogpo demos --task <task>-image` or read an image data set (robomimic image hdf5, "
                        f"diffusion_policy image zarr, LeRobot with image columns)")
    sizes = {demos.images[c].shape[1:3] for c in spec.cameras}
    if sizes != {(spec.size, spec.size)}:
        raise OGPOError(f"the demonstrations' frames are {sorted(sizes)} pixels, and the task observes "
                        f"{spec.size}x{spec.size}; record them at the task's size")
    steps = np.arange(len(demos.observations))
    first = demos.episode_starts[demos.episode_of_step()]  # [N]
    back = np.maximum(steps[:, None] - np.arange(spec.stack - 1, -1, -1)[None, :], first[:, None])  # [N, stack]
    views = np.stack([demos.images[camera][back] for camera in spec.cameras], axis=2)  # [N, stack, C, H, W, 3]
    return views.reshape(len(steps), -1, *views.shape[3:])  # oldest state's cameras first, as StackedFrames
