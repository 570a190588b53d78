"""Fine-tuning methods, one file each, all on the shared core in `algos/base.py`."""

from ogpo import OGPOError
from ogpo.algos.base import Algorithm, NonFiniteLossError
from ogpo.algos.ogpo import OGPO
from ogpo.config import RunConfig
from ogpo.policies import GenerativePolicy

# --algo name -> (class, one-line description). ogpo+ and ogpo+ca are OGPO with the switches in config.ALGO_PRESETS.
ALGORITHMS: dict[str, tuple[type[Algorithm], str]] = {
    "ogpo": (OGPO, "PPO in the denoising MDP, off-policy critic ensemble as terminal reward, group-mean baseline"),
    "ogpo+": (OGPO, "OGPO plus a flow-matching cloning loss on transitions of successful episodes"),
    "ogpo+ca": (OGPO, "OGPO+ with sign-consensus (conservative) advantages across the critic ensemble"),
}


def make_algorithm(policy: GenerativePolicy, cfg: RunConfig, device: str = "cpu") -> Algorithm:
    if cfg.train.algo not in ALGORITHMS:
        raise OGPOError(f"unknown algorithm {cfg.train.algo!r}; choose one of {', '.join(ALGORITHMS)} (see `ogpo algos`)")
    return ALGORITHMS[cfg.train.algo][0](policy, cfg, device)


__all__ = ["ALGORITHMS", "Algorithm", "NonFiniteLossError", "OGPO", "make_algorithm"]
