"""Observation normalisation and action scaling between environment units and the policy's [-1, 1] box.

Observations map as (obs - offset) / scale, then clip to +-`obs_clip` (0: no clip). The three modes
(`policy.obs_norm`), fit on the demonstrations at BC time and stored in every checkpoint:
- `none`: raw observations (offset 0, scale 1), as the authors feed robomimic and OGBench;
- `std`: offset mean, scale std;
- `minmax`: the demos' range onto [-1, 1] (offset its centre, scale its half-width).
A dimension that barely varies in the demos (cube-single's dim 4 has std 1.5e-4) gets scale `MIN_SCALE`; without
a clip an object leaving the demo manifold could still become a 700-sigma input, hence `obs_clip`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet

OBS_NORMS = ("none", "std", "minmax")


@dataclass
class Normalizer:
    obs_mean: np.ndarray  # [O], the offset
    obs_std: np.ndarray  # [O], the scale
    act_low: np.ndarray  # [A]
    act_high: np.ndarray  # [A]
    obs_clip: float = 0.0
    obs_norm: str = "std"

    MIN_SCALE = 1e-3  # constant observation dims (e.g. a fixed context) map to 0 instead of dividing by 0

    @classmethod
    def from_demos(cls, demos: DemoSet, act_low: float, act_high: float, obs_norm: str = "std",
                   obs_clip: float = 0.0) -> "Normalizer":
        obs = demos.observations
        if obs_norm == "none":
            offset, scale = np.zeros(obs.shape[1], np.float32), np.ones(obs.shape[1], np.float32)
        elif obs_norm == "std":
            offset, scale = obs.mean(0), obs.std(0)
        elif obs_norm == "minmax":
            low, high = obs.min(0), obs.max(0)
            offset, scale = (high + low) / 2, (high - low) / 2
        else:
            raise OGPOError(f"unknown observation normalisation {obs_norm!r}; choose one of {', '.join(OBS_NORMS)}")
        act = np.full(demos.act_dim, act_low, np.float32), np.full(demos.act_dim, act_high, np.float32)
        return cls(np.asarray(offset, np.float32), np.maximum(scale, cls.MIN_SCALE).astype(np.float32), *act,
                   float(obs_clip), obs_norm)

    def obs(self, obs: np.ndarray | Tensor, device: torch.device | str = "cpu") -> Tensor:
        """Raw observations [..., O] -> normalised float32 tensor on device."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
        if obs.shape[-1] != len(self.obs_mean):
            raise OGPOError(f"observation size {obs.shape[-1]} does not match the normaliser's {len(self.obs_mean)}: "
                            "the checkpoint was trained on a different task")
        mean = torch.as_tensor(self.obs_mean, dtype=torch.float32, device=obs.device)
        std = torch.as_tensor(self.obs_std, dtype=torch.float32, device=obs.device)
        normalised = (obs - mean) / std
        return normalised.clamp(-self.obs_clip, self.obs_clip) if self.obs_clip > 0 else normalised

    def actions_from_env(self, actions: np.ndarray | Tensor, device: torch.device | str = "cpu") -> Tensor:
        """Env-unit actions [..., A] -> [-1, 1]."""
        actions = torch.as_tensor(actions, dtype=torch.float32, device=device)
        low = torch.as_tensor(self.act_low, device=actions.device)
        high = torch.as_tensor(self.act_high, device=actions.device)
        return (2 * (actions - low) / (high - low) - 1).clamp(-1, 1)

    def actions_to_env(self, chunks: Tensor) -> np.ndarray:
        """Policy chunks [n, H*A] in [-1, 1] -> env-unit actions [n, H, A] as numpy."""
        act_dim = len(self.act_low)
        chunks = chunks.detach().float().cpu().numpy().reshape(chunks.shape[0], -1, act_dim)
        return self.act_low + (chunks + 1) * 0.5 * (self.act_high - self.act_low)

    ARRAYS = ("obs_mean", "obs_std", "act_low", "act_high")

    def to_dict(self) -> dict:
        return {**{k: np.asarray(getattr(self, k)).tolist() for k in self.ARRAYS}, "obs_clip": self.obs_clip,
                "obs_norm": self.obs_norm}

    @classmethod
    def from_dict(cls, data: dict) -> "Normalizer":
        try:
            arrays = tuple(np.asarray(data[k], np.float32) for k in cls.ARRAYS)
        except KeyError as err:
            raise OGPOError(f"checkpoint normalisation stats lack {err}; the checkpoint is incomplete") from err
        # Checkpoints written before `obs_clip` existed standardised without a clip.
        return cls(*arrays, float(data.get("obs_clip", 0.0)), data.get("obs_norm", "std"))
