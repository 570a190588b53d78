"""Fine-tuning methods, one file each, all on the shared core in `algos/base.py`."""

from dataclasses import dataclass

from ogpo import OGPOError
from ogpo.algos.awr import AWR
from ogpo.algos.base import Algorithm, NonFiniteLossError, compile_networks, resolve_compile
from ogpo.algos.bptt import BPTT
from ogpo.algos.calql import CalQL
from ogpo.algos.dppo import DPPO
from ogpo.algos.dsrl import DSRL
from ogpo.algos.expo import EXPO
from ogpo.algos.fpo import FPO
from ogpo.algos.ogpo import OGPO
from ogpo.algos.qc import QC
from ogpo.algos.wsrl import WSRL
from ogpo.config import RunConfig
from ogpo.policies import GenerativePolicy
from ogpo.policies.base import set_hidden_precision


@dataclass(frozen=True)
class AlgoInfo:
    cls: type[Algorithm]
    description: str
    """One line for `ogpo algos`."""
    policies: tuple[str, ...] = ("flow",)
    """Generative policy kinds (`policy.kind`) the method accepts."""


# --algo name -> method. ogpo+ and ogpo+ca are OGPO with the switches in config.ALGO_PRESETS.
ALGORITHMS: dict[str, AlgoInfo] = {
    "ogpo": AlgoInfo(OGPO, "PPO in the denoising MDP, off-policy critic ensemble as terminal reward, group-mean baseline",
                     ("flow", "diffusion")),
    "ogpo+": AlgoInfo(OGPO, "OGPO plus the policy's own cloning loss on transitions of successful episodes",
                      ("flow", "diffusion")),
    "ogpo+ca": AlgoInfo(OGPO, "OGPO+ with sign-consensus (conservative) advantages across the critic ensemble",
                        ("flow", "diffusion")),
    "awr": AlgoInfo(AWR, "OGPO+ with advantage-weighted flow matching (awr.variant) as extraction; paper: below PPO"),
    "fpo": AlgoInfo(FPO, "OGPO+ with FPO's flow-matching-loss ratio in the clipped surrogate; paper: below PPO"),
    "bptt": AlgoInfo(BPTT, "maximise Q by backprop through the denoising chain; paper: fails, gradients explode/vanish",
                     ("flow", "diffusion")),
    "qc": AlgoInfo(QC, "Q-chunking: BC flow on all replay, act and bootstrap by best-of-N under Q; paper: collapses "
                       "onto one mode and plateaus", ("flow", "diffusion")),
    "dsrl": AlgoInfo(DSRL, "DSRL: frozen GCP steered by a SAC policy over its initial noise (dsrl.variant noise or "
                           "na); paper: cannot leave the base policy's support", ("flow", "diffusion")),
    "expo": AlgoInfo(EXPO, "EXPO: BC base plus a bounded SAC edit, act by argmax Q over base and edited samples; "
                           "paper: expands the support only a little", ("flow", "diffusion")),
    "dppo": AlgoInfo(DPPO, "DPPO: on-policy PPO over env x denoising steps, V(s) critic and GAE; paper: needs fresh "
                           "rollouts, effective horizon K x T, an order of magnitude more env steps than OGPO+",
                     ("diffusion", "flow")),
    "calql": AlgoInfo(CalQL, "OGPO+ on a Cal-QL critic: calibrated-CQL pretraining on the demos, kept online with "
                             "50/50 demo mixing; paper: falls short at the offline-to-online transition",
                      ("flow", "diffusion")),
    "wsrl": AlgoInfo(WSRL, "OGPO+ on a WSRL critic: Cal-QL pretraining, frozen warm-up, high-UTD TD without "
                           "offline data; paper: falls short at the offline-to-online transition",
                     ("flow", "diffusion")),
}


def pretrains_critic_offline(cfg: RunConfig) -> bool:
    """The method warm-starts its critic on the demonstrations before going online (calql, wsrl, qc; see
    train/critic_pretrain.py), so fine-tuning needs them; a step count of 0 turns that off."""
    cls = ALGORITHMS[cfg.train.algo].cls
    return cls.offline_critic_pretraining and cls.configured_critic_pretrain_steps(cfg) != 0


def make_algorithm(policy: GenerativePolicy, cfg: RunConfig, device: str = "cpu", training: bool = True) -> Algorithm:
    """The method of `cfg` around `policy`; `training` False (evaluation, export) leaves it uncompiled."""
    name, kind = cfg.train.algo, cfg.policy.kind
    if name not in ALGORITHMS:
        raise OGPOError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)} (see `ogpo algos`)")
    if kind not in ALGORITHMS[name].policies:
        raise OGPOError(f"--algo {name} does not take a {kind} policy; it accepts {', '.join(ALGORITHMS[name].policies)}")
    algo = ALGORITHMS[name].cls(policy, cfg, device)
    for module in algo.modules().values():
        set_hidden_precision(module, cfg.train.precision, algo.device)
    if training:
        compile_networks(algo, resolve_compile(cfg.train.compile, cfg.train.env_steps, algo.device))
    return algo


__all__ = ["ALGORITHMS", "AlgoInfo", "Algorithm", "NonFiniteLossError", "OGPO", "make_algorithm",
           "pretrains_critic_offline"]
