"""A trained policy as users take it home: `load_policy(path)` from a run, a checkpoint or an export, and
`export_policy(checkpoint, out)` writing a slim, self-contained folder (LeRobot's `config.json` +
`model.safetensors` shape; no replay buffer, no optimiser).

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
from ogpo.algos import Algorithm, make_algorithm
from ogpo.config import RunConfig
from ogpo.envs.registry import task_from_metadata
from ogpo.normalization import Normalizer
from ogpo.policies import task_policy
from ogpo.train.checkpoint import load_checkpoint, load_intact

EXPORT_FORMAT, EXPORT_VERSION = "ogpo-policy", 1
"""`config.json` of an export names its format and version; a newer version than this one is refused."""


class Policy:
    """Acts in environment units: raw observations in, action chunks (or single actions) out."""

    def __init__(self, gcp: nn.Module | None, algo: Algorithm | None, cfg: RunConfig, normalizer: Normalizer,
                 meta: dict, how: str = "eval", device: torch.device | str = "cpu", seed: int = 0):
        if how not in ("eval", "acting"):
            raise OGPOError(f"how must be 'eval' or 'acting', got {how!r}")
        self.cfg, self.normalizer, self.meta, self.how, self.device = cfg, normalizer, meta, how, torch.device(device)
        self.task = task_from_metadata(meta["task"])
        self.horizon, self.act_dim, self.obs_dim = cfg.policy.horizon, self.task.act_dim, self.task.obs_dim
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.algorithm = algo  # the fine-tuning method the policy acts through (None for a BC checkpoint)
        # image tasks pass each observation's frames too (methods that read states only take none)
        def frames_kw(frames):
            return {} if frames is None else {"frames": frames}

        if algo is None:  # a BC checkpoint: the GCP itself, as clip-BC evaluated it
            self._sampler = lambda obs, f: gcp.sample(obs, cfg.train.eval_mode, self.generator, **frames_kw(f))
        elif how == "acting":
            self._sampler = lambda obs, f: algo.act(obs, "sde", self.generator, **frames_kw(f))
        else:
            evaluated = algo.evaluation_policy()
            self._sampler = lambda obs, f: evaluated.sample(obs, cfg.train.eval_mode, self.generator, **frames_kw(f))
        self._queue: np.ndarray | None = None  # [B, actions left, A]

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
        """Forget the rest of the current chunk (call at every episode start)."""
        self._queue = None

    def step(self, obs: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
        """One env action per call: the next action of the current chunk, a new chunk once it is used up (chunks
        run open-loop, as in training). obs [O] or [B, O] (image tasks: and their frames) -> action [A] or [B, A];
        all envs of a batch re-plan together, so reset them together."""
        obs = np.asarray(obs, dtype=np.float32)
        if self._queue is None or self._queue.shape[1] == 0:
            chunk = self.act(obs, frames)
            self._queue = chunk[None] if obs.ndim == 1 else chunk
        action, self._queue = self._queue[:, 0], self._queue[:, 1:]
        return action[0] if obs.ndim == 1 else action


def build_networks(cfg: RunConfig, task_meta: dict, kind: str | None,
                   device: torch.device | str) -> tuple[nn.ModuleDict, Algorithm | None]:
    """Freshly initialised networks of a checkpoint or export: the GCP alone for a BC run, else every network of
    the method (the ModuleDict shares the algorithm's modules)."""
    task = task_from_metadata(task_meta)
    policy = task_policy(task, cfg.policy).to(device)
    if kind == "bc":
        return nn.ModuleDict({"policy": policy}), None
    algo = make_algorithm(policy, cfg, device, training=False)
    return nn.ModuleDict(algo.modules()), algo


def _from_checkpoint(path: Path | str, device) -> tuple[nn.ModuleDict, Algorithm | None, RunConfig, Normalizer, dict]:
    meta, _ = load_checkpoint(path, groups=())
    cfg = RunConfig.from_dict(meta["config"])
    networks, algo = build_networks(cfg, meta["task"], meta.get("kind"), device)
    meta, states = load_intact(path, lambda _: tuple(networks.keys()))  # the newest checkpoint whose networks are intact
    for name, module in networks.items():
        module.load_state_dict(states[name])
    return networks.eval(), algo, cfg, Normalizer.from_dict(meta["normalizer"]), meta


def export_policy(checkpoint: Path | str, out: Path | str) -> Path:
    """Write `out/model.safetensors` (plain parameter names: `policy.velocity.x_in.weight`, ...; loadable with
    `safetensors.torch.load_model` into the `nn.ModuleDict` of the networks) and `out/config.json` (format
    version, run config, normaliser, task and env metadata, the networks it holds). From a BC checkpoint only
    the GCP; from a fine-tuning checkpoint every network the method acts or is evaluated with."""
    networks, _, cfg, normalizer, meta = _from_checkpoint(checkpoint, "cpu")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_model(networks, str(out / "model.safetensors"))
    config = {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "kind": meta.get("kind"),
              "networks": list(networks.keys()), "config": cfg.to_dict(), "normalizer": normalizer.to_dict(),
              "task": meta["task"], "source_checkpoint": meta["checkpoint_path"]}
    (out / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return out


def _from_export(path: Path, device) -> tuple[nn.ModuleDict, Algorithm | None, RunConfig, Normalizer, dict]:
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
    try:
        load_model(networks, str(path / "model.safetensors"), device=str(device))
    except (OSError, RuntimeError) as err:
        raise OGPOError(f"{path / 'model.safetensors'} does not fit the networks its config.json describes "
                        f"({err}); re-export with `ogpo export`") from err
    meta = {"task": config["task"], "kind": config.get("kind")}
    return networks.eval(), algo, cfg, Normalizer.from_dict(config["normalizer"]), meta


def load_policy(path: Path | str, how: str = "eval", device: torch.device | str = "cpu", seed: int = 0) -> Policy:
    """A `Policy` from an export folder (`ogpo export`), a run directory or a checkpoint directory."""
    path = Path(path)
    exported = (path / "model.safetensors").exists() and (path / "config.json").exists()
    networks, algo, cfg, normalizer, meta = (_from_export if exported else _from_checkpoint)(path, device)
    return Policy(networks["policy"], algo, cfg, normalizer, meta, how, device, seed)


__all__ = ["EXPORT_VERSION", "Policy", "export_policy", "load_policy"]
