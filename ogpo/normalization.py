"""Observation standardisation and action scaling between environment units and the policy's [-1, 1] box."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet


@dataclass
class Normalizer:
    obs_mean: np.ndarray  # [O]
    obs_std: np.ndarray  # [O]
    act_low: np.ndarray  # [A]
    act_high: np.ndarray  # [A]

    MIN_STD = 1e-3  # constant observation dims (e.g. a fixed context) map to 0 instead of dividing by 0

    @classmethod
    def from_demos(cls, demos: DemoSet, act_low: float, act_high: float) -> "Normalizer":
        act_dim = demos.act_dim
        return cls(demos.observations.mean(0), np.maximum(demos.observations.std(0), cls.MIN_STD),
                   np.full(act_dim, act_low, np.float32), np.full(act_dim, act_high, np.float32))

    def obs(self, obs: np.ndarray | Tensor, device: torch.device | str = "cpu") -> Tensor:
        """Raw observations [..., O] -> standardised float32 tensor on device."""
        obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
        if obs.shape[-1] != len(self.obs_mean):
            raise OGPOError(f"observation size {obs.shape[-1]} does not match the normaliser's {len(self.obs_mean)}: "
                            "the checkpoint was trained on a different task")
        mean = torch.as_tensor(self.obs_mean, dtype=torch.float32, device=obs.device)
        std = torch.as_tensor(self.obs_std, dtype=torch.float32, device=obs.device)
        return (obs - mean) / std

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

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("obs_mean", "obs_std", "act_low", "act_high")}

    @classmethod
    def from_dict(cls, data: dict) -> "Normalizer":
        try:
            return cls(*(np.asarray(data[k], np.float32) for k in ("obs_mean", "obs_std", "act_low", "act_high")))
        except KeyError as err:
            raise OGPOError(f"checkpoint normalisation stats lack {err}; the checkpoint is incomplete") from err
