"""Typed run configuration: one dataclass per component, presets by name, and a CLI built from the fields.

Every field carries a one-line docstring (the string literal right after it); `add_config_arguments` reads
those docstrings from the source so they become the `--help` text of the matching `--section.field` flag.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import inspect
import json
import tomllib
from dataclasses import asdict, dataclass, field, fields
from functools import cache
from typing import Any, get_type_hints

from ogpo import OGPOError
from ogpo.algos.registry import ALGORITHMS, method_spec


@dataclass
class PolicyConfig:
    kind: str = "flow"
    """Generative policy type: flow (flow matching, SDE chains) or diffusion (DDPM, DDIM for ode)."""
    horizon: int = 4
    """Action chunk length H executed open-loop per policy call."""
    denoising_steps: int = 10
    """Number K of denoising (Euler) steps per action."""
    hidden_dim: int = 512
    """Width of the policy MLP (velocity or epsilon network)."""
    num_layers: int = 4
    """Hidden layers of the policy MLP."""
    time_embed_dim: int = 32
    """Size of the sinusoidal time embedding."""
    network: str = ""
    """Your velocity/epsilon network: package.module:factory(obs_dim, chunk_dim, cfg), net(x, t, obs); empty: ogpo's MLP."""
    sigma: float = 0.05
    """Tapered SDE noise level: per-step std is sigma*sqrt(1-t_k)."""
    clip_intermediate: bool = True
    """Clip every SDE step's mean to [-1, 1] (reference default)."""
    clip_ode: bool = False
    """Also clip every intermediate ODE step to [-1, 1]; the authors run the ODE unclipped (only the final action is)."""
    noise_clip: float = 3.0
    """Clip SDE noise draws to +-this many stds (0 disables)."""
    normalize_log_prob: bool = True
    """Divide chain log-probs by K*D (per-dim, per-step ratio); false gives the paper's plain product."""
    min_std: float = 0.1
    """Lower clip of the diffusion step std for sampling and log-probs (DPPO)."""
    obs_norm: str = "none"
    """Observation normalisation fit on the demos at BC time: none (raw, authors), std (mean/std) or minmax ([-1, 1])."""
    obs_clip: float = 0.0
    """Clip normalised observations to +-this (0: no clip), so states far off the demos stay bounded inputs."""
    image_embed_dim: int = 64
    """Image tasks: size of the IMPALA encoder's frame embedding the network conditions on, beside proprioception."""
    image_shift: int = 4
    """Image tasks: DrQ random-shift augmentation of the frames in every training batch, in pixels (0: none)."""
    frame_stack: int = 1
    """Image tasks: observe the frames of the last this many states, oldest first (1: the current frames only)."""


@dataclass
class CriticConfig:
    num_critics: int = 10
    """Ensemble size M."""
    hidden_dim: int = 512
    """Width of each critic MLP."""
    num_layers: int = 4
    """Hidden layers of each critic MLP."""
    layer_norm: bool = True
    """LayerNorm after every hidden layer."""
    lr: float = 4.5e-5
    """Critic learning rate online, constant (authors: their online optimisers are rebuilt at ppo_lr 4.5e-5)."""
    weight_decay: float = 1e-5
    """AdamW weight decay of the critics."""
    batch_size: int = 256
    """Replay transitions per critic update."""
    tau: float = 0.05
    """EMA rate of the target critics."""
    discount: float = 0.99
    """Per-env-step discount gamma (chunk bootstrap uses gamma^H)."""
    target_aggregation: str = "mean"
    """How TD targets and actor scores combine the ensemble: mean or min."""
    target_sample_mode: str = "sde"
    """How the EMA actor samples next actions for TD targets: sde or ode."""
    success_batch: str = "extra"
    """With actor.critic_on_success: extra (a second full TD update on a success batch, authors) or half (half of each batch)."""
    obs: str = "image"
    """Image tasks: what the critics see: image (their own encoder), shared (the actor's encoder, not trained by TD) or full_state (privileged)."""


