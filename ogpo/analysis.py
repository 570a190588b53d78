"""`ogpo analyze`: how fine-tuning moved the action distribution against the critic (the paper's section 6).

For a few critical states (default: the states where the critic heads disagree most about the BC policy's own
actions; or `--states FILE`, an .npy of raw observations [K, O]), every checkpoint stage of every run (BC, the
run's middle and last checkpoint) draws N action chunks per state, in normalised units. Against one reference
critic (the first run's last target critic; the landscape all methods are compared on):

1. an embedding of all samples (PCA, linear, so the mean critic-gradient direction is drawn as an arrow; UMAP with
   `--embedding umap` where umap-learn is installed), coloured by run and stage;
2. per state, the share of the samples' variance along the critic gradient and orthogonal to it
   (`variance_split`), and the critic values of BC and fine-tuned samples;
3. for tasks with a 2-D workspace (toy-pointmaze, Push-T: the first two observation dimensions; toy-bimodal: its
   2-D action), rollouts drawn over it and the entropy of the visited cells (`visit_entropy`).

It writes `embedding.png`, `variance.png`, `values.png`, `trajectories.png` (2-D tasks), `report.md` and
`analysis.json`. Pure functions below are what tests check against closed forms.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ogpo import OGPOError

WORKSPACES = {"toy-pointmaze": ("obs", (-1.0, 1.0)), "pusht": ("obs", (0.0, 512.0)), "toy-bimodal": ("action", (-1.0, 1.0))}
"""Tasks with a 2-D workspace: where it is read (the first two observation dims along a rollout, or the 2-D
action of a one-step task) and its range."""


# --------------------------------------------------------------------------------------------------------------
# The math


def critic_gradient(critic, obs: Tensor, actions: Tensor) -> Tensor:
    """d/da of the heads' mean Q at (obs [B, O], actions [B, D]): [B, D]."""
    actions = actions.detach().clone().requires_grad_(True)
    critic(obs, actions).mean(0).sum().backward(inputs=[actions])
    return actions.grad.detach()


