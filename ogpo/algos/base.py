"""The method interface (`Method`) and what every fine-tuning method shares (`Algorithm`): the acting policy and
its EMA target, the critic ensemble and its TD update, optimisers, and (de)serialisation. A method file only adds
its actor update (and overrides what else differs); its registry entry (`registry.py`) says what it is."""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING, ClassVar, Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from ogpo import OGPOError
from ogpo.algos.registry import ALGORITHMS, method_spec
from ogpo.buffers import ReplayBuffer, SequenceBatch
from ogpo.config import RunConfig
from ogpo.critics import CriticEnsemble, aggregate, critic_loss, ema_update, pick, random_head_min, score_candidates, td_target
from ogpo.encoders import augment_frames
from ogpo.policies import GenerativePolicy
from ogpo.policies.base import Actor, ConditionalMLP, set_hidden_precision
from ogpo.train.timing import PhaseTimer
from ogpo.train.value_probe import ValueProbe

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


COMPILE_MIN_ENV_STEPS = 20_000
"""`train.compile auto` compiles CPU runs of at least this many env steps: inductor takes about a minute per run (and
per resume) here, and the compiled learner saves 8-10 ms per env step at the cpu preset (benchmarks/whole_loop.py)."""


def resolve_compile(how: str, env_steps: int, device: torch.device) -> str:
    """`train.compile` as run: auto is inductor on CPU for runs of at least COMPILE_MIN_ENV_STEPS env steps, else none."""
    if how != "auto":
        return how
    return "inductor" if device.type == "cpu" and env_steps >= COMPILE_MIN_ENV_STEPS else "none"


