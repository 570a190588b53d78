"""The chain interface every generative control policy (GCP) implements, and the networks they share.

Latent index convention: `latents[..., 0, :]` is the initial noise and `latents[..., K, :]` the final action,
so step k maps latent k to latent k+1. OGPO, and every method that extracts a policy from denoising chains,
only ever touches `sample`, `sample_chain`, `chain_log_prob` and `bc_loss`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ogpo import OGPOError
from ogpo.config import network_factory


@runtime_checkable
class Actor(Protocol):
    """Anything that acts: what evaluation (`train/evaluate.py`) and a deployed `Policy` sample. A GCP, or a
    fine-tuning method that acts through more than its GCP (best-of-N under Q, noise or edit policies, DPPO's
    composite chain; `Method.evaluation_policy`)."""

    @property
    def horizon(self) -> int:
        """Actions H per chunk: a chunk [D] is H actions of the env's size, executed open-loop."""

    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
               frames: Tensor | None = None) -> Tensor:
        """Normalised obs [B, O] (image tasks: with their uint8 frames [B, V, Hi, Wi, 3]; else None) -> normalised
        action chunks [B, D] in [-1, 1], sampled by `mode` (ode: deterministic, sde) with noise from `generator`."""


@dataclass
class Chain:
    """Denoising chains sampled from a policy, kept as data (no autograd graph)."""

    latents: Tensor  # [B, G, K+1, D]
    log_prob: Tensor  # [B, G], chain log-prob under the sampling policy (normalised as configured)

    @property
    def actions(self) -> Tensor:  # [B, G, D], the executable action chunk
        return self.latents[:, :, -1].clamp(-1.0, 1.0)


class GenerativePolicy(nn.Module):
    """Maps observations [B, O] to flattened action chunks [B, D = H*A] in [-1, 1] by K stochastic steps.

    An image task's policy also takes the uint8 frames [B, V, Hi, Wi, 3] of each observation (`frames`): its
    `encoder` turns (obs, frames) into what the network conditions on, once per observation, before any chain.
    """

    obs_dim: int
    act_dim: int
    horizon: int
    num_steps: int
    encoder: nn.Module | None
    """Image tasks: the `ObservationEncoder` of (state, frames), trained with the policy; None: the state alone."""

    @property
    def chunk_dim(self) -> int:
        return self.horizon * self.act_dim

    @property
    def condition_dim(self) -> int:
        return self.obs_dim if self.encoder is None else self.encoder.out_dim

    def condition(self, obs: Tensor, frames: Tensor | None = None) -> Tensor:
        """What the network conditions on: obs [B, O] itself, or the encoder's features [B, E] of obs and frames."""
        return obs if self.encoder is None else self.encoder(obs, frames)

    def bc_loss(self, obs: Tensor, actions: Tensor, frames: Tensor | None = None) -> Tensor:
        """Generative (behaviour-cloning) loss on obs [B, O], actions [B, D]; a scalar."""
        raise NotImplementedError

    def sample_chain(self, obs: Tensor, group_size: int, mode: str = "sde", generator: torch.Generator | None = None,
                     with_log_prob: bool = True, frames: Tensor | None = None) -> Chain:
        """Roll `group_size` chains per observation without autograd (log_prob stays 0 without `with_log_prob`)."""
        raise NotImplementedError

    def chain_log_prob(self, obs: Tensor, latents: Tensor, frames: Tensor | None = None) -> Tensor:
        """Log-prob [B, G] of stored latents [B, G, K+1, D] under this policy, all K steps in one batched pass."""
        raise NotImplementedError

    def denoise(self, obs: Tensor, noise: Tensor, mode: str = "ode", generator: torch.Generator | None = None) -> Tensor:
        """Final action chunks [B, D] in [-1, 1] from given initial noise [B, D], with autograd (the chain is a
        differentiable function of the parameters and the noise: BPTT backpropagates through it, DSRL picks it)."""
        raise NotImplementedError

    @torch.no_grad()
    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
               frames: Tensor | None = None) -> Tensor:
        """One action chunk per observation: [B, D] in [-1, 1]."""
        return self.sample_chain(obs, 1, mode, generator, with_log_prob=False, frames=frames).actions[:, 0]


