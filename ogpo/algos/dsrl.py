"""DSRL (diffusion steering, Wagenmaker et al.), noise-aliasing variant DSRL-NA.

The GCP is frozen. A tanh-Gaussian SAC policy pi_W(w | s) picks the GCP's initial noise w in
[-s, s]^D (s = `dsrl.noise_action_scale`), and the executed chunk is a = GCP(s, w), the deterministic (ODE)
denoising of w. Two critics:

- action critic Q_A(s, a) = the shared chunked ensemble, trained by TD on replay chunks; the next chunk is
  a' = GCP(s', w'), w' ~ pi_W(s'), with SB3's soft backup (minus alpha * log pi_W(w'|s')) when
  `dsrl.backup_entropy`;
- noise critic Q_W(s, w), an ensemble of the same shape, regressed head by head onto Q_A(s, GCP(s, w)) for
  random noise w ~ N(0, I) clipped to the box on half of each batch (DSRL's code uses only these) and pi_W's
  own noise on the other half, so Q_W is also accurate where the actor queries it. It aliases all noises that
  map to the same action, which is what lets Q_W be learnt from action-space data.

Each actor update takes one distillation step, then one SAC step of pi_W (DSRL: 10 distillation steps per 20
critic/actor steps): pi_W maximises Q_W(s, w) - alpha * log pi_W(w|s), alpha auto-tuned to the target entropy
(DSRL: 0; log-probs of the unscaled tanh noise, as SB3). TD targets and the actor use the min over
`dsrl.num_min_qs` randomly drawn heads (DSRL: min of 2 critics). DSRL's code
runs 20 updates per env step (`--train.utd 20`), batch 256, lr 3e-4, tau 0.005, 3x2048 nets; here the SAC
head has the critic's width and depth (`critic.hidden_dim`, `critic.num_layers`). The paper's verdict: the
actions never leave the base policy's support, so DSRL only works where the base already covers good actions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ogpo.algos.base import check_finite
from ogpo.algos.sac import OffPolicyBaseline, SACTrainer, TanhGaussian, ensemble_value, select_heads
from ogpo.buffers import ReplayBuffer
from ogpo.critics import CriticEnsemble, critic_loss


class DSRL(OffPolicyBaseline):
    name = "dsrl"

    def __init__(self, policy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        self.policy.requires_grad_(False)  # the base GCP never changes
        d, c = cfg.dsrl, cfg.critic
        dim = policy.chunk_dim
        self.noise_policy = TanhGaussian(policy.obs_dim, dim, c.hidden_dim, c.num_layers, d.noise_action_scale,
                                         d.init_temperature).to(self.device)
        self.sac = SACTrainer(self.noise_policy, d.sac_lr, d.target_entropy * dim)
        self.noise_critic = CriticEnsemble(policy.obs_dim, dim, c).to(self.device)
        self.noise_critic_opt = torch.optim.AdamW(self.noise_critic.parameters(), lr=c.lr, weight_decay=c.weight_decay,
                                                  fused=True)
        self.extra_modules.update(noise_policy=self.noise_policy, noise_critic=self.noise_critic)
        self.extra_optimizers.update(noise_critic_opt=self.noise_critic_opt, **self.sac.optimizers("noise_policy"))

    @torch.no_grad()
    def steer(self, obs: Tensor, noise: Tensor) -> Tensor:
        """The frozen GCP's chunk [B, D] for initial noise [B, D] (deterministic ODE denoising)."""
        return self.policy.denoise(obs, noise, "ode")

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        """GCP(s, w): w ~ pi_W(s) when exploring (`sde`), w = its mode s*tanh(mu) for `ode` (greedy evaluation)."""
        noise, _ = self.noise_policy(obs, deterministic=mode == "ode", generator=generator)
        return self.steer(obs, noise)

    def target_next_q(self, next_obs: Tensor) -> tuple[Tensor, str]:
        d = self.cfg.dsrl
        noise, log_prob = self.noise_policy(next_obs)
        q = self.critic_target(next_obs, self.steer(next_obs, noise))  # [M, B]
        if d.backup_entropy:
            q = q - self.noise_policy.alpha * log_prob  # the same shift on every head
        return select_heads(q, d.num_min_qs, self.cfg.critic.target_aggregation)

    def distill_noise_critic(self, obs: Tensor) -> dict[str, Tensor]:
        """Regress Q_W(s, w) onto Q_A(s, GCP(s, w)) per head, for random noise and for pi_W's noise."""
        scale = self.cfg.dsrl.noise_action_scale
        half = len(obs) // 2
        with torch.no_grad():
            random_noise = torch.randn(half, self.policy.chunk_dim, device=obs.device).clamp(-scale, scale)
            policy_noise, _ = self.noise_policy(obs[half:])
            noise = torch.cat([random_noise, policy_noise])
            target = self.critic(obs, self.steer(obs, noise))  # [M, B]
        q = self.noise_critic(obs, noise)
        loss = critic_loss(q, target)
        check_finite("noise critic loss", loss)
        self.noise_critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.noise_critic_opt.step()
        return {"dsrl/noise_critic_loss": loss.detach()}

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        d = self.cfg.dsrl
        obs = replay.sample_obs(self.cfg.actor.num_states)
        stats = self.distill_noise_critic(obs)
        stats.update(self.sac.update(obs, lambda noise: ensemble_value(
            self.noise_critic(obs, noise), d.num_min_qs, self.cfg.critic.target_aggregation)))
        self.actor_updates += 1
        return stats
