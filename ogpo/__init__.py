"""ogpo: Off-Policy Generative Policy Optimization in PyTorch.

Fine-tune flow (and diffusion) behaviour-cloning policies online: an off-policy critic ensemble learns from
every real transition, and PPO runs entirely inside the policy's denoising process with the critic's value of
each final action as the terminal reward.

The public surface (`__all__`; docs/api.md): `pretrain`, `finetune`, `demo` and `generate_demos` (the
pipeline), `load_policy`, `export_policy` and `Policy` (a trained policy acting in env units), `get_task` (the
task registry), and the errors `OGPOError` and `Interrupted`. The functions are imported on first use, so
`import ogpo` stays light (no torch or simulators).

Example:

    import ogpo
    bc = ogpo.pretrain("toy-pointmaze", run_dir="runs/bc")
    ft = ogpo.finetune("runs/bc", run_dir="runs/ft", algo="ogpo+")
    policy = ogpo.load_policy("runs/ft")
"""

__version__ = "0.1.0"


class OGPOError(RuntimeError):
    """An error whose message tells the user what is wrong and how to fix it."""


class Interrupted(OGPOError):
    """A run stopped on SIGTERM or SIGINT after writing a checkpoint; `ogpo` exits with `EXIT_CODE`."""

    EXIT_CODE = 75  # EX_TEMPFAIL: try again later (resume)


def _lazy_exports(module: str, lazy: dict[str, str], namespace: dict):
    """A module's `__getattr__` and `__dir__` for public names imported from their modules (`lazy`: name ->
    module) on first use, so importing it stays light; dir(), help() and IDEs list them without importing them."""

    def __getattr__(name: str):
        if name in lazy:
            import importlib

            return getattr(importlib.import_module(lazy[name]), name)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *lazy})

    return __getattr__, __dir__


_LAZY = {"load_policy": "ogpo.deploy", "export_policy": "ogpo.deploy", "Policy": "ogpo.deploy",
         "pretrain": "ogpo.pipeline", "finetune": "ogpo.pipeline", "demo": "ogpo.pipeline",
         "generate_demos": "ogpo.pipeline", "get_task": "ogpo.envs.registry"}
"""Public name -> the module it is imported from on first use (no torch or simulators before)."""

__all__ = ["OGPOError", "Interrupted", "__version__", *_LAZY]
__getattr__, __dir__ = _lazy_exports(__name__, _LAZY, globals())
