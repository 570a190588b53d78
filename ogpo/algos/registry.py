"""The method registry: one entry per `--algo` name, and everything the rest of ogpo knows about a method.

An entry (`MethodSpec`) names the method's class (imported on first use: this module imports no torch, so the
config, `ogpo --help` and `ogpo algos` read it cheaply), its config switches and per-preset values, the policy and
observation kinds it accepts, and its capabilities, which callers read here instead of probing the method object:
whether it trains the shared Q ensemble, whether that critic scores (state, action chunk) pairs, and which config
key holds its offline critic pretraining's length. The CLI's `--algo` choices and help, `ogpo algos`,
`build_config`'s method layer and `make_algorithm` all read `ALGORITHMS`; registering a method is one entry here
(see docs/methods.md, "Adding a method").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from ogpo import OGPOError

if TYPE_CHECKING:
    from ogpo.algos.base import Algorithm
    from ogpo.config import RunConfig


def always(cfg: RunConfig) -> bool:
    return True


def dsrl_scores_action_chunks(cfg: RunConfig) -> bool:
    """DSRL's noise variant (its default) trains Q(s, w) on noises; only the noise-aliasing one has Q(s, a)."""
    return cfg.dsrl.variant == "na"


@dataclass(frozen=True)
class MethodSpec:
    """One fine-tuning method, as `--algo NAME` selects it."""

    implementation: str
    """`package.module:Class` of its `Algorithm` subclass (`make_algorithm` imports it; see `cls`)."""
    description: str
    """One line for `ogpo algos`: what it does, and for a compared method the paper's verdict."""
    switches: dict[str, Any] = field(default_factory=dict)
    """Config values that make the method (`section.field` keys), applied over the preset and the task's defaults:
    `ogpo+` is the OGPO class with the cloning loss switched on."""
    by_preset: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Values that differ by preset, applied after `switches`: `paper` runs the method's code's values, `cpu`
    scales what CPU cost forces (e.g. EXPO's and DSRL's update ratio)."""
    policies: tuple[str, ...] = ("flow", "diffusion")
    """Generative policy kinds (`policy.kind`) it fine-tunes; the first is the one its tests and exports use."""
    observations: tuple[str, ...] = ("state",)
    """What it learns from: "state" vectors, and with "frames" also the camera frames of image tasks."""
    q_critic: bool = True
    """It trains the shared Q ensemble (`Algorithm.critic`, checkpoint groups critic and critic_target). False:
    DPPO, whose critic is a V(s) of its own; its `critic` is None."""
    scores_action_chunks: Callable[[RunConfig], bool] = always
    """Under a config, whether that Q scores (state, action chunk) pairs, as `ogpo analyze` and the default
    Q-vs-Monte-Carlo probe (`Algorithm.value_probe`) need (DSRL's noise variant scores (state, noise) pairs and
    builds its own probe)."""
    critic_pretrain_steps: str | None = None
    """Config key of the number of offline critic updates on the demonstrations before going online
    (train/critic_pretrain.py; calql, wsrl, qc), -1 meaning as many as the BC start took; None: no such phase."""

    @property
    def cls(self) -> type[Algorithm]:
        """The method's class, imported now."""
        from ogpo.config import import_object

        return import_object(self.implementation, "method class",
                             "a registry entry names its Algorithm subclass as package.module:Class")

    def settings(self, preset: str) -> dict[str, Any]:
        """The config values this method sets under `preset`: its switches, then that preset's values."""
        return {**self.switches, **self.by_preset.get(preset, {})}

    def has_chunk_critic(self, cfg: RunConfig) -> bool:
        """A critic of (state, action chunk) exists under `cfg` (the target critic `q_vs_mc/*` evaluates)."""
        return self.q_critic and self.scores_action_chunks(cfg)


OGPO_PLUS = {"actor.bc_weight": 1.0, "actor.advantage": "vanilla", "actor.critic_on_success": True}
"""OGPO+'s recipe: the success-buffer cloning loss and critic batches, vanilla advantages. The other extractions
(awr, fpo, bptt) and the offline-to-online critic recipes (calql, wsrl) run on it; only their own part differs."""
OFF_POLICY_BASELINE = {"actor.bc_weight": 0.0, "actor.critic_on_success": False}
"""The compared off-policy methods on the plain replay buffer: no success-buffer cloning or critic batches."""

