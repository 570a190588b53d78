r"""BPTT: the paper's foil. Maximise the critic through the whole denoising chain by backpropagation.

    L_BPTT = - mean_{i,n} agg_m Q_m(s_i, a_in),   a_in = denoise_theta(s_i, eps_in),   eps_in ~ N(0, I)

with `bptt.num_samples` initial noises per replay state, `policy.denoise` the differentiable K-step chain (ode,
or sde with fresh step noise, `bptt.mode`), agg = `critic.target_aggregation` (mean by default) and the critic
`bptt.critic` (online by default, as in DDPG-style actor updates; the reference code scores with the target
ensemble). The gradient dQ/da is pushed back through all K steps into the policy parameters; the critic is only
evaluated (its parameters are frozen during the forward pass, so the actor loss leaves no gradient on them) and
is trained only by its own TD update. OGPO+'s success-buffer cloning term is added by the shared `update_actor`.

The paper expects this to fail (ogpo-paper.txt l. 124: "BPTT pushes the critic gradient through the whole chain
and tends to explode or vanish"; l. 226: "BPTT through the denoising steps often fails catastrophically"). To
make that visible the update records, besides `actor/grad_norm`, the per-sample gradient norms at both ends of
the chain: `bptt/action_grad_norm` = mean |dQ/da| at the final action and `bptt/noise_grad_norm` = mean
|dQ/d eps| at the initial noise, and `bptt/chain_gain` = their ratio (>> 1 explodes, << 1 vanishes). They are
filled by autograd hooks when the actor loss is backpropagated (NaN until then).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from ogpo.algos.ogpo import OGPO
from ogpo.critics import aggregate


@contextmanager
def frozen(module: nn.Module) -> Iterator[nn.Module]:
    """Evaluate `module` as a fixed function: ops inside still pass gradients to their inputs, not to its params."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield module
    finally:
        for p, flag in zip(module.parameters(), flags):
            p.requires_grad_(flag)


def record_grad_norm(tensor: Tensor, out: Tensor, scale: float) -> None:
    """On backward, write mean_rows |scale * dL/d tensor| (per-row norm over the last dim) into the 0-d `out`."""
    def hook(grad: Tensor) -> None:  # returns None: the gradient itself passes on unchanged
        out.copy_((grad.detach() * scale).norm(dim=-1).mean())

    tensor.register_hook(hook)


class BPTT(OGPO):
    """OGPO(+) whose actor step is the pathwise gradient of the critic through the denoising chain."""

    name = "bptt"

    def extraction_loss(self, obs: Tensor, frames: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """OGPO's extraction signature; bptt learns from state vectors only (its registry entry): frames are None."""
        b = self.cfg.bptt
        if b.critic not in ("online", "target"):
            raise ValueError(f"bptt.critic must be 'online' or 'target', got {b.critic!r}")
        obs_rep = obs.repeat_interleave(b.num_samples, 0)  # [R = B*n, O]
        rows = obs_rep.shape[0]
        noise = torch.randn(rows, self.policy.chunk_dim, device=obs.device, dtype=obs.dtype, requires_grad=True)
        actions = self.policy.denoise(obs_rep, noise, b.mode)  # [R, D], differentiable in theta and noise
        with frozen(self.critic if b.critic == "online" else self.critic_target) as critic:
            q = aggregate(critic(obs_rep, actions), self.cfg.critic.target_aggregation)  # [R]
        loss = -q.mean()
        noise_norm, action_norm = (torch.full((), float("nan"), device=obs.device) for _ in range(2))
        # The loss is a mean over R rows, so R * dL/dx_r = -dQ_r/dx_r: per-sample norms independent of R.
        record_grad_norm(noise, noise_norm, rows)
        record_grad_norm(actions, action_norm, rows)
        gain = torch.full((), float("nan"), device=obs.device)

        def record_gain(_: Tensor) -> None:  # runs after the noise-norm hook (hooks fire in registration order)
            gain.copy_(noise_norm / action_norm.clamp(min=1e-12))

        noise.register_hook(record_gain)
        stats = {"bptt/q_mean": q.detach().mean(), "bptt/q_std": q.detach().std(),
                 "bptt/noise_grad_norm": noise_norm, "bptt/action_grad_norm": action_norm, "bptt/chain_gain": gain}
        return loss, stats