def compile_networks(algo: "Algorithm", how: str) -> None:
    """Compile `algo` in place (`train.compile`): every policy and critic network, and with inductor also each
    loss of the update named in `algo.compiled_losses` as one whole graph.

    A whole loss graph (chain sampling, critic scoring, log-probs and the loss, and their backward) lets inductor
    fuse the elementwise work between the matmuls (SiLU, LayerNorm, bf16 casts, the Gaussian log-prob), which
    dominates the small cpu-preset networks; compiling the networks alone does not fuse across them.
    `fallback_random` keeps eager's random-number streams inside the graphs, so a compiled run draws the same
    noise as an eager one. `nn.Module.compile` keeps parameter names, so checkpoints, EMA updates and optimisers
    are unaffected. A call site whose batch size changes (acting on however many envs finished their chunk) is
    recompiled with dynamic shapes; past torch's recompile limit (8) a site would fall back to eager. EXPO, whose
    candidates call the networks at the most shapes, compiled each at most 5 times in a toy-pointmaze run.
    "cudagraphs" is inductor's reduce-overhead mode on the networks: it also captures CUDA graphs, which removes the
    per-kernel launch cost that dominates these small MLPs on a GPU.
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
    if how == "inductor":
        import torch._inductor.config

        torch._inductor.config.fallback_random = True
        for name in algo.compiled_losses:
            setattr(algo, name, torch.compile(getattr(algo, name)))


def concat_batches(a: SequenceBatch, b: SequenceBatch) -> SequenceBatch:
    def joined(name: str) -> Tensor | None:
        first, second = getattr(a, name), getattr(b, name)
        return None if first is None else torch.cat([first, second])  # frames are absent from both or neither

    return SequenceBatch(*(joined(name) for name in SequenceBatch.__dataclass_fields__))


@runtime_checkable
class Method(Actor, Protocol):
    """What the rest of ogpo calls on a fine-tuning method: the online loop (train/online.py), evaluation, the
    offline critic pretraining, checkpoints and exports. `Algorithm` implements it on the shared off-policy core;
    a method subclasses it (or another method) and overrides what differs. What a method *is* (the policy and
    observation kinds it takes, whether it has a Q critic, its offline critic pretraining) is its registry entry
    (`registry.py`), which callers read instead of asking the method object.

    The loop, per chunk of env steps: `act` on every running env's observation, step the envs, store the steps in
    the replay buffer (made by `make_replay`), then `observe` the chunk; after the warm-up, `update` `train.utd`
    times per env step. Evaluation samples `evaluation_policy()` (an `Actor`), and the acting rule itself through
    `sample`, as `act` without its side effects.
    """

    cfg: RunConfig
    device: torch.device
    policy: GenerativePolicy
    """The GCP being fine-tuned (the BC checkpoint's network)."""
    timer: PhaseTimer
    """Seconds of the update's parts; the online loop times its own phases on it too (train/timing.py)."""
    critic_updates: int
    """Updates so far (logged as `train/updates`)."""

    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        """The rollout acting rule: normalised obs [n, O] (image tasks: their frames [n, V, Hi, Wi, 3]; None for
        state tasks, the only ones a method that learns from states takes) -> normalised action chunks [n, D]."""

    def observe(self, chunk: ChunkSteps, replay: ReplayBuffer) -> None:
        """Each executed chunk, after `act` and after its steps entered `replay`, before `update`."""

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor | float]:
        """One update (critic, and on its schedule actor) from `replay`; the metrics it logs, averaged per log row
        over the updates that report each ({} when it had nothing to learn from yet)."""

    def make_replay(self, num_rows: int, capacity: int, obs_dim: int, act_dim: int,
                    frame_shape: tuple[int, ...] | None = None) -> ReplayBuffer:
        """The online loop's replay buffer: one row per training env, plus the demonstrations' row if kept."""

    def evaluation_policy(self) -> Actor:
        """What `eval/*` scores: a GCP of the method, or the method itself (as it acts)."""

    def value_probe(self) -> ValueProbe | None:
        """A fresh Q-vs-Monte-Carlo probe (`q_vs_mc/*`) of its target critic on what `evaluation_policy()` just
        sampled; None without a Q of what it executes (DPPO's V(s))."""

    def pretrain_critic_update(self, demos: ReplayBuffer) -> dict[str, Tensor]:
        """One offline critic update on the demonstrations (train/critic_pretrain.py), for a method whose registry
        entry names `critic_pretrain_steps`."""

    def modules(self) -> dict[str, nn.Module]:
        """Its networks by name; each is a checkpoint group of its own (`state_groups`)."""

    def acting_modules(self) -> tuple[str, ...]:
        """The names of `modules()` that `act` and `evaluation_policy()` read: what a policy export keeps."""

    def state_dict(self) -> dict:
        """Everything a resumed run needs: one entry per name of `modules()` (its network's state) and the rest
        (optimisers, counters, a method's own data), which checkpoints keep as the group "algo"."""

    def load_state_dict(self, state: dict) -> None:
        """Restore what `state_dict` returned."""


def state_groups(algo: Method) -> dict[str, dict]:
    """`algo.state_dict()` as checkpoint groups: one per network of `modules()` (evaluation and export read those
    alone), then "algo" with the rest."""
    state = algo.state_dict()
    return {**{name: state.pop(name) for name in algo.modules()}, "algo": state}


def load_state_groups(algo: Method, groups: dict[str, dict]) -> None:
    """Restore `algo` from the checkpoint groups `state_groups` wrote."""
    algo.load_state_dict({**groups["algo"], **{name: groups[name] for name in algo.modules()}})