class GaussianChainPolicy(GenerativePolicy):
    """A GCP whose every denoising step is a diagonal Gaussian: x_{k+1} ~ N(step_mean(x_k, k), step_std[k]^2 I)
    (SDE mode), or x_{k+1} = step_mean(x_k, k) (ODE mode). Flow and diffusion differ only in `step_mean` and
    `step_std`; sampling, the batched chain log-prob and differentiable denoising are shared here.

    Subclasses set `cfg` (noise_clip, normalize_log_prob), `num_steps`, a `step_std` buffer [K], and implement
    `step_mean(x, k, obs, stochastic)` where k is an int or a [K] index matching x's second-to-last dim.
    """

    step_std: Tensor

    def step_mean(self, x: Tensor, k: Tensor | int, obs: Tensor, stochastic: bool) -> Tensor:
        raise NotImplementedError

    def clips(self, stochastic: bool) -> bool:
        """Whether intermediate steps are clipped to [-1, 1]: SDE steps by `clip_intermediate`, ODE steps by
        `clip_ode` (the authors clip SDE steps only; on a Gaussian, clipping every ODE step narrows it ~25%)."""
        return self.cfg.clip_intermediate if stochastic else self.cfg.clip_ode

    def check_log_prob_defined(self) -> None:
        """Raise where the configuration makes some step deterministic, so chain log-probs do not exist."""

    def _normalise(self, log_prob: Tensor) -> Tensor:
        return log_prob / (self.num_steps * self.chunk_dim) if self.cfg.normalize_log_prob else log_prob

    def _step_noise(self, shape, device, generator: torch.Generator | None) -> Tensor:
        noise = torch.randn(shape, device=device, generator=generator)
        if self.cfg.noise_clip > 0:
            noise = noise.clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
        return noise

    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode not in ("sde", "ode"):
            raise ValueError(f"sampling mode must be 'sde' or 'ode', got {mode!r}")

    @torch.no_grad()
    def sample_chain(self, obs: Tensor, group_size: int, mode: str = "sde", generator: torch.Generator | None = None,
                     with_log_prob: bool = True, frames: Tensor | None = None) -> Chain:
        self._check_mode(mode)
        obs = self.condition(obs, frames)
        if with_log_prob and mode == "sde":
            self.check_log_prob_defined()
        batch = obs.shape[0]
        shape = (batch, group_size, self.chunk_dim)
        latents = obs.new_empty(batch, group_size, self.num_steps + 1, self.chunk_dim)
        latents[:, :, 0] = torch.randn(shape, device=obs.device, generator=generator)
        obs_b = obs[:, None, :]  # [B, 1, O] broadcast over the group
        log_prob = obs.new_zeros(batch, group_size)
        for k in range(self.num_steps):
            mean = self.step_mean(latents[:, :, k], k, obs_b, stochastic=mode == "sde")
            if mode == "ode":
                latents[:, :, k + 1] = mean
                continue
            std = self.step_std[k]
            latents[:, :, k + 1] = mean + std * self._step_noise(shape, obs.device, generator)
            if with_log_prob:
                log_prob += gaussian_log_prob(latents[:, :, k + 1], mean, std).sum(-1)
        return Chain(latents, self._normalise(log_prob))

    def denoise(self, obs: Tensor, noise: Tensor, mode: str = "ode", generator: torch.Generator | None = None) -> Tensor:
        self._check_mode(mode)
        x = noise
        for k in range(self.num_steps):
            x = self.step_mean(x, k, obs, stochastic=mode == "sde")
            if mode == "sde":
                x = x + self.step_std[k] * self._step_noise(x.shape, x.device, generator)
        return x.clamp(-1.0, 1.0)

    def chain_log_prob(self, obs: Tensor, latents: Tensor, frames: Tensor | None = None) -> Tensor:
        self.check_log_prob_defined()
        obs = self.condition(obs, frames)
        steps = torch.arange(self.num_steps, device=latents.device)  # [K]
        mean = self.step_mean(latents[:, :, :-1], steps, obs[:, None, None, :], stochastic=True)  # [B, G, K, D]
        log_prob = gaussian_log_prob(latents[:, :, 1:], mean, self.step_std[:, None]).sum((-1, -2))
        return self._normalise(log_prob)