@dataclass
class ActorConfig:
    lr: float = 4.5e-5
    """Peak actor learning rate."""
    lr_warmup: int = 2000
    """Linear warm-up updates of the actor learning rate."""
    lr_decay: int = 50000
    """Cosine decay length (updates) after the warm-up."""
    lr_end: float = 2e-5
    """Actor learning rate after the cosine decay."""
    grad_clip: float = 1000.0
    """Actor gradient-norm clip."""
    num_states: int = 256
    """N_batch replay states per actor update."""
    group_size: int = 32
    """N_group denoising chains per state."""
    clip_eps: float = 0.01
    """PPO clip epsilon on the chain ratio."""
    tau: float = 0.005
    """EMA rate of the target (old) actor that samples chains and acts."""
    critic_warmup_updates: int = 0
    """Critic updates before the first actor update, so the actor follows a critic that has learnt the start's values (0: from the first)."""
    advantage: str = "vanilla"
    """Advantage over the ensemble: vanilla (aggregate then centre) or conservative (sign consensus)."""
    extraction: str = "ppo"
    """Policy extraction: ppo (clipped surrogate) or best_of_n (clone each state's top-scored chain)."""
    drop_negative: bool = False
    """Ablation: zero out negative advantages."""
    group_std_norm: bool = False
    """Ablation: divide advantages by the group std (GRPO style)."""
    bc_weight: float = 0.0
    """lambda_BC of the success-buffer cloning loss (OGPO+ uses 1.0)."""
    bc_batch_size: int = 256
    """Success-buffer transitions per cloning term."""
    critic_on_success: bool = False
    """Train the critics on success-buffer batches too (OGPO+), as critic.success_batch says."""
    success_min_steps: int = -1
    """The success buffer feeds cloning and critic batches once it holds this many steps; -1: bc_batch_size*max(1, UTD)+H (authors')."""
    act_best_of_n: int = 8
    """Rollout chunks are the best of this many EMA-actor SDE samples under the target critic (authors: 8; 1: one sample)."""
    act_heads: int = 2
    """Best-of-N ranks by the min over this many target heads drawn per candidate (authors' subsample_bon: 2; 0: all)."""


@dataclass
class PretrainConfig:
    num_demos: int = 200
    """Demonstration episodes to generate when no file is given."""
    max_steps: int = 500_000
    """Maximum BC gradient steps."""
    batch_size: int = 256
    """BC batch size."""
    lr: float = 3e-4
    """BC learning rate (AdamW)."""
    eval_every: int = 5000
    """BC gradient steps between evaluations."""
    eval_episodes: int = 50
    """Evaluation episodes per clip-BC check."""
    clip_threshold: float = 0.45
    """Stop BC once evaluated success reaches this (weak start); <=0 or >1 trains for max_steps."""
    clip_ceiling: float = 0.5
    """An evaluation above this overshot the weak start: roll back to the previous one and evaluate twice as often."""
    clip_rollbacks: int = 3
    """Most rollbacks; an overshoot after them is reported as `bc_overshoot` and handled by `accept_overshoot`."""
    accept_overshoot: bool = False
    """After the last rollback, keep an overshooting checkpoint (true: ogpo before 2026-12-21) instead of the
    previous evaluation's, below the threshold (false), so the start never exceeds the ceiling on its own check."""
    confirm_episodes: int = 0
    """Before clip-BC hands over a clipped start, evaluate it on this many fresh episodes (initial states no check
    saw); above the ceiling, step back to the previous check below the threshold and confirm that. 0: off."""