class Algorithm:
    """The shared core of every method (`Method`): the EMA policy acts, by best-of-N under the target critic; the
    critic ensemble learns by TD; the actor update is the method's (`update_actor`).

    An Algorithm is also an `Actor` (`sample`, `horizon`): methods that do not act with their EMA policy alone
    (best-of-N, noise or edit policies) are evaluated as they act.
    """

    compiled_losses: ClassVar[tuple[str, ...]] = ("td_loss",)
    """Methods returning a loss that `train.compile inductor` compiles as one graph each (`compile_networks`)."""

    def __init__(self, policy: GenerativePolicy, cfg: RunConfig, device: torch.device | str = "cpu"):
        self.cfg, self.device = cfg, torch.device(device)
        self.policy = policy.to(self.device)
        self.policy_target = copy.deepcopy(self.policy).requires_grad_(False)
        """The EMA (old) policy: it acts, samples the TD targets' next actions and OGPO's chains."""
        # An image task's critics get their own encoder (critic.obs image), read the actor's encoder features
        # (shared: the online critic the online actor's, the target critic the EMA actor's), or the full state.
        critic_obs = cfg.critic.obs if policy.encoder is not None else "full_state"
        self.critic: CriticEnsemble | None = CriticEnsemble(
            policy.obs_dim, policy.chunk_dim, cfg.critic,
            policy.encoder.fresh_copy() if critic_obs == "image" else None,
            policy.encoder.out_dim if critic_obs == "shared" else None).to(self.device)
        """The Q ensemble; None for a method without one (its registry entry's `q_critic`: DPPO)."""
        self.critic_target: CriticEnsemble | None = copy.deepcopy(self.critic).requires_grad_(False)
        if critic_obs == "shared":
            self.critic.read_features_of(self.policy.encoder)
            self.critic_target.read_features_of(self.policy_target.encoder)
        # Fused AdamW updates all tensors in one kernel (2-3x faster than the per-parameter loop on CPU too).
        self.critic_opt: torch.optim.Optimizer | None = torch.optim.AdamW(
            self.critic.parameters(), lr=cfg.critic.lr, weight_decay=cfg.critic.weight_decay, fused=True)
        self.actor_opt = torch.optim.AdamW(self.policy.parameters(), lr=cfg.actor.lr, weight_decay=0.0, fused=True)
        self.critic_grad_clip = 0.0
        """Gradient-norm clip of the critic's TD steps; 0: none (DSRL's code clips at 1)."""
        self.critic_updates = 0
        self.actor_updates = 0
        self.timer = PhaseTimer()
        """Seconds of the update's parts (`update/critic`, `update/critic_success`, `update/actor`); the online
        loop times its own phases on the same timer (`train/timing.py`)."""

    @torch.no_grad()
    def act(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
            frames: Tensor | None = None) -> Tensor:
        """Normalised obs [n, O] -> normalised action chunks [n, D] from the EMA (old) policy: the best of
        `actor.act_best_of_n` samples under the target critic, each ranked by the min over `actor.act_heads`
        randomly drawn heads (the authors' best_of_n with subsample_bon), in one batched chain and critic call."""
        a = self.cfg.actor
        if a.act_best_of_n <= 1:
            return self.policy_target.sample(obs, mode, generator, frames=frames)
        candidates = self.policy_target.sample_chain(obs, a.act_best_of_n, mode, generator, with_log_prob=False,
                                                     frames=frames).actions
        q = random_head_min(score_candidates(self.critic_target, obs, candidates, frames), a.act_heads, generator)
        return pick(candidates, q.argmax(-1))

    def sample(self, obs: Tensor, mode: str = "sde", generator: torch.Generator | None = None,
               frames: Tensor | None = None) -> Tensor:
        """The acting rule as an `Actor` (evaluation of `eval_acting/*`); a method whose `act` keeps state for
        `observe` (DSRL, DPPO) samples without it."""
        return self.act(obs, mode, generator, frames)

    @property
    def horizon(self) -> int:
        return self.policy.horizon

    def evaluation_policy(self) -> Actor:
        """What the main evaluation samples: the online or EMA GCP (`train.eval_policy`), so a checkpoint's policy
        network reproduces the evaluated policy. Methods that act and are evaluated through more than a GCP (noise
        or edit policies, DPPO) return themselves."""
        return self.policy if self.cfg.train.eval_policy == "online" else self.policy_target

    def value_probe(self) -> ValueProbe | None:
        """The target critic's aggregated Q of each sampled chunk, against the per-step discounted return, where the
        critic scores (state, action chunk) pairs (the registry's `has_chunk_critic`)."""
        if not method_spec(self.cfg.train.algo).has_chunk_critic(self.cfg):
            return None
        c = self.cfg.critic
        return ValueProbe(lambda obs, chunks, frames=None: aggregate(self.critic_target(obs, chunks, frames),
                                                                     c.target_aggregation),
                          c.discount, self.cfg.train.success_bonus)

    def acting_modules(self) -> tuple[str, ...]:
        """The networks (names of `modules()`) that `act` (the rollout acting rule) and `evaluation_policy()` read:
        what a policy export keeps (deploy.py). Here the EMA policy, with the target critic when best-of-N ranks
        its samples, and the evaluated GCP; the online critic only learns. A method that acts through more than a
        GCP names its own."""
        used = {"policy_target", "policy" if self.cfg.train.eval_policy == "online" else "policy_target"}
        if self.cfg.actor.act_best_of_n > 1:
            used.add("critic_target")
        return tuple(name for name in self.modules() if name in used)

    def make_replay(self, num_rows: int, capacity: int, obs_dim: int, act_dim: int,
                    frame_shape: tuple[int, ...] | None = None) -> ReplayBuffer:
        """The online loop's replay buffer (`frame_shape`: image tasks keep each step's frames too); a method whose
        buffer keeps more per step (Cal-QL: Monte-Carlo returns) returns its own."""
        return ReplayBuffer(num_rows, capacity, obs_dim, act_dim, self.device, frame_shape=frame_shape)

    def observe(self, chunk: ChunkSteps, replay: ReplayBuffer) -> None:
        """Called by the online loop with every executed chunk (after `act`, before `update`); off-policy methods
        learn from the replay buffer instead and ignore it. On-policy methods (DPPO) keep their rollouts here."""

    def target_next_q(self, next_obs: Tensor, next_frames: Tensor | None = None) -> tuple[Tensor, str]:
        """Target-critic values [M', B] of the next action chunk and how to combine the heads (no autograd)."""
        c = self.cfg.critic
        next_actions = self.policy_target.sample(next_obs, c.target_sample_mode, frames=next_frames)
        return self.critic_target(next_obs, next_actions, next_frames), c.target_aggregation

    def augment(self, frames: Tensor | None) -> Tensor | None:
        """DrQ's random shift of a training batch's frames (`policy.image_shift` pixels); None stays None."""
        return augment_frames(frames, self.cfg.policy.image_shift)

    def pretrain_critic_update(self, demos: ReplayBuffer) -> dict[str, Tensor]:
        """One TD step on a batch of demonstration sequences (train/critic_pretrain.py; counters untouched): QC's
        offline phase. Cal-QL's is its calibrated CQL step."""
        c = self.cfg.critic
        return self.td_step(demos.sample(c.batch_size, self.policy.horizon, c.discount))

    def bootstrap(self, batch: SequenceBatch) -> Tensor:
        """The TD target's factor on the next value [B]: gamma^L * (1 - terminal) (EXPO's code: gamma once)."""
        return batch.bootstrap

    @property
    def success_min_steps(self) -> int:
        """Successful steps the success buffer needs before it is used: `actor.success_min_steps`, or with -1 the
        authors' rule, what one update round samples from it plus one chunk (paper preset: 256*1+4). Their UTD is
        a whole number of batches drawn at once; below 1 an update still draws a whole batch, so the rule never
        opens on fewer steps than one batch (cpu preset: 128*1+4, not 128*0.25+4, which one short success met)."""
        a = self.cfg.actor
        if a.success_min_steps >= 0:
            return max(1, a.success_min_steps)
        return math.ceil(a.bc_batch_size * max(1.0, self.cfg.train.utd)) + self.policy.horizon

    def success_ready(self, replay: ReplayBuffer) -> bool:
        return replay.num_successful >= self.success_min_steps

    def critic_uses_success(self, replay: ReplayBuffer, how: str) -> bool:
        c = self.cfg.critic
        return self.cfg.actor.critic_on_success and c.success_batch == how and self.success_ready(replay)

    def sample_critic_batch(self, replay: ReplayBuffer) -> SequenceBatch:
        """Replay batch; with `critic.success_batch` half (and OGPO+'s critic_on_success) half of it comes from
        the success buffer once that is ready."""
        c = self.cfg.critic
        if not self.critic_uses_success(replay, "half"):
            return replay.sample(c.batch_size, self.policy.horizon, c.discount)
        half = c.batch_size // 2
        return concat_batches(replay.sample(c.batch_size - half, self.policy.horizon, c.discount),
                              replay.sample(half, self.policy.horizon, c.discount, successful_only=True))

    def update_critic(self, replay: ReplayBuffer) -> dict[str, float]:
        """One TD step on `sample_critic_batch`; with `critic.success_batch` extra, a second full TD step on a
        success-buffer batch once it is ready (the authors' use_success_buffer_q; only the first is logged)."""
        c = self.cfg.critic
        with self.timer("update/critic"):
            metrics = self.td_step(self.sample_critic_batch(replay))
        if self.critic_uses_success(replay, "extra"):
            with self.timer("update/critic_success"):
                self.td_step(replay.sample(c.batch_size, self.policy.horizon, c.discount, successful_only=True))
        self.critic_updates += 1
        return metrics

    def td_loss(self, batch: SequenceBatch) -> tuple[Tensor, Tensor, Tensor]:
        """The critics' TD loss on `batch`, their values q [M, B] and the targets [B]."""
        with torch.no_grad():
            next_q, how = self.target_next_q(batch.next_obs, self.augment(batch.next_images))
            target = td_target(batch.reward_sum, self.bootstrap(batch), next_q, how)
        # the privileged (full-state) critic ignores frames, so they are not augmented for it
        frames = self.augment(batch.images) if batch.images is not None and self.critic.reads_frames else None
        q = self.critic(batch.obs, batch.actions, frames)  # [M, B]
        return critic_loss(q, target), q, target

    def td_step(self, batch: SequenceBatch) -> dict[str, Tensor]:
        """One TD gradient step of the critics on `batch`, then the target EMA."""
        c = self.cfg.critic
        loss, q, target = self.td_loss(batch)
        check_finite("critic loss", loss)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.critic_grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.critic_grad_clip)
        self.critic_opt.step()
        ema_update(self.critic_target, self.critic, c.tau)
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

    def update_actor(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        """The method's actor step from `replay`, and its metrics."""
        raise NotImplementedError

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        """One critic update, and after `actor.critic_warmup_updates` an actor update on every
        `train.actor_update_every`-th call."""
        since_warmup = self.critic_updates - self.cfg.actor.critic_warmup_updates
        with_actor = since_warmup >= 0 and since_warmup % self.cfg.train.actor_update_every == 0
        metrics = self.update_critic(replay)
        if with_actor:
            with self.timer("update/actor"):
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


def make_algorithm(policy: GenerativePolicy, cfg: RunConfig, device: torch.device | str = "cpu",
                   training: bool = True) -> Algorithm:
    """The method `cfg.train.algo` names (its registry entry) around `policy`; `training` False (evaluation,
    export) leaves it uncompiled. A policy kind or an image task the method does not take is refused here."""
    name, spec = cfg.train.algo, method_spec(cfg.train.algo)
    if cfg.policy.kind not in spec.policies:
        raise OGPOError(f"--algo {name} does not take a {cfg.policy.kind} policy; it accepts "
                        f"{', '.join(spec.policies)}")
    if policy.encoder is not None and "frames" not in spec.observations:
        image_methods = [other for other, entry in ALGORITHMS.items() if "frames" in entry.observations]
        raise OGPOError(f"{name} learns from state vectors only, and this task observes camera frames; fine-tune "
                        f"image tasks with {', '.join(image_methods[:-1])} or {image_methods[-1]}")
    algo = spec.cls(policy, cfg, device)
    for module in algo.modules().values():
        set_hidden_precision(module, cfg.train.precision, algo.device)
    if training:
        compile_networks(algo, resolve_compile(cfg.train.compile, cfg.train.env_steps, algo.device))
    return algo
