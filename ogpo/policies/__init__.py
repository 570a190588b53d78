"""Generative control policies sharing one chain interface (`GenerativePolicy`)."""

from ogpo import OGPOError
from ogpo.config import PolicyConfig
from ogpo.policies.base import Chain, GenerativePolicy
from ogpo.policies.diffusion import DiffusionPolicy
from ogpo.policies.flow import FlowPolicy

POLICIES = {"flow": FlowPolicy, "diffusion": DiffusionPolicy}


def make_policy(obs_dim: int, act_dim: int, cfg: PolicyConfig) -> GenerativePolicy:
    if cfg.kind not in POLICIES:
        raise OGPOError(f"unknown policy kind {cfg.kind!r}; choose one of {', '.join(POLICIES)}")
    return POLICIES[cfg.kind](obs_dim, act_dim, cfg)


__all__ = ["Chain", "DiffusionPolicy", "FlowPolicy", "GenerativePolicy", "make_policy"]