@dataclass
class TrainConfig:
    task: str = "cube-single"
    """Task name (see `ogpo tasks`)."""
    algo: str = "ogpo+"
    """Fine-tuning method (`ogpo algos` describes each)."""
    seed: int = 0
    """Seed of networks, sampling and environment resets."""
    device: str = "cpu"
    """Torch device (cpu or cuda)."""
    num_envs: int = 32
    """Training environments stepped together."""
    env_steps: int = 2_000_000
    """Online environment steps to fine-tune for."""
    warmup_env_steps: int = 10_000
    """Environment steps collected before the first update."""
    utd: float = 1.0
    """Critic updates per environment step."""
    actor_update_every: int = 1
    """One actor update per this many critic updates."""
    buffer_capacity: int = 2_000_000
    """Replay capacity in environment steps."""
    demos_in_buffer: bool = False
    """Put the demonstrations into the online replay buffer (off in the paper's setting)."""
    eval_every: int = 10_000
    """Environment steps between evaluations."""
    eval_episodes: int = 64
    """Episodes per evaluation."""
    endpoint_eval_episodes: int = 0
    """Episodes of the evaluations at env step 0 and at the end of the budget, the start and final figures (0: train.eval_episodes); the others' seeds are a subset of theirs."""
    eval_envs: int = 32
    """Parallel environments used by evaluation."""
    env_workers: int = -1
    """Worker processes stepping the envs: -1 auto (one per core for slow simulators such as robosuite), 0 none."""
    video_every: int = 0
    """Film evaluation episodes every this many env steps (MP4s under RUN/videos/<step>/, TensorBoard video/eval); 0 off."""
    video_episodes: int = 2
    """Episodes filmed per filmed evaluation (the first ones, the same initial states each time)."""
    env_fault_limit: int = 10
    """Simulator faults (PhysicsError, non-finite state, a dead env worker) tolerated per window before the run stops."""
    env_fault_window: int = 100
    """Episodes (training or evaluation, per env set) over which env_fault_limit counts faults."""
    eval_mode: str = "ode"
    """Sampling used by evaluation: ode or sde."""
    eval_policy: str = "online"
    """Network OGPO's evaluation samples: online (the actor being trained, authors) or ema (the target that acts)."""
    eval_acting: bool = True
    """Also evaluate the rollout acting rule (best-of-N SDE under the critic) as eval_acting/* metrics (authors)."""
    eval_acting_every: int = 0
    """Env steps between evaluations of the acting rule, at the next evaluation (0: at every one, authors); the start and the final evaluation always include it."""
    success_bonus: float = 0.0
    """Reward added on a step that reaches success and ends the episode, online and in demos (authors' robomimic: 5)."""
    checkpoint_every: int = 50_000
    """Environment steps between checkpoints (each at an episode boundary of every env)."""
    keep_checkpoints: int = 2
    """How many recent checkpoints to keep on disk."""
    log_every: int = 1000
    """Environment steps between training-metric rows."""
    threads: int = 0
    """torch CPU threads (0 keeps torch's default)."""
    precision: str = "fp32"
    """Hidden layers of policy and critic networks: fp32, bf16, or auto (bf16 where the device has native bf16)."""
    wandb: str = ""
    """Also log to this Weights & Biases project (empty: off); offline without credentials (`wandb sync` later)."""
    compile: str = "none"
    """none (eager); inductor: torch.compile the networks and each update's losses as whole graphs; cudagraphs: the networks with CUDA graphs (CUDA only); auto: inductor on CPU for runs of at least 20,000 env steps (compiling takes about a minute), else none."""


# Settings of the methods OGPO is compared with (REFERENCE.md section 4 gives their public code's defaults).
# Each method file under algos/ reads only its own section; the shared critic, actor schedule and policy
# settings above apply to every method.


@dataclass
class AWRConfig:
    variant: str = "symmetric"
    """Advantage weighting: symmetric exp(A/beta), asymmetric, or positive (only A > 0 is cloned)."""
    beta: float = 1.0
    """Temperature beta of the weights exp(A/beta)."""
    max_weight: float = 20.0
    """Upper clamp of the advantage weights."""
    num_samples: int = 16
    """Monte-Carlo (t, eps) draws of each sampled action's flow-matching loss."""
    normalize: bool = True
    """Divide the weights by their batch mean (reference code), so beta sets relative weights, not the step size."""
    sample_mode: str = "ode"
    """How the EMA policy draws the N_group weighted actions per state: ode (reference code) or sde (OGPO's chains)."""


@dataclass
class FPOConfig:
    num_samples: int = 16
    """Monte-Carlo (t, eps) draws of the conditional flow-matching loss per action."""
    per_sample: bool = True
    """One clipped ratio per (t, eps) draw (FPO++, reference default); false averages the loss gap over draws first."""
    loss_clamp: float = 4.0
    """Clip each CFM loss to [0, this] before differencing (<=0 disables)."""
    diff_clamp: float = 5.0
    """Clip the CFM loss difference (the log-ratio) to +-this."""
    huber_delta: float = 0.0
    """0: squared-error CFM loss (FPO); >0: Huber loss with this delta (reference FPO++ scripts use 1.0)."""
    sample_mode: str = "ode"
    """How the EMA policy draws the N_group scored actions per state: ode (reference code) or sde (OGPO's chains)."""


@dataclass
class BPTTConfig:
    mode: str = "ode"
    """Chain the Q gradient is backpropagated through: ode (deterministic) or sde."""
    num_samples: int = 4
    """Initial noises per replay state whose Q is maximised (reference bptt_num_samples)."""
    critic: str = "online"
    """Critic to differentiate: online (DDPG-style) or target (reference code); heads combined as target_aggregation."""


