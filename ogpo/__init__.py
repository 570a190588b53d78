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


_LAZY = {"load_policy": "ogpo.deploy", "export_policy": "ogpo.deploy", "Policy": "ogpo.deploy",
         "pretrain": "ogpo.pipeline", "finetune": "ogpo.pipeline", "demo": "ogpo.pipeline",
         "generate_demos": "ogpo.pipeline", "get_task": "ogpo.envs.registry"}
"""Public name -> the module it is imported from on first use."""

__all__ = ["OGPOError", "Interrupted", "__version__", *_LAZY]


def __getattr__(name: str):
    # The public surface, imported on first use so `import ogpo` stays light (no torch or simulators).
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ogpo' has no attribute {name!r}")


def __dir__() -> list[str]:
    # dir(ogpo), help(ogpo) and IDEs list the lazily loaded names too, without importing them.
    return sorted({*globals(), *_LAZY})
