"""A trained policy as users take it home: `load_policy(path)` from a run, a checkpoint or an export, and
`export_policy(checkpoint, out)` writing a slim, self-contained folder (LeRobot's `config.json` +
`model.safetensors` shape; no replay buffer, no optimiser, and only the networks acting reads).

    policy = ogpo.load_policy("runs/ft")          # or an export folder
    chunk = policy.act(obs)                       # raw env obs [O] or [B, O] -> env-unit chunk [H, A] / [B, H, A]
    policy.reset(); action = policy.step(obs)     # one action per call, re-planning when the chunk is used up

The policy owns its normaliser, its chunking and its acting method. `how="eval"` acts as `ogpo eval` and the
`eval/*` metrics measure (the online actor's ODE for OGPO; QC, DSRL, EXPO and DPPO through the method);
`how="acting"` acts as training rollouts did (OGPO: best-of-N EMA-actor SDE chunks under the target critic).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_model, save_model
from torch import nn

from ogpo import OGPOError
from ogpo.algos.base import Method, make_algorithm
from ogpo.config import RunConfig
from ogpo.envs.registry import task_from_metadata
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.train.checkpoint import load_checkpoint, load_intact

EXPORT_FORMAT, EXPORT_VERSION = "ogpo-policy", 1
"""`config.json` of an export names its format and version; a newer version than this one is refused."""


class Policy:
    """A trained policy acting in environment units: raw observations in, action chunks (`act`) or single actions
    (`step`) out; normalisation, chunking and the acting method are inside. `load_policy` builds one.

    Arguments: `gcp` the generative policy network, `algo` the fine-tuning method it acts through (None for a BC
    checkpoint), `cfg` the run's config, `normalizer`, `meta` the checkpoint's metadata (its `task`), `how` "eval"
    (as `ogpo eval` and the `eval/*` metrics) or "acting" (as training rollouts), `device`, `seed` of the sampling.

    Returns actions as float32 numpy arrays in env units: `act` a chunk [H, A] (or [B, H, A]), `step` one action
    [A] (or [B, A]). Attributes: `task`, `horizon`, `obs_dim`, `act_dim`, `cfg`, `algorithm`, `device`.

    Example:

        policy = ogpo.load_policy("runs/ft")
        policy.reset()
        action = policy.step(obs)              # [A]; a new chunk every `policy.horizon` calls
    """

    def __init__(self, gcp: nn.Module | None, algo: Method | None, cfg: RunConfig, normalizer: Normalizer,
                 meta: dict, how: str = "eval", device: torch.device | str = "cpu", seed: int = 0):
        if how not in ("eval", "acting"):
            raise OGPOError(f"how must be 'eval' or 'acting', got {how!r}")
        self.cfg, self.normalizer, self.meta, self.how, self.device = cfg, normalizer, meta, how, torch.device(device)
        self.task = task_from_metadata(meta["task"])
        self.horizon, self.act_dim, self.obs_dim = cfg.policy.horizon, self.task.act_dim, self.task.obs_dim
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.algorithm = algo  # the fine-tuning method the policy acts through (None for a BC checkpoint)
        self._networks = [gcp] if algo is None else list(algo.modules().values())
        if algo is None:  # a BC checkpoint: the GCP itself, as clip-BC evaluated it
            self._sampler = lambda obs, f: gcp.sample(obs, cfg.train.eval_mode, self.generator, frames=f)
        elif how == "acting":
            self._sampler = lambda obs, f: algo.act(obs, "sde", self.generator, frames=f)
        else:
            evaluated = algo.evaluation_policy()
            self._sampler = lambda obs, f: evaluated.sample(obs, cfg.train.eval_mode, self.generator, frames=f)
        self._queue: np.ndarray | None = None  # [B, H, A]: each env's current chunk
        self._left: np.ndarray | None = None  # [B]: actions of its chunk each env has not executed yet

    def to(self, device: torch.device | str) -> "Policy":
        """Move the networks to `device` (e.g. "cuda") and sample there; returns the policy itself. Sampling goes
        on from a generator on the new device seeded from the current one, so it stays reproducible. The queued
        chunks are kept (they are numpy arrays)."""
        device = torch.device(device)
        for network in self._networks:
            network.to(device)
        if self.algorithm is not None:
            self.algorithm.device = device
        seed = int(torch.randint(2**62, (1,), generator=self.generator, device=self.device))
        self.device, self.generator = device, torch.Generator(device).manual_seed(seed)
        return self

    @torch.no_grad()
    def act(self, obs: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
        """obs [O] or [B, O] in env units -> action chunk [H, A] or [B, H, A] in env units. Image tasks also take
        the observation's uint8 frames [V, Hi, Wi, 3] or [B, V, Hi, Wi, 3] (`env.observation_frames()`)."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise OGPOError(f"observations must be [{self.obs_dim}] or [B, {self.obs_dim}] for task "
                            f"{self.task.name}, got shape {obs.shape}")
        shape = self.task.frame_shape
        if (frames is None) != (shape is None):
            raise OGPOError(f"task {self.task.name} observes " + (f"camera frames {list(shape)}: pass act(obs, frames)"
                            if shape is not None else "no camera frames: call act(obs) without frames"))
        if frames is not None:
            frames = np.asarray(frames)
            frames = frames[None] if single else frames
            if frames.dtype != np.uint8 or frames.shape != (len(batch), *shape):
                raise OGPOError(f"frames must be uint8 [{len(batch)}, {', '.join(map(str, shape))}] for task "
                                f"{self.task.name}, got {frames.dtype} {frames.shape}")
            frames = torch.as_tensor(frames, device=self.device)
        chunks = self._sampler(self.normalizer.obs(batch, self.device), frames)
        actions = self.normalizer.actions_to_env(chunks).astype(np.float32)  # [B, H, A]
        return actions[0] if single else actions

    def reset(self) -> None:
        """Forget the rest of every env's current chunk (call at an episode start of all envs)."""
        self._queue = self._left = None

    def step(self, obs: np.ndarray, frames: np.ndarray | None = None,
             episode_start: np.ndarray | None = None) -> np.ndarray:
        """One env action per call: the next action of each env's current chunk, and a new chunk for an env once
        its chunk is used up (chunks run open-loop, as in training). obs [O] or [B, O] (image tasks: and their
        frames) -> action [A] or [B, A].

        `episode_start` (bool [B], or one bool for a single obs): envs whose episode starts with this observation,
        e.g. the ones a gymnasium vector env has just auto-reset. Their queued actions are dropped and they
        re-plan from `obs` now; the other envs go on with their chunks. The policy keeps no observation history to
        reset (frame stacking happens in the env's `observation_frames()`). Without it (None), every env runs on
        until its chunk is used up, so envs that start together re-plan together; call `reset()` at an episode
        start of all of them.

        Returns the actions in env units, float32."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        num_envs = 1 if single else len(obs)
        if self._queue is None or len(self._queue) != num_envs:
            if self._left is not None and self._left.any():
                raise OGPOError(f"step got {num_envs} observation(s), but the queued chunks are those of "
                                f"{len(self._queue)} envs; call reset() when the number of envs changes")
            self._queue = np.zeros((num_envs, self.horizon, self.act_dim), np.float32)
            self._left = np.zeros(num_envs, np.int64)
        if episode_start is not None:
            starting = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starting.shape != (num_envs,):
                raise OGPOError(f"episode_start must hold one bool per env ({num_envs}), got shape "
                                f"{np.shape(episode_start)}")
            self._left[starting] = 0
        replan = self._left == 0
        if replan.any():  # one sampling call for the envs that need a chunk
            batch = obs[None] if single else obs
            if frames is not None:
                frames = np.asarray(frames)
                frames = (frames[None] if single else frames)[replan]
            self._queue[replan] = self.act(batch[replan], frames)
            self._left[replan] = self.horizon
        action = self._queue[np.arange(num_envs), self.horizon - self._left]
        self._left -= 1
        return action[0] if single else action


def build_networks(cfg: RunConfig, task_meta: dict, kind: str | None,
                   device: torch.device | str) -> tuple[nn.ModuleDict, Method | None]:
    """Freshly initialised networks of a checkpoint or export: the GCP alone for a BC run, else every network of
    the method (the ModuleDict shares the algorithm's modules)."""
    task = task_from_metadata(task_meta)
    policy = task_policy(task, cfg.policy).to(device)
    if kind == "bc":
        return nn.ModuleDict({"policy": policy}), None
    algo = make_algorithm(policy, cfg, device, training=False)
    return nn.ModuleDict(algo.modules()), algo


def _from_checkpoint(path: Path | str, device) -> tuple[nn.ModuleDict, Method | None, RunConfig, Normalizer, dict]:
    meta, _ = load_checkpoint(path, groups=())
    cfg = RunConfig.from_dict(meta["config"])
    networks, algo = build_networks(cfg, meta["task"], meta.get("kind"), device)
    meta, states = load_intact(path, lambda _: tuple(networks.keys()))  # the newest checkpoint whose networks are intact
    for name, module in networks.items():
        module.load_state_dict(states[name])
    return networks.eval(), algo, cfg, Normalizer.from_dict(meta["normalizer"]), meta


def acting_networks(networks: nn.ModuleDict, algo: Method | None) -> nn.ModuleDict:
    """The networks acting reads, in both modes (`Method.acting_modules`): what an export holds. A BC
    checkpoint's GCP; OGPO's online and EMA actor and target critic, but not the online critic, which only learns
    (QC: its actor and online critic; EXPO, DSRL, DPPO: their own)."""
    names = tuple(networks) if algo is None else algo.acting_modules()
    return nn.ModuleDict({name: networks[name] for name in names})


def export_policy(checkpoint: Path | str, out: Path | str) -> Path:
    """Write a slim policy folder from a run or checkpoint directory: no replay buffer, no optimiser, and only the
    networks acting reads in either mode (`acting_networks`; a fine-tuning run's online critic, for one, is left
    out). The damaged checkpoints of a run are skipped, with a message, as `load_policy` does.

    Arguments: `checkpoint` a run directory (its newest intact checkpoint) or a checkpoint directory; `out` the
    folder to write (created if missing).

    Returns the path of `out`, holding `model.safetensors` (plain parameter names such as
    `policy.velocity.x_in.weight`, loadable with `safetensors.torch.load_model` into the `nn.ModuleDict` of the
    networks `config.json` lists) and `config.json` (format and version, `kind`, `networks`, the run `config`,
    the `normalizer`, the `task` and env metadata, and `source_checkpoint`, the checkpoint exported).

    Example:

        ogpo.export_policy("runs/ft", "policy/")
        policy = ogpo.load_policy("policy/")
    """
    networks, algo, cfg, normalizer, meta = _from_checkpoint(checkpoint, "cpu")
    return save_export(acting_networks(networks, algo), cfg, normalizer, meta, out)


def save_export(networks: nn.ModuleDict, cfg: RunConfig, normalizer: Normalizer, meta: dict, out: Path | str) -> Path:
    """Write `networks` and what rebuilds the policy around them into the export folder `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_model(networks, str(out / "model.safetensors"))
    config = {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "kind": meta.get("kind"),
              "networks": list(networks.keys()), "config": cfg.to_dict(), "normalizer": normalizer.to_dict(),
              "task": meta["task"], "source_checkpoint": meta.get("checkpoint_path")}
    (out / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out


def _refuse_calls(module: nn.Module, name: str, path: Path) -> None:
    """Make calling a network the export does not hold an error (it keeps its fresh, untrained weights)."""
    def refuse(*_):
        raise OGPOError(f"the export {path} holds no {name!r} network (an export keeps only the networks acting "
                        f"reads); load the run's checkpoint for it")

    module.register_forward_pre_hook(refuse)


def _from_export(path: Path, device) -> tuple[nn.ModuleDict, Method | None, RunConfig, Normalizer, dict]:
    try:
        config = json.loads((path / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise OGPOError(f"{path / 'config.json'} is unreadable ({err}); re-export with `ogpo export`") from err
    if config.get("format") != EXPORT_FORMAT:
        raise OGPOError(f"{path} is not an ogpo policy export (config.json format {config.get('format')!r})")
    if int(config.get("format_version", 0)) > EXPORT_VERSION:
        raise OGPOError(f"{path} was exported in format version {config['format_version']}, newer than this ogpo "
                        f"reads ({EXPORT_VERSION}); upgrade ogpo")
    cfg = RunConfig.from_dict(config["config"])
    networks, algo = build_networks(cfg, config["task"], config.get("kind"), device)
    held = config.get("networks", list(networks))  # exports before the slim one held every network
    try:
        load_model(nn.ModuleDict({name: networks[name] for name in held}), str(path / "model.safetensors"),
                   device=str(device))
    except (OSError, RuntimeError, KeyError) as err:
        raise OGPOError(f"{path / 'model.safetensors'} does not fit the networks its config.json describes "
                        f"({err}); re-export with `ogpo export`") from err
    for name in networks:
        if name not in held:
            _refuse_calls(networks[name], name, path)
    meta = {"task": config["task"], "kind": config.get("kind")}
    return networks.eval(), algo, cfg, Normalizer.from_dict(config["normalizer"]), meta


def load_policy(path: Path | str, how: str = "eval", device: torch.device | str = "cpu", seed: int = 0) -> Policy:
    """A trained policy, ready to act in env units.

    Arguments: `path` an export folder (`ogpo export`), a run directory (its newest intact checkpoint; damaged
    ones are skipped with a message) or a checkpoint directory; `how` "eval" (default: as `ogpo eval` and the
    `eval/*` metrics, e.g. OGPO's online actor by ODE) or "acting" (as training rollouts acted, e.g. OGPO's
    best-of-N EMA-actor SDE chunks under the target critic); `device` where the networks run; `seed` of the
    sampling.

    Returns a `Policy`: `act(obs)` gives a chunk [H, A], `step(obs)` one action [A] (batches: [B, ...]).

    Example:

        policy = ogpo.load_policy("runs/ft", how="acting")
        chunk = policy.act(obs)
    """
    path = Path(path)
    exported = (path / "model.safetensors").exists() and (path / "config.json").exists()
    networks, algo, cfg, normalizer, meta = (_from_export if exported else _from_checkpoint)(path, device)
    return Policy(networks["policy"], algo, cfg, normalizer, meta, how, device, seed)


__all__ = ["EXPORT_VERSION", "Policy", "acting_networks", "export_policy", "load_policy"]