@dataclass
class QCConfig:
    best_of_n: int = 32
    """Samples per state ranked by Q for acting and for TD targets (QC's scripts: 32; square 8)."""
    candidate_mode: str = "ode"
    """How the BC actor samples those candidates: ode (QC's code, from fresh noise) or sde."""
    clone: str = "replay"
    """What the BC actor clones: replay (all data, the QC paper) or success (the success buffer once ready, else replay; the authors' square)."""
    critic_pretrain_steps: int = -1
    """TD steps of the critic on the demonstrations before going online (QC's code trains it during BC): -1 as many as the BC start took, 0 none."""
    evaluate: str = "bc"
    """What eval/* scores: bc (the plain ODE of the BC flow, as QC's code logs) or best_of_n (as it acts; eval_acting/* always does)."""


@dataclass
class DSRLConfig:
    noise_action_scale: float = 1.5
    """Magnitude bound of the SAC policy's action in the GCP's initial-noise space."""
    sac_lr: float = 3e-4
    """Adam learning rate of the noise policy and of its entropy temperature (DSRL: 3e-4)."""
    init_temperature: float = 1.0
    """Initial SAC entropy temperature alpha, then tuned automatically (SB3 default 1.0)."""
    target_entropy: float = 0.0
    """SAC target entropy per noise dimension, of the unscaled tanh action (DSRL: 0)."""
    num_min_qs: int = 2
    """TD targets and the noise policy use the min over this many random critic heads (DSRL: min of 2); 0: all heads by critic.target_aggregation."""
    backup_entropy: bool = True
    """Subtract alpha * log pi(w'|s') in the TD target (SB3's soft backup, which DSRL runs on)."""
    variant: str = "noise"
    """noise: one critic Q(s, w) on executed (state, noise, chunk reward, next state) transitions (DSRL's code, the authors'); na: noise aliasing (an action critic on replay chunks, a distilled noise critic)."""
    chunk_reward: str = "max"
    """variant noise: a chunk's reward from its steps' rewards: max (the authors' runner) or sum (discounted, as the action critic's)."""
    grad_clip: float = 1.0
    """Gradient-norm clip of the noise policy and (variant noise) of the critic (DSRL's code: 1.0); 0: none."""
    eval_noise: str = "sample"
    """What evaluation feeds the GCP: sample (a draw of the noise policy, the authors' eval) or mode (s*tanh(mu))."""


@dataclass
class EXPOConfig:
    edit_scale: float = 0.05
    """beta: bound of the Gaussian edit added to a base-policy action."""
    num_samples: int = 8
    """Base samples (and as many edited ones) ranked by Q when acting."""
    sac_lr: float = 3e-4
    """Adam learning rate of the edit policy and of its entropy temperature (EXPO: 3e-4)."""
    init_temperature: float = 1.0
    """Initial SAC entropy temperature alpha of the edit policy, then tuned automatically (EXPO: 1.0)."""
    target_entropy: float = -0.5
    """SAC target entropy per action-chunk dimension, of the unscaled tanh edit (RLPD/EXPO: -1/2)."""
    num_min_qs: int = 2
    """Acting and TD targets rank by the min over this many random target heads (EXPO: 2 of 10); 0: all heads by critic.target_aggregation."""
    edit_heads: int = 2
    """The edit policy maximises the min over this many random online heads (EXPO's code: 2); 0: all heads by critic.target_aggregation."""
    edit_inputs: str = "base_samples"
    """Base chunks the edit policy trains on: base_samples (the EMA base policy's samples at replay states, EXPO's code) or replay (replay chunks)."""
    entropy_of: str = "scaled"
    """Log-probs the temperature targets: scaled (of the edit beta*tanh(u), EXPO's code) or unit (of tanh(u), a target within reach)."""
    evaluate: str = "base"
    """What eval/* scores: base (the EMA base GCP alone, as EXPO's code logs) or full (as it acts; eval_acting/* always does)."""
    chunk_discount: str = "per_step"
    """A chunk's bootstrap discount: per_step (gamma^H, as its H-step reward sum needs) or per_chunk (gamma once, EXPO's code)."""


