r"""DPPO (Diffusion Policy Policy Optimization, Ren et al.): on-policy PPO over the two-level MDP.

The outer MDP steps once per executed action chunk (an "env step" here is one chunk, DPPO's multi-step
wrapper); inside it, each denoising step k of the chain that produced the chunk is a Gaussian action
x_{k+1} ~ N(step_mean(x_k, k | s), step_std[k]^2 I). DPPO runs PPO over both levels at once:

- Rollouts: every env acts with the *current* policy; `act` keeps each env's chain and `observe` the chunk's
  summed reward (DPPO's `reward_agg_method: sum`) and its termination / truncation. Envs that did not step in
  a chunk (idle while the loop drains for a checkpoint) add nothing. After `rollout_steps` x num_envs chunks
  (`rollout_steps` per env on average) `update` runs one PPO iteration and clears the rollout; on every other
  call it returns {} at once. Being on-policy, no replay sample is ever used for learning; the replay buffer
  is only read for the normalised next observation of each stored chunk (the bootstrap state).
- Critic: V(s), its own MLP and Adam, regressed onto the GAE returns (0.5 * squared error, DPPO's).
- Advantages: GAE(lambda, gamma) over chunks. delta_t = r_t + gamma * (1 - terminated_t) * V(s'_t) - V(s_t); the
  recursion stops at every episode end and at each env's last stored chunk, where it bootstraps with V(s')
  (truncation and rollout end) or 0 (termination). A time-limit end is not a terminal state here
  (`bootstrap_truncated`); DPPO's own code stops the bootstrap there too (`--dppo.bootstrap_truncated false`).
  With gamma 0.999 a never-succeeding state's value then approaches r / (1 - gamma), so V needs a few
  iterations to grow into it. Rewards are first divided by the running std of discounted reward sums (DPPO's
  `RunningRewardScaler`: gamma 0.99, clip +-10).
- Policy: each fine-tuned denoising step j of a chunk gets the chunk's advantage times
  `denoising_discount`^(steps after j) (DPPO's gamma_denoising), a ratio of its own (not the chain product)
  of per-dimension-averaged log-probs clamped per dimension to [-5, 2] (DPPO's), and a clip that grows
  exponentially from `clip_noisy` (earliest fine-tuned step) to `clip_final` (the step that emits the action).
  Advantages are standardised per minibatch. Minibatches are of chunks, each with all its fine-tuned steps.
  Old log-probs are recomputed at the start of the iteration with the unchanged policy (as DPPO does), so the
  first minibatch's ratios are exactly 1.
- Only the last `ft_steps` denoising steps are fine-tuned: as in DPPO (`actor` frozen, `actor_ft` trained),
  the earlier steps run a frozen copy of the BC network (`base_policy`), so they carry no loss and do not
  drift. A policy with at most `ft_steps` steps is fine-tuned whole and needs no copy.

There is no Q critic, no EMA actor and no replay learning: the shared `Algorithm.update` (critic TD step) is
replaced entirely. The acting policy is the composite (base steps, then fine-tuned steps), so evaluation goes
through the algorithm (`evaluation_policy` is the method itself). The paper's verdict: on-policy updates need fresh
rollouts and the effective horizon grows from T to K x T; OGPO+ reaches high success an order of magnitude
sooner in env steps.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError
from ogpo.algos.base import Algorithm, check_finite
from ogpo.algos.ogpo import ppo_clip_loss
from ogpo.buffers import ReplayBuffer
from ogpo.policies.base import GaussianChainPolicy, gaussian_log_prob, mlp

if TYPE_CHECKING:
    from ogpo.envs.vector import ChunkSteps

LOG_PROB_CLAMP = (-5.0, 2.0)
"""DPPO clamps every per-dimension log-prob to this range before averaging over dimensions."""
REWARD_SCALE_GAMMA = 0.99
"""Discount of the running reward sums whose std scales the rewards (DPPO's RunningRewardScaler default)."""
REWARD_CLIP = 10.0
"""Scaled rewards are clipped to +-this (RunningRewardScaler's cliprew)."""
EVAL_BATCH = 16_384
"""Rows per no-grad pass when evaluating V or old log-probs over a whole rollout."""

_ROLLOUT_KEYS = ("env", "obs", "latents", "reward", "terminated", "truncated", "time", "steps")


# --------------------------------------------------------------------------------------------------------------
# Pure math


def per_step_log_prob(policy: GaussianChainPolicy, obs: Tensor, latents: Tensor, first_step: int = 0,
                      per_dim: bool = False) -> Tensor:
    """Log-probs of consecutive denoising steps under `policy`, with autograd, never normalised.

    obs [B, O]; latents [B, S+1, D] hold latents first_step .. first_step+S, so step first_step + j maps
    latents[:, j] to latents[:, j+1]. Returns [B, S] (summed over dimensions) or [B, S, D] with `per_dim`.
    Summed over all K steps from first_step 0 it is the policy's `chain_log_prob` without normalisation.
    """
    steps = torch.arange(first_step, first_step + latents.shape[1] - 1, device=latents.device)
    mean = policy.step_mean(latents[:, :-1], steps, obs[:, None, :], stochastic=True)  # [B, S, D]
    log_prob = gaussian_log_prob(latents[:, 1:], mean, policy.step_std[steps][:, None])
    return log_prob if per_dim else log_prob.sum(-1)


def gae(rewards: Tensor, values: Tensor, next_values: Tensor, terminated: Tensor, cut: Tensor, gamma: float,
        lam: float) -> Tensor:
    """Generalised advantage estimates [T, ...] along dim 0 (time).

    delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t and
    A_t = delta_t + gamma * lam * (1 - cut_t) * A_{t+1}, where `cut` marks where the recursion stops (an
    episode end, terminated or truncated, or the last stored step); A after the last index is 0.
    """
    live = (~terminated.bool()).to(values.dtype)
    keep = (~cut.bool()).to(values.dtype)
    delta = rewards + gamma * live * next_values - values
    advantages = torch.zeros_like(delta)
    last = torch.zeros_like(delta[0])
    for t in reversed(range(delta.shape[0])):
        last = delta[t] + gamma * lam * keep[t] * last
        advantages[t] = last
    return advantages


def clip_schedule(num_steps: int, clip_noisy: float, clip_final: float, rate: float) -> Tensor:
    """Per fine-tuned step clip [S], from `clip_noisy` (first) to `clip_final` (last), exponential in the step
    (DPPO: base + (final - base) * (exp(rate * u) - 1) / (exp(rate) - 1), u = j / (S - 1); rate 0 is linear)."""
    if num_steps == 1:
        return torch.tensor([clip_final])
    u = torch.arange(num_steps, dtype=torch.float64) / (num_steps - 1)
    weight = u if rate == 0 else torch.expm1(rate * u) / math.expm1(rate)
    return (clip_noisy + (clip_final - clip_noisy) * weight).float()


def explained_variance(prediction: Tensor, target: Tensor) -> float:
    var = float(target.var(unbiased=False))
    return float("nan") if var == 0 else 1.0 - float((target - prediction).var(unbiased=False)) / var


# --------------------------------------------------------------------------------------------------------------
# The method


class DPPO(Algorithm):
    name = "dppo"

    def __init__(self, policy: GaussianChainPolicy, cfg, device="cpu"):
        super().__init__(policy, cfg, device)
        d = cfg.dppo
        if not isinstance(policy, GaussianChainPolicy):
            raise OGPOError("DPPO needs a policy whose denoising steps are Gaussian (flow or diffusion)")
        for name in ("rollout_steps", "epochs", "batch_size", "ft_steps"):
            if getattr(d, name) < 1:
                raise OGPOError(f"dppo.{name} must be at least 1, got {getattr(d, name)}")
        policy.check_log_prob_defined()
        # No Q critic (its registry entry: q_critic False) and no EMA target: it acts with the current policy. The
        # shared constructor's ensemble is dropped here rather than not built, because its initialisation draws
        # from the torch RNG that the value network and the rollouts below continue (seeded runs stay as they were).
        self.critic = self.critic_target = self.critic_opt = None
        self.policy_target = self.policy
        self.num_envs = cfg.train.num_envs
        self.ft_steps = min(d.ft_steps, policy.num_steps)
        self.first_ft = policy.num_steps - self.ft_steps
        self.base_policy = (copy.deepcopy(self.policy).requires_grad_(False) if self.first_ft > 0 else None)
        self.value = mlp(policy.obs_dim, d.value_hidden_dim, d.value_num_layers, 1).to(self.device)
        self.actor_opt = torch.optim.AdamW(self.policy.parameters(), lr=d.actor_lr, weight_decay=0.0, fused=True)
        self.value_opt = torch.optim.AdamW(self.value.parameters(), lr=d.critic_lr, weight_decay=0.0, fused=True)
        self.clip = clip_schedule(self.ft_steps, d.clip_noisy, d.clip_final, d.clip_rate).to(self.device)
        self.step_discount = (d.denoising_discount ** torch.arange(self.ft_steps - 1, -1, -1, dtype=torch.float64)
                              ).float().to(self.device)  # [S], 1 at the final step
        self.iterations = 0
        self.env_steps_used = 0
        self.env_time = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)  # steps observed per env
        # Running reward scaler: discounted reward sums per env and the running moments of those sums.
        self.reward_ret = torch.zeros(self.num_envs, dtype=torch.float64, device=self.device)
        self.reward_prev_done = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self.reward_moments = torch.tensor([0.0, 1.0, 1e-4], dtype=torch.float64, device=self.device)  # mean, var, n
        self._pending: tuple[Tensor, Tensor] | None = None
        self._clear_rollout()

    # ---------------------------------------------------------------------------------------------------- acting

    @torch.no_grad()
    def sample_latents(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None) -> Tensor:
        """One chain per observation [B, K+1, D]: the frozen base network for the first K - ft_steps steps, the
        fine-tuned policy for the rest (all steps when nothing is frozen: the policy's own `sample_chain`)."""
        if mode not in ("sde", "ode"):
            raise ValueError(f"sampling mode must be 'sde' or 'ode', got {mode!r}")
        if self.base_policy is None:
            return self.policy.sample_chain(obs, 1, mode, generator, with_log_prob=False).latents[:, 0]
        shape = (obs.shape[0], self.policy.chunk_dim)
        noise_clip = self.policy.cfg.noise_clip
        x = torch.randn(shape, device=obs.device, generator=generator)
        latents = [x]
        for k in range(self.policy.num_steps):
            net = self.base_policy if k < self.first_ft else self.policy
            x = net.step_mean(x, k, obs, stochastic=mode == "sde")
            if mode == "sde":
                noise = torch.randn(shape, device=obs.device, generator=generator)
                if noise_clip > 0:
                    noise = noise.clamp(-noise_clip, noise_clip)
                x = x + net.step_std[k] * noise
            latents.append(x)
        return torch.stack(latents, 1)

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        """Chunks [n, D] from the current policy; in `sde` mode the chains are kept for `observe`."""
        latents = self.sample_latents(obs, mode, generator)
        if mode == "sde":
            self._pending = (obs.detach().clone(), latents[:, self.first_ft:].clone())
        return latents[:, -1].clamp(-1.0, 1.0)

    @torch.no_grad()
    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
               frames: Tensor | None = None) -> Tensor:
        """Evaluation: the same composite policy as `act`, without touching the rollout."""
        return self.sample_latents(obs, mode, generator)[:, -1].clamp(-1.0, 1.0)

    def evaluation_policy(self) -> "DPPO":
        return self  # the composite of frozen base and fine-tuned steps

    def acting_modules(self) -> tuple[str, ...]:
        return tuple(name for name in self.modules() if name != "value")  # V(s) only trains the policy

    # ---------------------------------------------------------------------------------------------------- rollout

    def _clear_rollout(self) -> None:
        self._rollout: dict[str, list[Tensor]] = {k: [] for k in _ROLLOUT_KEYS}
        self._stored = 0

    def _rollout_tensors(self) -> dict[str, Tensor]:
        """The stored rollout as one tensor per field (empty with the right trailing shape when nothing is stored)."""
        empty = {"env": (torch.long, ()), "obs": (torch.float32, (self.policy.obs_dim,)),
                 "latents": (torch.float32, (self.ft_steps + 1, self.policy.chunk_dim)),
                 "reward": (torch.float32, ()), "terminated": (torch.bool, ()), "truncated": (torch.bool, ()),
                 "time": (torch.long, ()), "steps": (torch.long, ())}
        return {k: torch.cat(v) if v else torch.zeros((0, *empty[k][1]), dtype=empty[k][0], device=self.device)
                for k, v in self._rollout.items()}

    @property
    def rollout_full(self) -> bool:
        return self._stored >= self.cfg.dppo.rollout_steps * self.num_envs

    def observe(self, chunk: ChunkSteps, replay: ReplayBuffer | None = None) -> None:
        """Store each stepping env's chunk: its chain (from the preceding `act`), summed reward and end flags."""
        if self._pending is None:
            raise OGPOError("DPPO.observe got a chunk without a preceding act(obs, 'sde'): the rollout needs the "
                            "chain that produced each executed chunk")
        obs, latents = self._pending
        self._pending = None
        stepped = np.asarray(chunk.stepped, dtype=bool)  # [H, n]
        if stepped.shape[1] != self.num_envs or obs.shape[0] != self.num_envs:
            raise OGPOError(f"DPPO was built for train.num_envs={self.num_envs} envs, got a chunk of "
                            f"{stepped.shape[1]} envs acted on {obs.shape[0]} observations")
        steps = stepped.sum(0)  # [n]
        self._end_at_previous_chunk([i for i in chunk.faulted if steps[i] == 0])
        active = np.flatnonzero(steps > 0)
        if len(active) == 0:
            return
        reward = np.where(stepped, chunk.rewards, 0.0).sum(0, dtype=np.float64)[active]
        terminated = (np.asarray(chunk.terminated, dtype=bool) & stepped).any(0)[active]
        truncated = (np.asarray(chunk.truncated, dtype=bool) & stepped).any(0)[active]
        dev = self.device
        index = torch.as_tensor(active, device=dev)
        self.env_time[index] += torch.as_tensor(steps[active], device=dev)
        new = {"env": index, "obs": obs[index], "latents": latents[index],
               "reward": torch.as_tensor(reward, dtype=torch.float32, device=dev),
               "terminated": torch.as_tensor(terminated, device=dev),
               "truncated": torch.as_tensor(truncated, device=dev),
               "time": self.env_time[index] - 1, "steps": torch.as_tensor(steps[active], dtype=torch.long, device=dev)}
        for k, v in new.items():
            self._rollout[k].append(v)
        self._stored += len(active)

    def _end_at_previous_chunk(self, envs: list[int]) -> None:
        """A simulator fault ended these envs' episodes before their chunk took a step: each episode ends, truncated,
        with the env's latest chunk in the rollout (if it is still in this rollout)."""
        for env in envs:
            for envs_k, truncated_k in zip(reversed(self._rollout["env"]), reversed(self._rollout["truncated"])):
                hit = (envs_k == env).nonzero()
                if len(hit):
                    truncated_k[hit[0, 0]] = True
                    break

    def _next_obs(self, replay: ReplayBuffer, env: Tensor, time: Tensor) -> Tensor:
        """Normalised observation after each stored chunk, read from the replay rows the loop fills in step."""
        n = self.num_envs
        if replay.num_rows < n or not torch.equal(replay.count[:n].to(self.device), self.env_time):
            raise OGPOError("DPPO reads each chunk's next observation from the replay buffer, which must hold every "
                            "step the method observed (one row per training env, filled by the online loop); its "
                            f"step counts {replay.count[:n].tolist()} differ from the observed "
                            f"{self.env_time.tolist()}")
        if bool((self.env_time[env] - time > replay.row_capacity).any()):
            raise OGPOError(f"the replay rows ({replay.row_capacity} steps each) are shorter than one DPPO rollout; "
                            "raise train.buffer_capacity or lower dppo.rollout_steps")
        return replay.next_obs[env.to(replay.device), (time % replay.row_capacity).to(replay.device)].to(self.device)

    @torch.no_grad()
    def _batched(self, fn, *tensors: Tensor) -> Tensor:
        return torch.cat([fn(*(t[i:i + EVAL_BATCH] for t in tensors)) for i in range(0, len(tensors[0]), EVAL_BATCH)])

    def _v(self, obs: Tensor) -> Tensor:
        return self.value(obs).squeeze(-1)

    def _ft_log_prob(self, obs: Tensor, latents: Tensor) -> Tensor:
        """DPPO's per-step log-prob [B, S] of the fine-tuned steps: per-dim, clamped, averaged over dims."""
        return per_step_log_prob(self.policy, obs, latents, self.first_ft, per_dim=True).clamp(*LOG_PROB_CLAMP).mean(-1)

    def _scale_rewards(self, reward: Tensor, done: Tensor, valid: Tensor) -> tuple[Tensor, float]:
        """Running reward scaling on the padded [T, n] rollout; updates the scaler's state."""
        rets = torch.zeros_like(reward, dtype=torch.float64)
        for t in range(reward.shape[0]):
            ret = reward[t].double() + REWARD_SCALE_GAMMA * self.reward_ret * (~self.reward_prev_done)
            self.reward_ret = torch.where(valid[t], ret, self.reward_ret)
            self.reward_prev_done = torch.where(valid[t], done[t], self.reward_prev_done)
            rets[t] = self.reward_ret
        batch = rets[valid]
        mean, var, count = self.reward_moments.tolist()
        b_mean, b_var, b_count = float(batch.mean()), float(batch.var(unbiased=False)), len(batch)
        delta, total = b_mean - mean, count + b_count
        m2 = var * count + b_var * b_count + delta**2 * count * b_count / total
        self.reward_moments = torch.tensor([mean + delta * b_count / total, m2 / (total - 1), total],
                                           dtype=torch.float64, device=self.device)
        scale = 1.0 / math.sqrt(float(self.reward_moments[1]) + 1e-8)
        return (reward * scale).clamp(-REWARD_CLIP, REWARD_CLIP), scale

    # ---------------------------------------------------------------------------------------------------- update

    def advantages(self, data: dict[str, Tensor], replay: ReplayBuffer) -> dict[str, Tensor]:
        """The rollout `data` (as `_rollout_tensors` gives it) grouped by env, chronological within each env, with
        `values` V(s), `advantages` (GAE over each env's chunks, reward-scaled if configured) and `returns`.
        Updates the running reward scaler."""
        d, n, num = self.cfg.dppo, self.num_envs, len(data["env"])
        # Group by env, chronological within each (transitions were appended in time order).
        order = torch.argsort(data["env"] * num + torch.arange(num, device=self.device))
        data = {k: v[order] for k, v in data.items()}
        env = data["env"]
        counts = torch.bincount(env, minlength=n)
        pos = torch.arange(num, device=self.device) - (torch.cumsum(counts, 0) - counts)[env]
        horizon = int(counts.max())
        done = data["terminated"] | data["truncated"]
        cut = done | (pos == counts[env] - 1)  # episode ends and each env's last stored chunk
        values = self._batched(self._v, data["obs"])
        next_values = self._batched(self._v, self._next_obs(replay, env, data["time"]))

        def padded(x: Tensor, fill=0) -> Tensor:  # [N] -> [T, n], time-major per env
            out = torch.full((horizon, n), fill, dtype=x.dtype, device=self.device)
            out[pos, env] = x
            return out

        reward = padded(data["reward"])
        scale = 1.0
        if d.reward_scale:
            valid = padded(torch.ones(num, dtype=torch.bool, device=self.device), False)
            reward, scale = self._scale_rewards(reward, padded(done, False), valid)
        no_bootstrap = data["terminated"] if d.bootstrap_truncated else done
        advantages = gae(reward, padded(values), padded(next_values), padded(no_bootstrap, False),
                         padded(cut, True), d.gamma, d.gae_lambda)[pos, env]
        return {**data, "values": values, "advantages": advantages, "returns": advantages + values,
                "reward_scale": torch.tensor(scale)}

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor | float]:
        """One PPO iteration once the rollout is full (then the rollout is cleared); {} on every other call."""
        if not self.rollout_full:
            return {}
        d = self.cfg.dppo
        data = self.advantages(self._rollout_tensors(), replay)
        self._clear_rollout()
        num, values, advantages, returns = len(data["env"]), data["values"], data["advantages"], data["returns"]
        obs, latents = data["obs"], data["latents"]
        old_log_prob = self._batched(self._ft_log_prob, obs, latents)  # [N, S]
        rollout_steps = int(data["steps"].sum())
        self.env_steps_used += rollout_steps

        train_actor = self.iterations >= d.critic_warmup_iters
        size = min(d.batch_size, num)
        num_batches = max(1, num // d.batch_size)  # DPPO drops the remainder of each epoch's permutation
        sums: dict[str, float] = {}
        minibatches = 0
        stop = False
        for _ in range(d.epochs):
            perm = torch.randperm(num, device=self.device)
            for b in range(num_batches):
                idx = perm[b * size:(b + 1) * size]
                stats = self._value_step(obs[idx], returns[idx])
                if train_actor:
                    stats.update(self._policy_step(obs[idx], latents[idx], old_log_prob[idx], advantages[idx]))
                for k, v in stats.items():
                    sums[k] = sums.get(k, 0.0) + v
                minibatches += 1
                if train_actor and d.target_kl > 0 and stats["dppo/approx_kl"] > d.target_kl:
                    stop = True
                    break
            if stop:
                break
        self.iterations += 1
        metrics: dict[str, Tensor | float] = {k: v / minibatches for k, v in sums.items()}
        metrics.update({
            "dppo/env_steps_used": float(self.env_steps_used), "dppo/rollout_env_steps": float(rollout_steps),
            "dppo/rollout_chunks": float(num), "dppo/iterations": float(self.iterations),
            "dppo/minibatches": float(minibatches), "dppo/explained_variance": explained_variance(values, returns),
            "dppo/value_mean": float(values.mean()), "dppo/return_mean": float(returns.mean()),
            "dppo/advantage_std": float(advantages.std()) if num > 1 else 0.0,
            "dppo/reward_scale": float(data["reward_scale"]),
            "actor/lr": self.actor_opt.param_groups[0]["lr"],
        })
        return metrics

    def _value_step(self, obs: Tensor, returns: Tensor) -> dict[str, float]:
        loss = 0.5 * (self._v(obs) - returns).pow(2).mean()
        check_finite("DPPO value loss", loss)
        self.value_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.value_opt.step()
        self.critic_updates += 1
        return {"dppo/value_loss": loss.item()}

    def policy_loss(self, obs: Tensor, latents: Tensor, old_log_prob: Tensor, advantages: Tensor
                    ) -> tuple[Tensor, dict[str, float]]:
        """Clipped surrogate over the fine-tuned steps of a minibatch of chunks: obs [B, O], latents
        [B, S+1, D] (from the first fine-tuned step on), old per-step log-probs [B, S], chunk advantages [B]."""
        if self.cfg.dppo.normalize_advantages and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        step_adv = advantages[:, None] * self.step_discount  # [B, S]
        log_prob = self._ft_log_prob(obs, latents)
        loss, ratio, clipped = ppo_clip_loss(log_prob, old_log_prob, step_adv, self.clip)
        with torch.no_grad():
            log_ratio = log_prob - old_log_prob
            approx_kl = ((log_ratio.exp() - 1) - log_ratio).mean()
        return loss, {"dppo/pg_loss": loss.item(), "dppo/clip_frac": float(clipped), "dppo/approx_kl": float(approx_kl),
                      "dppo/ratio_dev": float((ratio.detach() - 1).abs().mean())}

    def _policy_step(self, obs: Tensor, latents: Tensor, old_log_prob: Tensor, advantages: Tensor) -> dict[str, float]:
        loss, stats = self.policy_loss(obs, latents, old_log_prob, advantages)
        check_finite("DPPO policy loss", loss)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.actor.grad_clip)
        self.actor_opt.step()
        self.actor_updates += 1
        stats["actor/grad_norm"] = float(grad_norm)
        return stats

    # ---------------------------------------------------------------------------------------------------- state

    def modules(self) -> dict[str, torch.nn.Module]:
        mods = {"policy": self.policy, "value": self.value}
        if self.base_policy is not None:
            mods["base_policy"] = self.base_policy
        return mods

    def state_dict(self) -> dict:
        # The loop checkpoints at episode boundaries, which can fall mid-rollout: the partial rollout is saved so a
        # resumed run continues the same PPO iteration.
        return {
            **{name: m.state_dict() for name, m in self.modules().items()},
            "actor_opt": self.actor_opt.state_dict(), "value_opt": self.value_opt.state_dict(),
            "counters": {"critic_updates": self.critic_updates, "actor_updates": self.actor_updates,
                         "iterations": self.iterations, "env_steps_used": self.env_steps_used},
            "rollout": self._rollout_tensors(), "env_time": self.env_time.clone(),
            "reward_scaler": {"ret": self.reward_ret.clone(), "prev_done": self.reward_prev_done.clone(),
                              "moments": self.reward_moments.clone()},
        }

    def load_state_dict(self, state: dict) -> None:
        for name, m in self.modules().items():
            m.load_state_dict(state[name])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.value_opt.load_state_dict(state["value_opt"])
        counters = state["counters"]
        self.critic_updates, self.actor_updates = int(counters["critic_updates"]), int(counters["actor_updates"])
        self.iterations, self.env_steps_used = int(counters["iterations"]), int(counters["env_steps_used"])
        self.env_time = state["env_time"].to(self.device, torch.long).clone()
        scaler = state["reward_scaler"]
        self.reward_ret = scaler["ret"].to(self.device, torch.float64).clone()
        self.reward_prev_done = scaler["prev_done"].to(self.device, torch.bool).clone()
        self.reward_moments = scaler["moments"].to(self.device, torch.float64).clone()
        self._clear_rollout()
        rollout = state["rollout"]
        if len(rollout["env"]):
            for k in _ROLLOUT_KEYS:
                self._rollout[k].append(rollout[k].to(self.device))
            self._stored = len(rollout["env"])
        self._pending = None
