"""Image encoders for visuomotor actors and critics, and DrQ's random-shift augmentation.

Frames arrive as stored: uint8 `[B, V, Hi, Wi, 3]` (V cameras, or stacked frames of one), and are scaled to
[-0.5, 0.5] and stacked along channels inside the encoder, so a replay batch never holds a float copy of its images.

`ImpalaEncoder` is the residual conv stack of IMPALA (Espeholt et al., 2018), the small encoder most online RL
from pixels uses (DrQ-v2 and RLPD run close relatives). Each of its three stages is a 3x3 conv, a 3x3 max-pool
with stride 2, and two residual blocks of (ReLU, 3x3 conv) x 2. A linear layer then projects the features to
`embed_dim`, followed by LayerNorm and tanh, which bounds the embedding the flow and critic MLPs receive.
`random_shift` is DrQ's augmentation (Kostrikov et al., 2020): pad by 4 pixels with the edge values, then crop
back at a random integer offset per sample.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


def frames_to_channels(frames: Tensor) -> Tensor:
    """uint8 [B, V, Hi, Wi, 3] -> float [B, 3V, Hi, Wi] in [-0.5, 0.5]."""
    b, v, h, w, c = frames.shape
    return frames.permute(0, 1, 4, 2, 3).reshape(b, v * c, h, w).float().div(255.0).sub(0.5)


def random_shift(frames: Tensor, pad: int = 4, generator: torch.Generator | None = None) -> Tensor:
    """DrQ's augmentation on uint8 [B, V, Hi, Wi, 3]: every sample (all its cameras alike) shifted by integers in
    [-pad, pad] on each axis, with the border pixels repeated into the gap."""
    b, v, h, w, c = frames.shape
    padded = F.pad(frames.permute(0, 1, 4, 2, 3).reshape(b, v * c, h, w).float(), (pad,) * 4, mode="replicate")
    offset = torch.randint(0, 2 * pad + 1, (2, b), generator=generator).to(frames.device)  # [2, B] (dy, dx)
    rows = (offset[0][:, None] + torch.arange(h, device=frames.device))[:, :, None]  # [B, Hi, 1]
    cols = (offset[1][:, None] + torch.arange(w, device=frames.device))[:, None, :]  # [B, 1, Wi]
    batch = torch.arange(b, device=frames.device)[:, None, None]
    cropped = padded.permute(0, 2, 3, 1)[batch, rows, cols]  # [B, Hi, Wi, 3V]
    return cropped.reshape(b, h, w, v, c).permute(0, 3, 1, 2, 4).to(frames.dtype)


def frames_tensor(frames: np.ndarray | None, device: torch.device | str, rows: np.ndarray | slice = slice(None)
                  ) -> Tensor | None:
    """Envs' uint8 frames [n, V, Hi, Wi, 3] (`VecEnv.frames`), the `rows` asked, as a tensor on `device`; a state
    task's None stays None, so a caller passes `frames=` to every actor alike."""
    return None if frames is None else torch.as_tensor(frames[rows], device=device)


def augment_frames(frames: Tensor | None, shift: int) -> Tensor | None:
    """A training batch's frames after `random_shift` by up to `shift` pixels (0: as they are; None stays None)."""
    return frames if frames is None or shift <= 0 else random_shift(frames, shift)


class _ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv1(F.relu(self.conv0(F.relu(x))))


class ImpalaEncoder(nn.Module):
    """uint8 frames [B, V, Hi, Wi, 3] -> embedding [B, embed_dim]."""

    def __init__(self, frame_shape: tuple[int, int, int, int], channels: tuple[int, ...] = (16, 32, 32),
                 embed_dim: int = 256):
        super().__init__()
        views, height, width, rgb = frame_shape
        stages, in_channels = [], views * rgb
        for out_channels in channels:
            stages += [nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.MaxPool2d(3, stride=2, padding=1),
                       _ResidualBlock(out_channels), _ResidualBlock(out_channels)]
            in_channels = out_channels
            height, width = (height + 1) // 2, (width + 1) // 2
        self.stages = nn.Sequential(*stages)
        self.project = nn.Linear(in_channels * height * width, embed_dim)
        self.norm = nn.LayerNorm(embed_dim)
        self.embed_dim = embed_dim

    def forward(self, frames: Tensor) -> Tensor:
        features = F.relu(self.stages(frames_to_channels(frames))).flatten(1)
        return torch.tanh(self.norm(self.project(features)))


class ObservationEncoder(nn.Module):
    """What a visuomotor network conditions on: (state [B, O], frames [B, V, Hi, Wi, 3] uint8) -> features
    [B, embed_dim + len(state_index)], the frames' ImpalaEncoder embedding beside the state entries `state_index`
    (proprioception). The other state entries never reach the network."""

    def __init__(self, frame_shape: tuple[int, int, int, int], state_index: tuple[int, ...], embed_dim: int):
        super().__init__()
        self.image = ImpalaEncoder(tuple(frame_shape), embed_dim=embed_dim)
        self.register_buffer("state_index", torch.as_tensor(state_index, dtype=torch.long), persistent=False)
        self.frame_shape, self.embed_dim = tuple(frame_shape), embed_dim
        self.out_dim = embed_dim + len(state_index)

    def fresh_copy(self) -> "ObservationEncoder":
        """An encoder of the same layout with its own new weights (a critic's, beside the actor's)."""
        return ObservationEncoder(self.frame_shape, tuple(self.state_index.tolist()), self.embed_dim)

    def forward(self, state: Tensor, frames: Tensor | None) -> Tensor:
        if frames is None:
            raise ValueError("this network observes camera frames: pass frames [B, V, H, W, 3] (uint8) with the state")
        return torch.cat([self.image(frames), state[:, self.state_index]], dim=-1)