@dataclass
class DPPOConfig:
    rollout_steps: int = 400
    """Action chunks per env (on average) collected with the current policy per PPO iteration (DPPO Square: 400)."""
    epochs: int = 10
    """PPO epochs over each rollout (DPPO: 10)."""
    batch_size: int = 10_000
    """Chunks per minibatch, each with all its fine-tuned denoising steps; a smaller rollout is one minibatch (DPPO: 10000)."""
    gamma: float = 0.999
    """Discount per chunk (one step of the outer MDP) in GAE (DPPO: 0.999)."""
    gae_lambda: float = 0.95
    """GAE lambda over chunks (DPPO: 0.95)."""
    denoising_discount: float = 0.99
    """A fine-tuned denoising step's advantage is the chunk's times this^(steps after it) (DPPO gamma_denoising; 1: all equal)."""
    ft_steps: int = 10
    """Fine-tune the last this many denoising steps; earlier ones run the frozen BC network (DPPO: 10 of 20; all if fewer)."""
    clip_noisy: float = 1e-3
    """PPO clip of the earliest (noisiest) fine-tuned denoising step (DPPO clip_ploss_coef_base)."""
    clip_final: float = 1e-2
    """PPO clip of the final denoising step (DPPO clip_ploss_coef)."""
    clip_rate: float = 3.0
    """Exponential rate of the clip schedule between the two (DPPO clip_ploss_coef_rate; 0: linear)."""
    actor_lr: float = 1e-5
    """AdamW learning rate of the fine-tuned policy, constant (DPPO robomimic: 1e-5)."""
    critic_lr: float = 1e-3
    """AdamW learning rate of the V(s) critic, constant (DPPO: 1e-3)."""
    value_hidden_dim: int = 256
    """Width of the V(s) MLP (DPPO: 256)."""
    value_num_layers: int = 3
    """Hidden layers of the V(s) MLP (DPPO: 3)."""
    critic_warmup_iters: int = 2
    """First PPO iterations that train only V(s) (DPPO robomimic: 2)."""
    normalize_advantages: bool = True
    """Standardise advantages within each minibatch (DPPO norm_adv)."""
    reward_scale: bool = True
    """Divide rewards by the running std of discounted reward sums, clipped to +-10 (DPPO reward_scale_running)."""
    target_kl: float = 1.0
    """End an iteration's epochs once a minibatch's approximate KL exceeds this (DPPO: 1; 0 disables)."""
    bootstrap_truncated: bool = True
    """Bootstrap GAE with V(final obs) at time-limit ends; false treats them as terminal, as DPPO's code does."""


@dataclass
class CalQLConfig:
    critic_pretrain_steps: int = 20_000
    """Offline Cal-QL critic updates on the demonstrations before fine-tuning, also WSRL's (Cal-QL/WSRL Adroit: 20k)."""
    alpha: float = 5.0
    """Weight of the CQL regulariser, offline and (calql) online (Cal-QL cql_min_q_weight: 5)."""
    num_actions: int = 10
    """Chunks per state of each kind in the regulariser: uniform, pi(s), pi(s') (Cal-QL cql_n_actions: 10)."""
    temperature: float = 1.0
    """Temperature of the regulariser's logsumexp (Cal-QL cql_temp: 1)."""
    calibrated: bool = True
    """Lower-bound the pushed-down policy Q-values by the Monte-Carlo return-to-go (Cal-QL); false: plain CQL."""
    mixing_ratio: float = 0.5
    """Fraction of each online calql critic batch drawn from the demonstrations (Cal-QL mixing_ratio: 0.5)."""


@dataclass
class WSRLConfig:
    utd: int = 4
    """Critic updates per update call, then one actor update: critic UTD = train.utd * this (WSRL --utd 4)."""