def gaussian_log_prob(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Elementwise log N(x; mean, std^2)."""
    return -0.5 * ((x - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)


def sinusoidal_embedding(t: Tensor, dim: int) -> Tensor:
    """t [...] in [0, 1] -> [..., dim] sin/cos features at geometric frequencies."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / max(half - 1, 1))
    angles = t[..., None] * 1000.0 * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def mlp(in_dim: int, hidden_dim: int, num_layers: int, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers += [nn.Linear(in_dim if i == 0 else hidden_dim, hidden_dim), nn.SiLU()]
    layers.append(nn.Linear(hidden_dim if num_layers else in_dim, out_dim))
    return nn.Sequential(*layers)


class HiddenAutocast(nn.Module):
    """A network whose hidden layers may run in bfloat16 (`train.precision bf16`) while its output layer and
    everything computed from the output (velocities, log-probs, Q values, losses) stay float32: bf16 keeps
    8 mantissa bits, so a Q of -50 would be quantised to steps of 0.25, far coarser than the advantages.
    On CPUs with AMX or AVX512-BF16, and on GPUs, the bf16 matmuls are several times faster."""

    hidden_dtype: torch.dtype | None = None

    def hidden_precision(self, device: torch.device):
        return torch.autocast(device.type, dtype=self.hidden_dtype or torch.bfloat16, enabled=self.hidden_dtype is not None)


PRECISIONS: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16}


def native_bf16(device: torch.device | str) -> bool:
    """The device multiplies bf16 natively: a CUDA GPU with bf16, or a CPU with AMX or AVX512-BF16 (elsewhere
    bf16 is emulated and slower than fp32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in checks)


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """`train.precision` as run: auto is bf16 where the device multiplies it natively, else fp32."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return precision


def set_hidden_precision(module: nn.Module, precision: str, device: torch.device | str = "cpu") -> None:
    """Run the hidden layers of every `HiddenAutocast` network inside `module` in `precision` (fp32, bf16 or
    auto)."""
    dtype = PRECISIONS[resolve_precision(precision, device)]
    for network in module.modules():
        if isinstance(network, HiddenAutocast):
            network.hidden_dtype = dtype


class ConditionalMLP(HiddenAutocast):
    """f(x, t, obs) with the first layer split by input.

    Equivalent to one Linear on concat(x, emb(t), obs), but the obs and time terms are computed once per
    distinct observation / time and broadcast, so scoring many chains per state costs only the x term.
    """

    def __init__(self, x_dim: int, obs_dim: int, time_dim: int, hidden_dim: int, num_layers: int, out_dim: int):
        super().__init__()
        self.time_dim = time_dim
        self.x_in = nn.Linear(x_dim, hidden_dim)
        self.obs_in = nn.Linear(obs_dim, hidden_dim, bias=False)
        self.time_in = nn.Linear(time_dim, hidden_dim, bias=False)
        self.trunk = nn.Sequential(nn.SiLU(), *list(mlp(hidden_dim, hidden_dim, num_layers - 1, out_dim)))

    def forward(self, x: Tensor, t: Tensor, obs: Tensor) -> Tensor:
        """x [..., X]; t and obs broadcastable to x's leading dims: t [...], obs [..., O]."""
        with self.hidden_precision(x.device):
            cond = self.obs_in(obs) + self.time_in(sinusoidal_embedding(t, self.time_dim)) + self.x_in.bias  # small
            hidden = F.linear(x, self.x_in.weight)
            hidden += cond  # in place on the one full-size tensor; safe, as linear's backward does not need its output
            hidden = self.trunk[:-1](hidden)
        return self.trunk[-1](hidden.to(x.dtype))


class UserNetwork(nn.Module):
    """A network the user wrote, called as `net(x [N, D], t [N], obs [N, O]) -> [N, D]`; this wrapper broadcasts
    the chain's time and observation to every latent and flattens, as `ConditionalMLP`'s callers expect."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: Tensor, t: Tensor, obs: Tensor) -> Tensor:
        lead = x.shape[:-1]
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(lead)
        obs = obs.expand(*lead, obs.shape[-1])
        out = self.net(x.reshape(-1, x.shape[-1]), t.reshape(-1), obs.reshape(-1, obs.shape[-1]))
        return out.view(*lead, -1)


def build_network(obs_dim: int, chunk_dim: int, cfg) -> nn.Module:
    """The velocity (flow) or epsilon (diffusion) network: `policy.network`'s factory, or ogpo's ConditionalMLP."""
    if not cfg.network:
        return ConditionalMLP(chunk_dim, obs_dim, cfg.time_embed_dim, cfg.hidden_dim, cfg.num_layers, chunk_dim)
    net = network_factory(cfg.network)(obs_dim, chunk_dim, cfg)
    if not isinstance(net, nn.Module):
        raise OGPOError(f"policy.network {cfg.network!r} returned {type(net).__name__}, not a torch.nn.Module")
    return UserNetwork(net)