def variance_split(samples: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
    """Shares of the total variance of `samples` [N, D] along the unit `direction` [D] and orthogonal to it:
    (u' S u / tr S, 1 - that), S the sample covariance."""
    centred = samples - samples.mean(0)
    total = float((centred ** 2).sum() / max(len(samples) - 1, 1))
    if total == 0.0:
        return 0.0, 0.0
    unit = direction / max(np.linalg.norm(direction), 1e-12)
    along = float(((centred @ unit) ** 2).sum() / max(len(samples) - 1, 1))
    return along / total, 1.0 - along / total


def pca_embed(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2-D PCA of points [N, D]: (coordinates [N, 2], mean [D], components [2, D])."""
    mean = points.mean(0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    components = vt[:2] if len(vt) >= 2 else np.vstack([vt, np.zeros_like(vt)])
    return (points - mean) @ components.T, mean, components


def count_clusters(points: np.ndarray, max_k: int = 4, gap: float = 3.0, min_share: float = 0.1, seed: int = 0) -> int:
    """How many well-separated clusters points [N, d] form: the largest k <= max_k whose k-means centres are all
    more than `gap` within-cluster standard deviations apart, each cluster holding at least `min_share` of the
    points (1 if no k does)."""
    rng = np.random.default_rng(seed)
    best = 1
    for k in range(2, max_k + 1):
        centres = points[rng.choice(len(points), k, replace=False)]
        for _ in range(50):
            labels = np.argmin(((points[:, None] - centres) ** 2).sum(-1), 1)
            centres = np.stack([points[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
        spread = math.sqrt(np.mean(((points - centres[labels]) ** 2).sum(-1)))
        apart = min(np.linalg.norm(centres[i] - centres[j]) for i in range(k) for j in range(i + 1, k))
        if apart > gap * max(spread, 1e-9) and np.bincount(labels, minlength=k).min() >= min_share * len(points):
            best = k
    return best


def visit_entropy(positions: np.ndarray, low: float, high: float, cells: int = 16) -> float:
    """Entropy (nats) of the visits of positions [N, 2] over a cells x cells grid on [low, high]^2, divided by its
    maximum log(cells^2): 0 for one cell, 1 for uniform coverage."""
    index = np.clip(((positions - low) / (high - low) * cells).astype(int), 0, cells - 1)
    counts = np.bincount(index[:, 0] * cells + index[:, 1], minlength=cells * cells).astype(float)
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum() / math.log(cells * cells))


def advantage_fidelity(q: np.ndarray, returns: np.ndarray) -> dict:
    """How well critic advantages match true ones, from critic values q [S, G] of G candidate chunks at S states and
    their Monte-Carlo returns [S, G, R] (R rollouts each, the same policy after the chunk).

    Per state, both are centred on the group mean, as OGPO's advantages are. Returned (means over states):
    `corr` (Pearson of the two advantages; states where either is constant count 0), `corr_informative` (the same
    over the `informative_states`, those whose candidates' true returns differ at all; `informative_per_state` marks
    them), `sign_agreement`,
    `true_adv_std` (spread of the true advantages), `mc_noise_std` (standard error of one candidate's mean return,
    which inflates `true_adv_std` and attenuates `corr`), `best_of_g_gain` (true return of the critic's argmax over
    the group mean) and `oracle_gain` (the best true return over the group mean, biased upward by the same noise).
    """
    q, returns = np.asarray(q, np.float64), np.asarray(returns, np.float64)
    true = returns.mean(2)  # [S, G]
    critic_adv, true_adv = q - q.mean(1, keepdims=True), true - true.mean(1, keepdims=True)
    spread = np.sqrt((critic_adv ** 2).sum(1) * (true_adv ** 2).sum(1))
    corr = np.where(spread > 0, (critic_adv * true_adv).sum(1) / np.where(spread > 0, spread, 1.0), 0.0)
    agree = (np.sign(critic_adv) == np.sign(true_adv)) & (true_adv != 0)
    rows = np.arange(len(q))
    noise = returns.std(2, ddof=1) / np.sqrt(returns.shape[2]) if returns.shape[2] > 1 else np.zeros_like(true)
    informative = true_adv.std(1) > 0
    return {"corr": float(corr.mean()), "corr_per_state": corr.tolist(), "informative_states": int(informative.sum()),
            "informative_per_state": informative.tolist(),
            "corr_informative": float(corr[informative].mean()) if informative.any() else 0.0,
            "sign_agreement": float(agree.sum() / max((true_adv != 0).sum(), 1)),
            "true_adv_std": float(true_adv.std(1).mean()), "critic_adv_std": float(critic_adv.std(1).mean()),
            "mc_noise_std": float(noise.mean()),
            "best_of_g_gain": float((true[rows, q.argmax(1)] - true.mean(1)).mean()),
            "oracle_gain": float((true.max(1) - true.mean(1)).mean())}


# --------------------------------------------------------------------------------------------------------------
# Runs and stages


@dataclass
class Stage:
    run: str
    """The run's label (its sweep label or algorithm, plus the directory name when labels repeat)."""
    stage: str
    """bc, mid or end."""
    path: Path


def run_label(run: Path) -> str:
    sweep = run / "sweep.json"
    if sweep.exists():
        return json.loads(sweep.read_text())["label"]
    return json.loads((run / "config.json").read_text())["train"]["algo"]


def bc_of(run: Path, bc: Path | None) -> Path:
    """The run's BC start: `bc`, else the checkpoint it was started from (recorded), else a sweep's `<task>/bc`."""
    if bc is not None:
        return bc
    from ogpo.train.checkpoint import load_checkpoint

    meta, _ = load_checkpoint(run, groups=())
    if meta.get("init_checkpoint") and Path(meta["init_checkpoint"]).exists():
        return Path(meta["init_checkpoint"])
    if (run.parent.parent / "bc" / "checkpoints").exists():
        return run.parent.parent / "bc"
    raise OGPOError(f"cannot tell which BC checkpoint {run} started from; pass --bc BC_RUN")


def stages(runs: list[Path], bc: Path | None = None) -> list[Stage]:
    """BC (once per distinct BC start), then each run's middle and last numbered checkpoints."""
    out, seen, labels = [], set(), [run_label(r) for r in runs]
    for run, label in zip(runs, labels):
        if labels.count(label) > 1:
            label = f"{label} ({run.name})"
        start = bc_of(run, bc).resolve()
        if start not in seen:
            seen.add(start)
            out.append(Stage("BC", "bc", start))
        numbered = sorted((p for p in (run / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
        if not numbered:
            raise OGPOError(f"{run} has no checkpoint yet")
        if len(numbered) >= 2:  # the middle of the kept checkpoints (train.keep_checkpoints)
            out.append(Stage(label, "mid", numbered[(len(numbered) - 1) // 2]))
        out.append(Stage(label, "end", numbered[-1]))
    return out


# --------------------------------------------------------------------------------------------------------------
# The command


def analyze(runs: list[Path], out: Path, bc: Path | None = None, states_file: Path | None = None,
            num_states: int = 4, samples: int = 256, embedding: str = "pca", seed: int = 0) -> dict:
    from ogpo.algos import method_spec
    from ogpo.config import RunConfig
    from ogpo.critics import CriticEnsemble
    from ogpo.envs.registry import task_from_metadata
    from ogpo.normalization import Normalizer
    from ogpo.train.checkpoint import load_checkpoint
    from ogpo.train.evaluate import load_acting_policy

    runs = [Path(r) for r in runs]
    plan = stages(runs, bc)
    tasks = {load_checkpoint(s.path, groups=())[0]["task"]["name"] for s in plan}
    if len(tasks) > 1:
        raise OGPOError(f"ogpo analyze compares runs of one task; these are of {', '.join(sorted(tasks))}")
    reference_path = next(s.path for s in plan if s.stage == "end")  # the first run's last checkpoint
    meta, _ = load_checkpoint(reference_path, groups=())
    cfg = RunConfig.from_dict(meta["config"])
    if not method_spec(cfg.train.algo).has_chunk_critic(cfg):
        raise OGPOError(f"the first run ({reference_path}) has no critic of (state, action chunk) ({cfg.train.algo}); "
                        "put a run with a Q ensemble on action chunks (ogpo+, qc, expo, ...) first")
    task = task_from_metadata(meta["task"])
    _, states = load_checkpoint(reference_path, groups=("critic_target",))
    critic = CriticEnsemble(task.obs_dim, cfg.policy.horizon * task.act_dim, cfg.critic)
    critic.load_state_dict(states["critic_target"])
    critic.requires_grad_(False)
    normalizer = Normalizer.from_dict(meta["normalizer"])
    generator = torch.Generator().manual_seed(seed)

    # Critical states: given, or the BC policy's most disputed ones among its demonstration states.
    bc_policy, _, _ = load_acting_policy(plan[0].path)
    if states_file is not None:
        raw = np.load(states_file).astype(np.float32)
    else:
        raw = candidate_states(plan[0].path, task)
    raw = np.unique(raw, axis=0)  # a task whose states repeat (toy-bimodal has one) is analysed once per state
    obs = normalizer.obs(raw)
    if states_file is None:
        with torch.no_grad():
            actions = bc_policy.sample(obs.repeat_interleave(8, 0), "ode", generator)
            disagreement = critic(obs.repeat_interleave(8, 0), actions).std(0).view(len(obs), 8).mean(1)
        obs = obs[disagreement.argsort(descending=True)[:num_states]]
    # Samples [S, K, N, D] of every stage at every critical state.
    drawn = []
    for index, stage in enumerate(plan):
        policy = bc_policy if index == 0 else load_acting_policy(stage.path)[0]
        with torch.no_grad():
            drawn.append(policy.sample(obs.repeat_interleave(samples, 0), "ode", generator).view(len(obs), samples, -1))
    chunks = torch.stack(drawn)  # [S, K, N, D]
    with torch.no_grad():
        flat_obs = obs.repeat_interleave(samples, 0)
        values = torch.stack([critic(flat_obs, c.reshape(-1, c.shape[-1])).mean(0).view(len(obs), samples)
                              for c in chunks])  # [S, K, N]
    # The critic gradient at each state, averaged over the BC samples there: [K, D].
    gradient = torch.stack([critic_gradient(critic, obs[k].expand(samples, -1), chunks[0, k]).mean(0)
                            for k in range(len(obs))])
    shares = [[variance_split(chunks[s, k].numpy(), gradient[k].numpy()) for k in range(len(obs))]
              for s in range(len(plan))]
    root = Path(os.path.commonpath([str(s.path.resolve()) for s in plan]))

    def shown(path: Path) -> str:  # relative to the runs' common folder, so results move with it
        return str(path.resolve().relative_to(root))

    result = {"task": task.name, "root": root.name, "critic": shown(reference_path),
              "states": len(obs), "samples": samples, "stages": []}
    for s, stage in enumerate(plan):
        along = [a for a, _ in shares[s]]
        result["stages"].append({
            "run": stage.run, "stage": stage.stage, "checkpoint": shown(stage.path),
            "variance_along_gradient": float(np.mean(along)), "variance_orthogonal": float(1 - np.mean(along)),
            "total_variance": float(np.mean([chunks[s, k].var(0).sum().item() for k in range(len(obs))])),
            "q_mean": float(values[s].mean()), "q_std": float(values[s].std()),
            "clusters": int(np.median([count_clusters(chunks[s, k].numpy()) for k in range(len(obs))])),
        })
    out.mkdir(parents=True, exist_ok=True)
    plot_embedding(chunks, gradient, plan, out / "embedding.png", embedding)
    plot_variance(result, out / "variance.png")
    plot_values(values, plan, out / "values.png")
    if task.name in WORKSPACES:
        result["trajectories"] = trajectory_diversity(plan, task, out / "trajectories.png", seed)
    (out / "analysis.json").write_text(json.dumps(result, indent=2))
    (out / "report.md").write_text(report_markdown(result))
    return result


def candidate_states(bc_run: Path, task, limit: int = 512) -> np.ndarray:
    """Raw observations to pick critical states from: the BC run's demonstration file, else reset states."""
    from ogpo.data import read_demos

    root = bc_run if (bc_run / "config.json").exists() else bc_run.parent.parent  # a run, or one of its checkpoints
    if (root / task.demo_file).exists():
        observations = read_demos(root / task.demo_file, task).observations
        return observations[np.linspace(0, len(observations) - 1, min(limit, len(observations))).astype(int)]
    env = task.make_env()
    try:
        return np.stack([env.reset(seed=s)[0] for s in range(min(limit, 64))]).astype(np.float32)
    finally:
        env.close()


def trajectory_diversity(plan: list[Stage], task, path: Path, seed: int, episodes: int = 16) -> dict:
    """Rollouts of each stage over the 2-D workspace, drawn, with the entropy of visited cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ogpo.envs.vector import VecEnv
    from ogpo.train.evaluate import load_acting_policy

    where, (low, high) = WORKSPACES[task.name]
    fig, axes = plt.subplots(1, len(plan), figsize=(3.2 * len(plan), 3.2), squeeze=False)
    out = {}
    for ax, stage in zip(axes[0], plan):
        policy, normalizer, _ = load_acting_policy(stage.path)
        envs = VecEnv(task, min(episodes, 8), seed + 7, workers=0)
        envs.start(np.full(envs.num_envs, math.ceil(episodes / envs.num_envs)))
        generator = torch.Generator().manual_seed(seed)
        points, successes, routes = [], 0, []
        path_of = {i: [] for i in range(envs.num_envs)}
        while not envs.all_idle:
            running = np.flatnonzero(envs.running)
            actions = np.zeros((envs.num_envs, policy.horizon, task.act_dim), np.float32)
            with torch.no_grad():
                actions[running] = normalizer.actions_to_env(policy.sample(normalizer.obs(envs.obs[running]), "ode",
                                                                           generator))
            chunk = envs.step_chunk(actions)
            for i in running:
                taken = chunk.next_obs[chunk.stepped[:, i], i, :2] if where == "obs" else actions[i, :1, :2]
                path_of[i] += list(taken)
            for record in chunk.finished:
                route = np.asarray(path_of[record.env_index])
                routes.append((route, record.success))
                points += list(route)
                successes += int(record.success)
                path_of[record.env_index] = []
        envs.close()
        for route, success in routes:
            style = dict(marker="o", ms=3) if len(route) == 1 else {}
            ax.plot(route[:, 0], route[:, 1], color="tab:green" if success else "tab:red", alpha=0.5, lw=1, **style)
        ax.set(xlim=(low, high), ylim=(low, high), title=f"{stage.run} {stage.stage}\n{successes}/{len(routes)} succeed")
        ax.set_aspect("equal")
        out[f"{stage.run}/{stage.stage}"] = {"visit_entropy": visit_entropy(np.asarray(points), low, high),
                                             "success": successes / max(len(routes), 1), "episodes": len(routes)}
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------------------------
# Figures and report


def _colours(plan: list[Stage]) -> list:
    import matplotlib

    palette = matplotlib.colormaps["tab10"]
    names = list(dict.fromkeys(s.run for s in plan))
    return [palette(names.index(s.run) % 10) for s in plan]


def plot_embedding(chunks: Tensor, gradient: Tensor, plan: list[Stage], path: Path, method: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    num_states = chunks.shape[1]
    fig, axes = plt.subplots(1, num_states, figsize=(3.6 * num_states, 3.4), squeeze=False)
    markers = {"bc": "o", "mid": "^", "end": "s"}
    for k, ax in enumerate(axes[0]):
        points = chunks[:, k].reshape(-1, chunks.shape[-1]).numpy()
        if points.shape[1] == 2:  # a 2-D action chunk (toy-bimodal) is drawn as it is
            coords, components, method = points, np.eye(2), "action"
        else:
            coords, _, components = pca_embed(points)
        if method == "umap":
            coords = umap_embed(points)
        coords = coords.reshape(len(plan), -1, 2)
        for s, (stage, colour) in enumerate(zip(plan, _colours(plan))):
            ax.scatter(coords[s, :, 0], coords[s, :, 1], s=4, alpha=0.4, color=colour, marker=markers[stage.stage],
                       label=f"{stage.run} {stage.stage}")
        if method != "umap":  # the mean critic-gradient direction, projected (PCA is linear), from the samples' centre
            arrow = components @ (gradient[k].numpy() / max(float(gradient[k].norm()), 1e-12))
            centre = coords.reshape(-1, 2).mean(0)
            scale = 0.35 * float(np.ptp(coords.reshape(-1, 2), 0).min())
            ax.annotate("", xy=tuple(centre + arrow * scale), xytext=tuple(centre), zorder=5,
                        arrowprops=dict(arrowstyle="-|>", lw=2.5, color="black"))
        ax.set_title(f"state {k}: {method}" + (" (arrow: mean dQ/da)" if method != "umap" else ""), fontsize=9)
    axes[0, -1].legend(fontsize=6, markerscale=3, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def umap_embed(points: np.ndarray) -> np.ndarray:
    try:
        import umap
    except ModuleNotFoundError as err:
        raise OGPOError("--embedding umap needs umap-learn (pip install umap-learn); the default pca does not") from err
    return umap.UMAP(n_components=2, random_state=0).fit_transform(points)


def plot_variance(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{s['run']}\n{s['stage']}" for s in result["stages"]]
    along = [s["variance_along_gradient"] for s in result["stages"]]
    fig, ax = plt.subplots(figsize=(max(4, 1.1 * len(labels)), 3.2))
    ax.bar(labels, along, label="along dQ/da")
    ax.bar(labels, [1 - a for a in along], bottom=along, label="orthogonal")
    ax.set(ylabel="share of action variance", ylim=(0, 1))
    ax.legend(fontsize=7)
    ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_values(values: Tensor, plan: list[Stage], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for s, (stage, colour) in enumerate(zip(plan, _colours(plan))):
        ax.hist(values[s].flatten().numpy(), bins=40, histtype="step", color=colour, density=True,
                ls={"bc": ":", "mid": "--", "end": "-"}[stage.stage], label=f"{stage.run} {stage.stage}")
    ax.set(xlabel="reference critic Q of the sampled chunks", ylabel="density")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report_markdown(result: dict) -> str:
    lines = [f"# How fine-tuning moved the action distribution: {result['task']}", "",
             f"{result['states']} critical states x {result['samples']} ODE samples per stage, scored by the critic "
             f"of `{result['critic']}`. Figures: `embedding.png`, `variance.png`, `values.png`"
             + (", `trajectories.png`" if "trajectories" in result else "") + ".", "",
             "| run | stage | variance along dQ/da | orthogonal | total variance | Q mean | Q std | clusters |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in result["stages"]:
        lines.append(f"| {s['run']} | {s['stage']} | {s['variance_along_gradient']:.3f} | {s['variance_orthogonal']:.3f} "
                     f"| {s['total_variance']:.4f} | {s['q_mean']:.2f} | {s['q_std']:.2f} | {s['clusters']} |")
    if "trajectories" in result:
        lines += ["", "| run / stage | visited-cell entropy (0-1) | success | episodes |", "| --- | --- | --- | --- |"]
        lines += [f"| {name} | {t['visit_entropy']:.3f} | {t['success']:.2f} | {t['episodes']} |"
                  for name, t in result["trajectories"].items()]
    return "\n".join(lines) + "\n"