@dataclass
class RunConfig:
    preset: str = "paper"
    """Preset the run started from (cpu or paper)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    awr: AWRConfig = field(default_factory=AWRConfig)
    fpo: FPOConfig = field(default_factory=FPOConfig)
    bptt: BPTTConfig = field(default_factory=BPTTConfig)
    qc: QCConfig = field(default_factory=QCConfig)
    dsrl: DSRLConfig = field(default_factory=DSRLConfig)
    expo: EXPOConfig = field(default_factory=EXPOConfig)
    dppo: DPPOConfig = field(default_factory=DPPOConfig)
    calql: CalQLConfig = field(default_factory=CalQLConfig)
    wsrl: WSRLConfig = field(default_factory=WSRLConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "RunConfig":
        cfg = cls(preset=data.get("preset", "paper"))
        for section in SECTIONS:
            apply_overrides(cfg, {f"{section}.{k}": v for k, v in data.get(section, {}).items()})
        return cfg


SECTIONS = ("train", "policy", "critic", "actor", "pretrain", "awr", "fpo", "bptt", "qc", "dsrl", "expo", "dppo",
            "calql", "wsrl")
METHOD_SECTIONS = SECTIONS[5:]
"""Sections that only one method reads (shown in `ogpo finetune --help` under that method's name)."""

# The paper preset is the dataclass defaults (REFERENCE.md section 3). The CPU preset keeps the algorithm and
# shrinks compute so a 2-core machine fine-tunes cube-single in minutes.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {
        "train.num_envs": 8, "train.env_steps": 40_000, "train.warmup_env_steps": 2_000, "train.utd": 0.25,
        "train.actor_update_every": 1, "train.buffer_capacity": 200_000, "train.eval_every": 5_000,
        "train.eval_episodes": 25, "train.eval_envs": 10, "train.checkpoint_every": 10_000, "train.log_every": 500,
        "train.compile": "auto",
        "policy.hidden_dim": 256, "policy.num_layers": 3, "policy.denoising_steps": 5,
        "critic.hidden_dim": 256, "critic.num_layers": 3, "critic.num_critics": 5,
        "actor.num_states": 64, "actor.group_size": 8, "actor.lr": 1e-4, "actor.lr_warmup": 200,
        "actor.lr_decay": 10_000, "actor.lr_end": 3e-5, "actor.tau": 0.02, "actor.bc_batch_size": 128,
        "critic.batch_size": 256, "critic.tau": 0.05, "critic.lr": 3e-4,
        "pretrain.max_steps": 20_000, "pretrain.lr": 1e-4, "pretrain.eval_every": 250, "pretrain.eval_episodes": 50,
        "pretrain.num_demos": 100,
        # Bounded inputs off the demo manifold (measured on lift, README "where ogpo differs from the authors").
        "policy.obs_norm": "minmax", "policy.obs_clip": 2.0,
    },
}

CHOICES: dict[str, tuple[str, ...]] = {
    "train.eval_mode": ("ode", "sde"), "policy.kind": ("flow", "diffusion"),
    "critic.target_aggregation": ("mean", "min"), "critic.target_sample_mode": ("ode", "sde"),
    "critic.obs": ("image", "shared", "full_state"),
    "critic.success_batch": ("extra", "half"), "policy.obs_norm": ("none", "std", "minmax"),
    "train.eval_policy": ("online", "ema"), "train.precision": ("fp32", "bf16", "auto"),
    "actor.advantage": ("vanilla", "conservative"),
    "train.compile": ("none", "inductor", "cudagraphs", "auto"), "actor.extraction": ("ppo", "best_of_n"), "preset": tuple(PRESETS),
    "awr.variant": ("symmetric", "asymmetric", "positive"), "awr.sample_mode": ("ode", "sde"),
    "fpo.sample_mode": ("ode", "sde"), "bptt.mode": ("ode", "sde"), "bptt.critic": ("online", "target"),
    "dsrl.variant": ("noise", "na"), "dsrl.chunk_reward": ("max", "sum"), "dsrl.eval_noise": ("sample", "mode"),
    "qc.candidate_mode": ("ode", "sde"), "qc.clone": ("replay", "success"), "qc.evaluate": ("bc", "best_of_n"),
    "expo.edit_inputs": ("base_samples", "replay"), "expo.entropy_of": ("scaled", "unit"),
    "expo.evaluate": ("base", "full"), "expo.chunk_discount": ("per_step", "per_chunk"),
}
"""Allowed values of the string fields that have a fixed set; `train.algo`'s are the method registry's (`choices`)."""


def choices(key: str) -> tuple[str, ...] | None:
    """The allowed values of config key `key`, or None where any value of its type is allowed. `train.algo`'s are
    read from the method registry when asked, so a method registered at run time is accepted."""
    return tuple(ALGORITHMS) if key == "train.algo" else CHOICES.get(key)