ALGORITHMS: dict[str, MethodSpec] = {
    "ogpo": MethodSpec(
        "ogpo.algos.ogpo:OGPO",
        "PPO in the denoising MDP, off-policy critic ensemble as terminal reward, group-mean baseline",
        {"actor.bc_weight": 0.0, "actor.advantage": "vanilla", "actor.critic_on_success": False},
        observations=("state", "frames")),
    "ogpo+": MethodSpec(
        "ogpo.algos.ogpo:OGPO", "OGPO plus the policy's own cloning loss on transitions of successful episodes",
        OGPO_PLUS, observations=("state", "frames")),
    "ogpo+ca": MethodSpec(
        "ogpo.algos.ogpo:OGPO", "OGPO+ with sign-consensus (conservative) advantages across the critic ensemble",
        {**OGPO_PLUS, "actor.advantage": "conservative"}, observations=("state", "frames")),
    "awr": MethodSpec(
        "ogpo.algos.awr:AWR",
        "OGPO+ with advantage-weighted flow matching (awr.variant) as extraction; paper: below PPO",
        OGPO_PLUS, policies=("flow",)),
    "fpo": MethodSpec(
        "ogpo.algos.fpo:FPO", "OGPO+ with FPO's flow-matching-loss ratio in the clipped surrogate; paper: below PPO",
        OGPO_PLUS, policies=("flow",)),
    "bptt": MethodSpec(
        "ogpo.algos.bptt:BPTT",
        "maximise Q by backprop through the denoising chain; paper: fails, gradients explode/vanish", OGPO_PLUS),
    # QC and EXPO at their code's optimiser settings: constant Adam at 3e-4 (QC: one Adam over critic and actor, the
    # same per-parameter update as two), target critics at tau 0.005. QC's code trains its critic by TD during its
    # whole BC phase; on CPU 2000 TD steps on the demonstrations.
    "qc": MethodSpec(
        "ogpo.algos.qc:QC", "Q-chunking: BC flow on all replay, act and bootstrap by best-of-N under Q; paper: "
                            "collapses onto one mode and plateaus",
        {**OFF_POLICY_BASELINE, "critic.tau": 0.005, "critic.lr": 3e-4, "critic.weight_decay": 0.0, "actor.lr": 3e-4,
         "actor.lr_end": 3e-4, "actor.lr_warmup": 0},
        {"paper": {}, "cpu": {"qc.critic_pretrain_steps": 2000}},
        critic_pretrain_steps="qc.critic_pretrain_steps"),
    # DSRL's code: mean over 10 heads, no soft backup, target entropy -D/2 of the noise, tau 0.005 (0.05 on square),
    # 20 updates per executed chunk (5 per env step at H 4; square 4 per chunk), each cheap (no chain).
    "dsrl": MethodSpec(
        "ogpo.algos.dsrl:DSRL", "DSRL: frozen GCP steered by a SAC policy over its initial noise (dsrl.variant noise "
                                "or na); paper: cannot leave the base policy's support",
        {**OFF_POLICY_BASELINE, "dsrl.num_min_qs": 0, "critic.target_aggregation": "mean",
         "dsrl.backup_entropy": False, "dsrl.target_entropy": -0.5, "critic.tau": 0.005, "critic.lr": 3e-4,
         "critic.weight_decay": 0.0},
        {"paper": {"train.utd": 5.0}, "cpu": {"train.utd": 1.0}},
        scores_action_chunks=dsrl_scores_action_chunks),
    # EXPO's code: 4 full updates (critic, edit, temperature, base BC) per env step, 20 on square; one on CPU. Its
    # per-chunk discount is a slip (H-step rewards need gamma^H): the paper preset keeps it to reproduce EXPO's numbers.
    "expo": MethodSpec(
        "ogpo.algos.expo:EXPO", "EXPO: BC base plus a bounded SAC edit, act by argmax Q over base and edited samples; "
                                "paper: expands the support only a little",
        {**OFF_POLICY_BASELINE, "critic.tau": 0.005, "critic.lr": 3e-4, "critic.weight_decay": 1e-5,
         "actor.tau": 0.005, "actor.lr": 3e-4, "actor.lr_end": 3e-4, "actor.lr_warmup": 0,
         "train.actor_update_every": 1},
        {"paper": {"train.utd": 4.0, "expo.chunk_discount": "per_chunk"}, "cpu": {"train.utd": 1.0}}),
    # On-policy DPPO: no replay learning or success BC; update is called at least once per chunk from the first
    # step (it returns {} until its rollout is full), so the loop's warm-up and UTD credit must not hold it back.
    "dppo": MethodSpec(
        "ogpo.algos.dppo:DPPO", "DPPO: on-policy PPO over env x denoising steps, V(s) critic and GAE; paper: needs "
                                "fresh rollouts, effective horizon K x T, an order of magnitude more env steps than "
                                "OGPO+",
        {**OFF_POLICY_BASELINE, "train.utd": 1.0, "train.warmup_env_steps": 0},
        policies=("diffusion", "flow"), q_critic=False),
    # Offline-to-online critic recipes under the OGPO+ actor (vanilla advantages; OGPO+CA differs in the advantage).
    # Both pretrain the critic offline with Cal-QL; calql keeps the demos in its critic batches, wsrl drops them
    # and warms up for WSRL's 5000 env steps before updating. CPU-sized regulariser and pretraining (the calql
    # defaults are Cal-QL's 10 chunks and 20k steps: a cpu-preset critic update costs ~25x an OGPO one on this CPU
    # at 10, ~5x at 2); with the paper preset on a GPU pass --calql.num_actions 10 --calql.critic_pretrain_steps 20000.
    "calql": MethodSpec(
        "ogpo.algos.calql:CalQL", "OGPO+ on a Cal-QL critic: calibrated-CQL pretraining on the demos, kept online "
                                  "with 50/50 demo mixing; paper: falls short at the offline-to-online transition",
        {**OGPO_PLUS, "train.demos_in_buffer": True, "calql.num_actions": 2, "calql.critic_pretrain_steps": 2000},
        critic_pretrain_steps="calql.critic_pretrain_steps"),
    "wsrl": MethodSpec(
        "ogpo.algos.wsrl:WSRL", "OGPO+ on a WSRL critic: Cal-QL pretraining, frozen warm-up, high-UTD TD without "
                                "offline data; paper: falls short at the offline-to-online transition",
        {**OGPO_PLUS, "train.demos_in_buffer": False, "train.warmup_env_steps": 5000, "calql.num_actions": 2,
         "calql.critic_pretrain_steps": 2000},
        critic_pretrain_steps="calql.critic_pretrain_steps"),
    # The worked example of adding a method (docs/methods.md): OGPO's update with a different advantage, one file.
    "ogpo+rank": MethodSpec(
        "ogpo.algos.ogpo_rank:OGPORank", "OGPO+ with each chain's rank in its group as its advantage (scale-free in "
                                         "Q); the example method of docs/methods.md", OGPO_PLUS),
}


def method_spec(name: str) -> MethodSpec:
    """The registry entry of `--algo name`; an OGPOError listing the registered names if there is none."""
    if name not in ALGORITHMS:
        raise OGPOError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)} (see `ogpo algos`)")
    return ALGORITHMS[name]


def critic_pretrain_steps(cfg: RunConfig) -> int:
    """The configured length of the method's offline critic pretraining (-1: as long as the BC start; 0: none)."""
    key = method_spec(cfg.train.algo).critic_pretrain_steps
    if key is None:
        return 0
    section, _, name = key.partition(".")
    return getattr(getattr(cfg, section), name)


def pretrains_critic_offline(cfg: RunConfig) -> bool:
    """The method warm-starts its critic on the demonstrations before going online (calql, wsrl, qc; see
    train/critic_pretrain.py), so fine-tuning needs them; a step count of 0 turns that off."""
    return critic_pretrain_steps(cfg) != 0
