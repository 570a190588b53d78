"""Fine-tuning methods: the registry (`registry.py`, one entry per `--algo` name), the method interface and the
shared core (`base.py`), and one file per method.

The registry is imported eagerly and needs no torch, so the config and the command line can read it; the
torch-side names (`Algorithm`, `make_algorithm`, the method classes) are imported on first use.
"""

from ogpo import _lazy_exports
from ogpo.algos.registry import (
    ALGORITHMS,
    MethodSpec,
    critic_pretrain_steps,
    method_spec,
    pretrains_critic_offline,
)

_LAZY = {"Actor": "ogpo.policies.base", "Algorithm": "ogpo.algos.base", "Method": "ogpo.algos.base",
         "NonFiniteLossError": "ogpo.algos.base", "compile_networks": "ogpo.algos.base",
         "make_algorithm": "ogpo.algos.base", "resolve_compile": "ogpo.algos.base", "OGPO": "ogpo.algos.ogpo"}
"""Public name -> the module it is imported from on first use (they import torch)."""

__getattr__, __dir__ = _lazy_exports(__name__, _LAZY, globals())
__all__ = ["ALGORITHMS", "MethodSpec", "critic_pretrain_steps", "method_spec", "pretrains_critic_offline", *_LAZY]
