"""`ogpo analyze`: the variance split, critic gradients, cluster count and visit entropy against closed forms, and
the command end to end on toy-bimodal runs (figures, report, numbers)."""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from torch import nn

from ogpo.analysis import (advantage_fidelity, count_clusters, critic_gradient, pca_embed, variance_split,
                           visit_entropy)
from ogpo.cli import main


def test_variance_split_is_exact_for_a_known_covariance():
    # Points at +-2 along u and +-1 along v (u, v orthonormal): along-u variance 8/3, total 10/3 -> 0.8 / 0.2.
    u, v = np.array([0.6, 0.8, 0.0]), np.array([-0.8, 0.6, 0.0])
    points = np.stack([2 * u, -2 * u, v, -v])
    along, orthogonal = variance_split(points, 5 * u)  # the direction's length does not matter
    assert math.isclose(along, 0.8, rel_tol=1e-12) and math.isclose(orthogonal, 0.2, rel_tol=1e-12)
    assert np.allclose(variance_split(points, v), (0.2, 0.8))
    assert variance_split(np.ones((5, 3)), u) == (0.0, 0.0)


class LinearCritic(nn.Module):
    """Q_m(s, a) = w_m . a + s.sum(): its mean-over-heads gradient in a is mean_m w_m, everywhere."""

    def __init__(self, weights: torch.Tensor):
        super().__init__()
        self.weights = weights  # [M, D]

    def forward(self, obs, actions):  # -> [M, B], as CriticEnsemble
        return (actions @ self.weights.T + obs.sum(-1, keepdim=True)).T


def test_critic_gradient_is_exact_for_a_linear_critic():
    weights = torch.tensor([[1.0, -2.0, 0.5], [3.0, 0.0, -0.5]])
    grad = critic_gradient(LinearCritic(weights), torch.randn(7, 2), torch.randn(7, 3))
    assert torch.allclose(grad, weights.mean(0).expand(7, -1))


def test_two_kept_modes_are_two_clusters_with_more_variance_orthogonal_to_the_gradient():
    # The toy-bimodal picture: a BC blob spread along the critic gradient (towards the optima) against a fine-tuned
    # policy keeping both optima, which sit apart along the orthogonal direction.
    rng = np.random.default_rng(0)
    gradient = np.array([0.0, 1.0])
    bc = rng.normal([0.0, 0.2], [0.15, 0.3], (400, 2))
    kept = np.concatenate([rng.normal([-0.8, 0.8], 0.03, (200, 2)), rng.normal([0.8, 0.8], 0.03, (200, 2))])
    assert count_clusters(bc) == 1 and count_clusters(kept) == 2
    assert variance_split(kept, gradient)[1] > variance_split(bc, gradient)[1]
    coords, _, components = pca_embed(kept)
    assert abs(components[0] @ np.array([1.0, 0.0])) > 0.99  # the modes' axis is the first principal component
    assert count_clusters(coords) == 2


def test_visit_entropy_is_zero_for_one_cell_and_one_for_uniform_coverage():
    assert visit_entropy(np.full((50, 2), 0.3), -1, 1) == 0.0
    grid = (np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2) + 0.5) / 16 * 2 - 1
    assert math.isclose(visit_entropy(grid, -1, 1), 1.0)


def test_advantage_fidelity_against_closed_forms():
    # Two states, three candidates, two rollouts each; true returns per candidate are the rollout means.
    returns = np.array([[[0.0, 2.0], [3.0, 3.0], [-3.0, -5.0]],   # means 1, 3, -4 (group mean 0)
                        [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]])    # no true advantage anywhere
    exact = advantage_fidelity(np.array([[10.0, 12.0, 5.0], [0.0, 1.0, 2.0]]), returns)  # state 0: q = true + 9
    assert math.isclose(exact["corr_per_state"][0], 1.0) and exact["corr_per_state"][1] == 0.0
    assert exact["informative_per_state"] == [True, False] and math.isclose(exact["corr_informative"], 1.0)
    assert math.isclose(exact["best_of_g_gain"], (3.0 + 0.0) / 2) and math.isclose(exact["oracle_gain"], 1.5)
    assert exact["sign_agreement"] == 1.0  # only state 0's candidates carry a sign
    assert math.isclose(exact["mc_noise_std"], np.mean([np.sqrt(2) / np.sqrt(2), 0, np.sqrt(2) / np.sqrt(2)]) / 2)
    assert math.isclose(exact["true_adv_std"], np.std([1.0, 3.0, -4.0]) / 2)
    reversed_ = advantage_fidelity(-np.array([[1.0, 3.0, -4.0], [0.0, 0.0, 0.0]]), returns)
    assert math.isclose(reversed_["corr_per_state"][0], -1.0) and reversed_["sign_agreement"] == 0.0
    assert math.isclose(reversed_["best_of_g_gain"], (-4.0 + 0.0) / 2)


def test_ogpo_analyze_compares_runs_end_to_end(tmp_path):
    from test_baselines import LOOP_SMALL

    import ogpo

    small = {**LOOP_SMALL, "train.env_steps": 288}
    bc = ogpo.pretrain("toy-bimodal", tmp_path / "bc", overrides=small, progress=False)
    for algo in ("ogpo+", "qc"):
        ogpo.finetune(bc["run_dir"], tmp_path / algo, algo=algo, progress=False, overrides=small)
    out = tmp_path / "analysis"
    assert main(["analyze", str(tmp_path / "ogpo+"), str(tmp_path / "qc"), "--out", str(out),
                 "--num-states", "2", "--samples", "64"]) == 0
    result = json.loads((out / "analysis.json").read_text())
    assert [(s["run"], s["stage"]) for s in result["stages"]] == [
        ("BC", "bc"), ("ogpo+", "mid"), ("ogpo+", "end"), ("qc", "mid"), ("qc", "end")]
    for stage in result["stages"]:
        assert 0 <= stage["variance_along_gradient"] <= 1 and math.isfinite(stage["q_mean"]) and stage["clusters"] >= 1
    assert set(result["trajectories"]) == {"BC/bc", "ogpo+/mid", "ogpo+/end", "qc/mid", "qc/end"}
    for name in ("embedding.png", "variance.png", "values.png", "trajectories.png", "report.md"):
        assert (out / name).stat().st_size > 0, name
    assert "| ogpo+ | end |" in (out / "report.md").read_text()