# Allowed ranges (inclusive; None: unbounded) of the numeric fields a wrong sign or a zero would break,
# checked wherever a value is set (presets, TOML, flags, grids).
RANGES: dict[str, tuple[float | None, float | None]] = {
    **{f"train.{k}": (1, None) for k in ("num_envs", "env_steps", "actor_update_every", "buffer_capacity",
                                          "eval_every", "eval_episodes", "eval_envs", "env_fault_window",
                                          "checkpoint_every", "keep_checkpoints", "log_every")},
    **{f"train.{k}": (0, None) for k in ("warmup_env_steps", "utd", "endpoint_eval_episodes", "eval_acting_every",
                                          "video_every", "video_episodes", "env_fault_limit", "threads")},
    "train.env_workers": (-1, None),
    **{f"policy.{k}": (1, None) for k in ("horizon", "denoising_steps", "hidden_dim", "num_layers", "time_embed_dim",
                                           "image_embed_dim", "frame_stack")},
    **{f"policy.{k}": (0, None) for k in ("sigma", "noise_clip", "min_std", "obs_clip", "image_shift")},
    **{f"critic.{k}": (1, None) for k in ("num_critics", "hidden_dim", "num_layers", "batch_size")},
    "critic.lr": (0, None), "critic.weight_decay": (0, None), "critic.tau": (0, 1), "critic.discount": (0, 1),
    **{f"actor.{k}": (1, None) for k in ("num_states", "bc_batch_size", "act_best_of_n")},
    "actor.group_size": (2, None),  # the group mean is the baseline: one chain per state has no advantage
    **{f"actor.{k}": (0, None) for k in ("lr", "lr_warmup", "lr_decay", "lr_end", "grad_clip", "clip_eps",
                                          "critic_warmup_updates", "bc_weight", "act_heads")},
    "actor.tau": (0, 1), "actor.success_min_steps": (-1, None),
    **{f"pretrain.{k}": (1, None) for k in ("num_demos", "batch_size", "eval_every")},
    **{f"pretrain.{k}": (0, None) for k in ("max_steps", "lr", "eval_episodes", "clip_rollbacks", "confirm_episodes")},
}


def import_object(spec: str, what: str = "import",
                  hint: str = "give package.module:name, importable on PYTHONPATH") -> Any:
    """The object a `package.module:name` spec names (a task factory, a network factory, a method's class),
    imported; an OGPOError naming `what` and the spec, ending in `hint`, if it cannot be. (Here rather than in
    utils.py, which imports torch: the config resolves specs without it.)"""
    module_name, sep, name = spec.rpartition(":")
    if not sep or not module_name or not name:
        raise OGPOError(f"{what} {spec!r} is not of the form package.module:name; {hint}")
    try:
        return getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise OGPOError(f"{what} {spec!r}: cannot import {name!r} from module {module_name!r} ({err}); {hint}") from err


NETWORK_HINT = "give package.module:factory, importable on PYTHONPATH, with factory(obs_dim, chunk_dim, cfg) -> nn.Module"


def network_factory(spec: str) -> Any:
    """The function `policy.network` names, imported (where configs are built, so a typo is refused at once)."""
    factory = import_object(spec, "policy.network", NETWORK_HINT)
    if not callable(factory):
        raise OGPOError(f"policy.network {spec!r} names a {type(factory).__name__}, not a function; {NETWORK_HINT}")
    return factory


def check_range(key: str, value: Any) -> None:
    """An OGPOError naming `key` and its allowed range if `value` falls outside RANGES."""
    low, high = RANGES.get(key, (None, None))
    if (low is not None and value < low) or (high is not None and value > high):
        allowed = (f"between {low} and {high}" if low is not None and high is not None else
                   f"at least {low}" if low is not None else f"at most {high}")
        raise OGPOError(f"{key} must be {allowed}, got {value}")


def _convert(value: Any, kind: type, key: str) -> Any:
    if kind is bool and isinstance(value, str):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise OGPOError(f"{key}: expected true/false, got {value!r}")
    try:
        return kind(value)
    except (TypeError, ValueError) as err:
        raise OGPOError(f"{key}: expected {kind.__name__}, got {value!r}") from err


def apply_overrides(cfg: RunConfig, overrides: dict[str, Any]) -> RunConfig:
    """Set `section.field` keys on cfg in place, type-checked, with choices validated."""
    for key, value in overrides.items():
        if key == "preset":
            cfg.preset = _convert(value, str, key)
            continue
        section, _, name = key.partition(".")
        if section not in SECTIONS:
            raise OGPOError(f"unknown config key {key!r}; sections are {', '.join(SECTIONS)}")
        target = getattr(cfg, section)
        hints = get_type_hints(type(target))
        if name not in hints:
            raise OGPOError(f"unknown config key {key!r}; {section} has {', '.join(hints)}")
        converted = _convert(value, hints[name], key)
        allowed = choices(key)
        if allowed is not None and converted not in allowed:
            raise OGPOError(f"{key}: unknown value {converted!r}; choose one of {', '.join(allowed)}")
        check_range(key, converted)
        setattr(target, name, converted)
    return cfg


