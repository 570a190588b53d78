"""What every fine-tuning method shares: the acting policy and its EMA target, the critic ensemble and its TD
update, optimisers, and (de)serialisation. A method file only adds its actor update."""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.buffers import ReplayBuffer, SequenceBatch
from ogpo.config import RunConfig
from ogpo.critics import CriticEnsemble, critic_loss, ema_update, td_target
from ogpo.policies import GenerativePolicy
from ogpo.policies.base import ConditionalMLP

if TYPE_CHECKING:
    from ogpo.envs.vector import ChunkSteps


class NonFiniteLossError(OGPOError):
    pass


def check_finite(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise NonFiniteLossError(
            f"{name} became {value.item() if value.numel() == 1 else 'non-finite'} (NaN or inf). Training stopped; "
            f"the last checkpoint and metrics on disk are intact. Lower the learning rate or check the data "
            f"for extreme values, then resume or restart from that checkpoint."
        )


def warmup_cosine(step: int, warmup: int, decay: int, peak: float, end: float) -> float:
    """Learning rate: linear warm-up to `peak` over `warmup` steps, cosine to `end` over `decay`, then flat."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(decay, 1))
    return end + 0.5 * (peak - end) * (1 + math.cos(math.pi * progress))


def compile_networks(algo: "Algorithm", how: str) -> None:
    """Compile every policy and critic network of `algo` in place (`train.compile`).

    `nn.Module.compile` keeps parameter names, so checkpoints, EMA updates and optimisers are unaffected. A call
    site whose batch size changes (acting on however many envs finished their chunk) is recompiled with dynamic
    shapes; past torch's recompile limit (EXPO's candidate shapes reach it) a site falls back to eager.
    "cudagraphs" is inductor's reduce-overhead mode: it also captures CUDA graphs, which removes the per-kernel
    launch cost that dominates these small MLPs on a GPU.
    """
    if how == "none":
        return
    if how == "cudagraphs" and algo.device.type != "cuda":
        raise OGPOError("train.compile cudagraphs needs a CUDA device (train.device cuda); use inductor on CPU")
    mode = "reduce-overhead" if how == "cudagraphs" else None
    for module in algo.modules().values():
        for network in module.modules():
            if isinstance(network, (ConditionalMLP, CriticEnsemble)):
                network.compile(mode=mode)


def concat_batches(a: SequenceBatch, b: SequenceBatch) -> SequenceBatch:
    return SequenceBatch(*(torch.cat([getattr(a, f), getattr(b, f)]) for f in SequenceBatch.__dataclass_fields__))


class Algorithm:
    """Base of every method: `act`, `update`, `state_dict`, `load_state_dict`.

    An Algorithm also acts like a `GenerativePolicy` for evaluation (`sample`, `horizon`), so methods that do
    not act with their EMA policy alone (best-of-N, noise or edit policies) are evaluated as they act.
    """

    acts_with_policy_target = True
    """`act` is the EMA policy's sampler, so a checkpoint's `policy_target` alone reproduces the acting policy."""

    def __init__(self, policy: GenerativePolicy, cfg: RunConfig, device: torch.device | str = "cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        self.policy = policy.to(self.device)
        self.policy_target = copy.deepcopy(self.policy).requires_grad_(False)
        self.critic = CriticEnsemble(policy.obs_dim, policy.chunk_dim, cfg.critic).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # Fused AdamW updates all tensors in one kernel (2-3x faster than the per-parameter loop on CPU too).
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic.lr, weight_decay=cfg.critic.weight_decay,
                                            fused=True)
        self.actor_opt = torch.optim.AdamW(self.policy.parameters(), lr=cfg.actor.lr, weight_decay=0.0, fused=True)
        self.critic_updates = 0
        self.actor_updates = 0

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        """Normalised obs [n, O] -> normalised action chunks [n, D] from the EMA (old) policy."""
        return self.policy_target.sample(obs, mode, generator)

    def observe(self, chunk: "ChunkSteps") -> None:
        """Called by the online loop with every executed chunk (after `act`, before `update`); off-policy methods
        learn from the replay buffer instead and ignore it. On-policy methods (DPPO) keep their rollouts here."""

    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        return self.act(obs, mode, generator)

    @property
    def horizon(self) -> int:
        return self.policy.horizon

    def target_next_q(self, next_obs: Tensor) -> tuple[Tensor, str]:
        """Target-critic values [M', B] of the next action chunk and how to combine the heads (no autograd)."""
        c = self.cfg.critic
        next_actions = self.policy_target.sample(next_obs, c.target_sample_mode)
        return self.critic_target(next_obs, next_actions), c.target_aggregation

    def sample_critic_batch(self, replay: ReplayBuffer) -> SequenceBatch:
        """Replay batch; with `critic_on_success` (OGPO+) half of it comes from the success buffer once it has data."""
        c = self.cfg.critic
        if not (self.cfg.actor.critic_on_success and replay.num_successful):
            return replay.sample(c.batch_size, self.policy.horizon, c.discount)
        half = c.batch_size // 2
        return concat_batches(replay.sample(c.batch_size - half, self.policy.horizon, c.discount),
                              replay.sample(half, self.policy.horizon, c.discount, successful_only=True))

    def update_critic(self, replay: ReplayBuffer) -> dict[str, float]:
        c = self.cfg.critic
        batch = self.sample_critic_batch(replay)
        with torch.no_grad():
            next_q, how = self.target_next_q(batch.next_obs)
            target = td_target(batch.reward_sum, batch.bootstrap, next_q, how)
        q = self.critic(batch.obs, batch.actions)  # [M, B]
        loss = critic_loss(q, target)
        check_finite("critic loss", loss)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        ema_update(self.critic_target, self.critic, c.tau)
        self.critic_updates += 1
        return {"critic/loss": loss.detach(), "critic/q_mean": q.detach().mean(), "critic/target_mean": target.mean()}

    def actor_step(self, loss: Tensor) -> Tensor:
        """Apply one actor gradient step with the warm-up/cosine schedule, grad clip and EMA; returns grad norm."""
        a = self.cfg.actor
        check_finite("actor loss", loss)
        for group in self.actor_opt.param_groups:
            group["lr"] = warmup_cosine(self.actor_updates, a.lr_warmup, a.lr_decay, a.lr, a.lr_end)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), a.grad_clip)
        self.actor_opt.step()
        ema_update(self.policy_target, self.policy, a.tau)
        self.actor_updates += 1
        return grad_norm

    def update_actor(self, replay: ReplayBuffer) -> dict[str, float]:
        raise NotImplementedError

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        """One critic update, and an actor update on every `train.actor_update_every`-th call."""
        with_actor = self.critic_updates % self.cfg.train.actor_update_every == 0
        metrics = self.update_critic(replay)
        if with_actor:
            metrics.update(self.update_actor(replay))
        return metrics

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"policy": self.policy, "policy_target": self.policy_target, "critic": self.critic,
                "critic_target": self.critic_target}

    def state_dict(self) -> dict:
        return {
            **{name: m.state_dict() for name, m in self.modules().items()},
            "critic_opt": self.critic_opt.state_dict(), "actor_opt": self.actor_opt.state_dict(),
            "counters": {"critic_updates": self.critic_updates, "actor_updates": self.actor_updates},
        }

    def load_state_dict(self, state: dict) -> None:
        for name, m in self.modules().items():
            m.load_state_dict(state[name])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_updates = int(state["counters"]["critic_updates"])
        self.actor_updates = int(state["counters"]["actor_updates"])
