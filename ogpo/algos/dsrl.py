"""DSRL (diffusion steering, Wagenmaker et al.): the GCP is frozen, and a tanh-Gaussian SAC policy pi_W(w | s)
picks its initial noise w in [-s, s]^D (s = `dsrl.noise_action_scale`); the executed chunk is a = GCP(s, w), the
deterministic (ODE) denoising of w. pi_W maximises Q_W(s, w) - alpha * log pi_W(w|s), alpha auto-tuned to the
target entropy (log-probs of the unscaled tanh noise, as SB3). Two variants (`dsrl.variant`):

- `noise` (DSRL's code, the authors' runs): the critic is Q_W(s, w) itself, trained by TD on the executed
  transitions in noise space, (s, w, chunk reward, s' after the chunk, terminal), kept in a chunk buffer of
  its own that `observe` fills; the chunk reward is the max of its steps' rewards (`dsrl.chunk_reward`, their
  runner), the target y = R + gamma^H (1 - terminal) Q_W'(s', w'), w' ~ pi_W(s').
- `na` (noise aliasing, DSRL-NA): an action critic Q_A(s, a) (the shared ensemble) trained by TD on replay
  chunks, a' = GCP(s', w'), and a noise critic Q_W regressed head by head onto Q_A(s, GCP(s, w)) for random
  noise w ~ N(0, I) clipped to the box on half of each batch and pi_W's own noise on the other half. It aliases
  all noises that map to the same action, which lets Q_W learn from action-space data.

TD targets and the actor use the min over `dsrl.num_min_qs` random heads, or with 0 every head by
`critic.target_aggregation` (the authors: the mean of 10); `dsrl.backup_entropy` subtracts alpha log pi_W(w'|s')
(SB3's soft backup; the authors' code has none). The authors ran 4 updates per chunk on square (1 per env step)
with noise bound 1.0 and tau 0.05 (the task defaults), gradients clipped to norm 1 (`dsrl.grad_clip`), and
evaluate with a draw of pi_W (`dsrl.eval_noise sample`). The paper's verdict: the actions never leave the base
policy's support, so DSRL only works where the base already covers good actions.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.algos.base import check_finite
from ogpo.algos.sac import OffPolicyBaseline, SACTrainer, TanhGaussian, ensemble_value, select_heads
from ogpo.buffers import ReplayBuffer, SequenceBatch, with_success_bonus
from ogpo.critics import CriticEnsemble, aggregate, critic_loss
from ogpo.train.value_probe import ValueProbe

_CHUNK_FIELDS = ("obs", "noise", "reward", "bootstrap", "next_obs")


class DSRL(OffPolicyBaseline):
    name = "dsrl"

    def __init__(self, policy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        self.policy.requires_grad_(False)  # the base GCP never changes
        d, c = cfg.dsrl, cfg.critic
        dim = policy.chunk_dim
        self.noise_space = d.variant == "noise"
        self.noise_policy = TanhGaussian(policy.obs_dim, dim, c.hidden_dim, c.num_layers, d.noise_action_scale,
                                         d.init_temperature).to(self.device)
        self.sac = SACTrainer(self.noise_policy, d.sac_lr, d.target_entropy * dim, grad_clip=d.grad_clip)
        self.extra_modules["noise_policy"] = self.noise_policy
        self.extra_optimizers.update(self.sac.optimizers("noise_policy"))
        self.sampled_noise = torch.zeros(0, dim, device=self.device)  # [B, D] of the last `sample`
        if self.noise_space:  # `critic` is Q_W(s, w): the noise has the chunk's size
            self.critic_grad_clip = d.grad_clip
            capacity = max(1, cfg.train.buffer_capacity // policy.horizon)
            self.chunks = {k: torch.zeros((capacity, *shape), device=self.device) for k, shape in
                           (("obs", (policy.obs_dim,)), ("noise", (dim,)), ("reward", ()), ("bootstrap", ()),
                            ("next_obs", (policy.obs_dim,)))}
            self.num_chunks = 0  # ever stored; slot = index % capacity
            self._pending: tuple[Tensor, Tensor] | None = None
        else:
            self.noise_critic = CriticEnsemble(policy.obs_dim, dim, c).to(self.device)
            self.noise_critic_opt = torch.optim.AdamW(self.noise_critic.parameters(), lr=c.lr,
                                                      weight_decay=c.weight_decay, fused=True)
            self.extra_modules["noise_critic"] = self.noise_critic
            self.extra_optimizers["noise_critic_opt"] = self.noise_critic_opt

    @torch.no_grad()
    def steer(self, obs: Tensor, noise: Tensor) -> Tensor:
        """The frozen GCP's chunk [B, D] for initial noise [B, D] (deterministic ODE denoising)."""
        return self.policy.denoise(obs, noise, "ode")

    @torch.no_grad()
    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
               frames: Tensor | None = None) -> Tensor:
        """GCP(s, w): w ~ pi_W(s) when exploring (`sde`); for `ode` (evaluation) a draw too, or with
        `dsrl.eval_noise mode` pi_W's mode s*tanh(mu)."""
        self.sampled_noise = self._noise(obs, mode, generator)  # [B, D]: what the noise critic's probe scores
        return self.steer(obs, self.sampled_noise)

    def _noise(self, obs: Tensor, mode: str, generator: torch.Generator | None) -> Tensor:
        deterministic = mode == "ode" and self.cfg.dsrl.eval_noise == "mode"
        return self.noise_policy(obs, deterministic=deterministic, generator=generator)[0]

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        """As `sample`; in the noise variant the rollout's noises are kept for `observe`."""
        noise = self._noise(obs, mode, generator)
        if self.noise_space and mode == "sde":
            self._pending = (obs.detach().clone(), noise.clone())
        return self.steer(obs, noise)

    def evaluation_policy(self) -> "DSRL":
        return self  # the steered GCP, as it acts

    def value_probe(self) -> ValueProbe | None:
        """Noise variant: Q_W' of the noise each evaluated chunk was denoised from, against the return in its own
        chunk-level reward and discount (`chunk_returns_to_go`); NA: the action critic's probe."""
        if not self.noise_space:
            return super().value_probe()
        c = self.cfg.critic

        def q(obs: Tensor, chunks: Tensor, frames: Tensor | None = None) -> Tensor:
            if len(self.sampled_noise) != len(obs):
                raise OGPOError("DSRL's value probe scores the noises of its last `sample` call, of "
                                f"{len(self.sampled_noise)} states, not {len(obs)}: call sample first")
            return aggregate(self.critic_target(obs, self.sampled_noise), c.target_aggregation)

        return ValueProbe(q, c.discount, self.cfg.train.success_bonus, chunk_reward=self.cfg.dsrl.chunk_reward)

    def acting_modules(self) -> tuple[str, ...]:
        return ("policy", "noise_policy")  # the frozen GCP steered by the noise policy, acting and evaluated

    def observe(self, chunk, replay: ReplayBuffer | None = None) -> None:
        """Noise variant: store each stepping env's executed chunk as one noise-space transition; its next state is
        the replay buffer's (normalised) next observation of the chunk's last step."""
        if not self.noise_space or self._pending is None:
            return
        obs, noise = self._pending
        self._pending = None
        stepped = torch.as_tensor(chunk.stepped, device=self.device)  # [H, n]
        envs = stepped.any(0).nonzero().squeeze(1)
        if len(envs) == 0:
            return
        bonus = with_success_bonus(chunk.rewards, chunk.success, chunk.terminated, self.cfg.train.success_bonus)
        rewards = torch.as_tensor(bonus, device=self.device)[:, envs]  # [H, k]
        valid = stepped[:, envs]
        if self.cfg.dsrl.chunk_reward == "max":
            reward = rewards.masked_fill(~valid, -torch.inf).max(0).values
        else:
            discounts = self.cfg.critic.discount ** torch.arange(len(rewards), device=self.device)
            reward = (rewards * valid * discounts[:, None]).sum(0)
        terminated = (torch.as_tensor(chunk.terminated, device=self.device)[:, envs] & valid).any(0)
        steps = valid.sum(0)
        bootstrap = self.cfg.critic.discount ** steps.float() * (~terminated).float()
        last = (replay.count[envs] - 1) % replay.row_capacity
        slots = (self.num_chunks + torch.arange(len(envs), device=self.device)) % len(self.chunks["obs"])
        new = {"obs": obs[envs], "noise": noise[envs], "reward": reward, "bootstrap": bootstrap,
               "next_obs": replay.next_obs[envs, last]}
        for k in _CHUNK_FIELDS:
            self.chunks[k][slots] = new[k]
        self.num_chunks += len(envs)

    def target_next_q(self, next_obs: Tensor, next_frames: Tensor | None = None) -> tuple[Tensor, str]:
        d = self.cfg.dsrl
        noise, log_prob = self.noise_policy(next_obs)
        if self.noise_space:
            q = self.critic_target(next_obs, noise)  # [M, B]
        else:
            q = self.critic_target(next_obs, self.steer(next_obs, noise))
        if d.backup_entropy:
            q = q - self.noise_policy.alpha * log_prob  # the same shift on every head
        return select_heads(q, d.num_min_qs, self.cfg.critic.target_aggregation)

    def sample_chunks(self, batch_size: int) -> SequenceBatch:
        """Uniformly drawn noise-space transitions as a TD batch (actions = the noises)."""
        index = torch.randint(min(self.num_chunks, len(self.chunks["obs"])), (batch_size,), device=self.device)
        c = {k: v[index] for k, v in self.chunks.items()}
        horizon = torch.full((batch_size,), self.policy.horizon, device=self.device)
        return SequenceBatch(c["obs"], c["noise"], c["reward"], c["bootstrap"], c["next_obs"], horizon)

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        if self.noise_space and self.num_chunks < self.cfg.critic.batch_size:
            return {}  # not a batch of executed chunks yet
        return super().update(replay)

    def update_critic(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        if not self.noise_space:
            return super().update_critic(replay)
        metrics = self.td_step(self.sample_chunks(self.cfg.critic.batch_size))
        self.critic_updates += 1
        return metrics

    def distill_noise_critic(self, obs: Tensor) -> dict[str, Tensor]:
        """NA: regress Q_W(s, w) onto Q_A(s, GCP(s, w)) per head, for random noise and for pi_W's noise."""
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
        if self.noise_space:
            obs, stats, noise_critic = self.sample_chunks(self.cfg.actor.num_states).obs, {}, self.critic
        else:
            obs = replay.sample_obs(self.cfg.actor.num_states)
            stats, noise_critic = self.distill_noise_critic(obs), self.noise_critic
        stats.update(self.sac.update(obs, lambda noise: ensemble_value(
            noise_critic(obs, noise), d.num_min_qs, self.cfg.critic.target_aggregation)))
        self.actor_updates += 1
        return stats

    def state_dict(self) -> dict:
        state = super().state_dict()
        if self.noise_space:  # the chunk buffer is training data: a resumed run needs it
            used = min(self.num_chunks, len(self.chunks["obs"]))
            state["chunks"] = {k: v[:used].clone() for k, v in self.chunks.items()}
            state["counters"]["num_chunks"] = self.num_chunks
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        if self.noise_space:
            self.num_chunks = int(state["counters"]["num_chunks"])
            for k, v in state["chunks"].items():
                self.chunks[k][:len(v)] = v.to(self.device)
            self._pending = None
