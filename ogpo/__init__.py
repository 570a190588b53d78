"""ogpo: Off-Policy Generative Policy Optimization in PyTorch.

Fine-tune flow (and diffusion) behaviour-cloning policies online: an off-policy critic ensemble learns from
every real transition, and PPO runs entirely inside the policy's denoising process with the critic's value of
each final action as the terminal reward.
"""

__version__ = "0.1.0"


class OGPOError(RuntimeError):
    """An error whose message tells the user what is wrong and how to fix it."""


class Interrupted(OGPOError):
    """A run stopped on SIGTERM or SIGINT after writing a checkpoint; `ogpo` exits with `EXIT_CODE`."""

    EXIT_CODE = 75  # EX_TEMPFAIL: try again later (resume)


def __getattr__(name: str):
    # The public surface, imported on first use so `import ogpo` stays light (no torch or simulators).
    if name in ("load_policy", "export_policy", "Policy"):
        from ogpo import deploy

        return getattr(deploy, name)
    if name in ("pretrain", "finetune", "demo", "generate_demos"):
        from ogpo import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'ogpo' has no attribute {name!r}")
