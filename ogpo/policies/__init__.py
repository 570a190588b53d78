"""Generative control policies sharing one chain interface (`GenerativePolicy`)."""

from ogpo import OGPOError
from ogpo.config import PolicyConfig
from ogpo.policies.base import Actor, Chain, GenerativePolicy
from ogpo.policies.diffusion import DiffusionPolicy
from ogpo.policies.flow import FlowPolicy

POLICIES = {"flow": FlowPolicy, "diffusion": DiffusionPolicy}


def make_policy(obs_dim: int, act_dim: int, cfg: PolicyConfig, frame_shape: tuple[int, ...] | None = None,
                actor_state: tuple[int, ...] | None = None) -> GenerativePolicy:
    """A `cfg.kind` policy; with `frame_shape` [V, H, W, 3] a visuomotor one, conditioned on its frames and the
    state entries `actor_state` (all of them when None) through an `ObservationEncoder`."""
    if cfg.kind not in POLICIES:
        raise OGPOError(f"unknown policy kind {cfg.kind!r}; choose one of {', '.join(POLICIES)}")
    encoder = None
    if frame_shape is not None:
        from ogpo.encoders import ObservationEncoder

        state_index = tuple(range(obs_dim)) if actor_state is None else tuple(actor_state)
        encoder = ObservationEncoder(tuple(frame_shape), state_index, cfg.image_embed_dim)
    return POLICIES[cfg.kind](obs_dim, act_dim, cfg, encoder)


def task_policy(task, cfg: PolicyConfig) -> GenerativePolicy:
    """`make_policy` for a registered task: its state, action and (image tasks) frame and actor-state layout."""
    return make_policy(task.obs_dim, task.act_dim, cfg, task.frame_shape, task.actor_state)


__all__ = ["Actor", "Chain", "DiffusionPolicy", "FlowPolicy", "GenerativePolicy", "make_policy", "task_policy"]