def build_config(preset: str = "cpu", task: str | None = None, algo: str | None = None,
                 overrides: dict[str, Any] | None = None) -> RunConfig:
    """Defaults -> preset -> task defaults for that preset -> the method's settings for that preset (its registry
    entry's switches, then its `by_preset` values) -> the task's defaults for that method and preset -> explicit
    overrides. The task is resolved (`get_task`: a `gym:` env is made and probed) and a `policy.network` factory
    imported, so a wrong one is refused here, before anything runs."""
    from ogpo.envs.registry import get_task

    if preset not in PRESETS:
        raise OGPOError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    cfg = RunConfig(preset=preset)
    apply_overrides(cfg, PRESETS[preset])
    overrides = dict(overrides or {})
    cfg.train.task = task or overrides.pop("train.task", cfg.train.task)
    apply_overrides(cfg, get_task(cfg.train.task).defaults.get(preset, {}))
    cfg.train.algo = algo or overrides.pop("train.algo", cfg.train.algo)
    apply_overrides(cfg, method_spec(cfg.train.algo).settings(preset))
    apply_overrides(cfg, get_task(cfg.train.task).algo_defaults.get(cfg.train.algo, {}).get(preset, {}))
    apply_overrides(cfg, overrides)
    if cfg.policy.network:
        network_factory(cfg.policy.network)
    return cfg


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Map each dataclass field to the docstring literal that follows it in the class body."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
            docs[node.target.id] = str(following.value.value)
    return docs


def add_config_arguments(parser: argparse.ArgumentParser, sections: tuple[str, ...] = SECTIONS,
                         task: str | None = None, algo: str | None = None, notes: dict[str, str] | None = None) -> None:
    """One `--section.field` flag per config field, help from its docstring, its allowed values (`choices`) and
    the value each preset resolves to for `task` and `algo` (the layering of `build_config`); unset flags stay
    None. `notes`: a line of help per section (its argument group's description)."""
    resolved = {}
    for preset in PRESETS:
        try:
            resolved[preset] = build_config(preset, task, algo)
        except OGPOError:  # an unknown --task / --algo: the parser reports it; help shows the plain defaults
            resolved[preset] = build_config(preset)
    where = f" for task {resolved['cpu'].train.task}, algo {resolved['cpu'].train.algo}"
    for section in sections:
        group = parser.add_argument_group(f"{section} options", (notes or {}).get(section))
        docs = field_docs(type(getattr(resolved["cpu"], section)))
        for f in fields(getattr(resolved["cpu"], section)):
            key = f"{section}.{f.name}"
            values = {preset: getattr(getattr(cfg, section), f.name) for preset, cfg in resolved.items()}
            default = ", ".join(f"{preset}: {value}" for preset, value in values.items())
            listed = choices(key)
            allowed = f" {{{','.join(listed)}}}" if listed else ""
            metavar = f.type.upper() if isinstance(f.type, str) else "V"
            group.add_argument(f"--{key}", dest=key, default=None, metavar=metavar,
                               help=f"{docs.get(f.name, '')}{allowed} (default {default}{where})")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if "." in k and v is not None}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(str(value))  # a TOML basic string: JSON's escapes are TOML's


def to_toml(cfg: RunConfig) -> str:
    """The resolved config as TOML (`ogpo config`), which `--config FILE` reads back."""
    lines = [f"preset = {_toml_value(cfg.preset)}"]
    for section in SECTIONS:
        lines += ["", f"[{section}]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in asdict(getattr(cfg, section)).items()]
    return "\n".join(lines) + "\n"


def overrides_from_toml(path: str) -> dict[str, Any]:
    """`section.field` overrides from a TOML file of `[section]` tables (and an optional top-level `preset`)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as err:
        raise OGPOError(f"--config {path}: cannot read it ({err.strerror})") from err
    except tomllib.TOMLDecodeError as err:
        raise OGPOError(f"--config {path} is not valid TOML: {err}") from err
    overrides: dict[str, Any] = {}
    for key, value in data.items():
        if key == "preset":
            overrides["preset"] = value
        elif key in SECTIONS and isinstance(value, dict):
            overrides.update({f"{key}.{name}": v for name, v in value.items()})
        else:
            raise OGPOError(f"--config {path}: unknown top-level key {key!r}; use [section] tables of "
                            f"{', '.join(SECTIONS)} (as `ogpo config` prints)")
    return overrides
