"""`train.compile`: compiled networks and losses give the eager updates, acting and checkpoint layout (OGPO+ and
the baselines QC, DSRL, EXPO)."""

from __future__ import annotations

import pytest
import torch

from helpers import fill_noise_chunks, filled_replay
from ogpo import OGPOError
from ogpo.algos import make_algorithm
from ogpo.config import build_config
from ogpo.policies import make_policy

TINY = {"policy.hidden_dim": 16, "policy.num_layers": 2, "policy.denoising_steps": 3, "critic.hidden_dim": 16,
        "critic.num_layers": 2, "critic.num_critics": 2, "critic.batch_size": 8, "actor.num_states": 4,
        "actor.group_size": 4, "actor.bc_batch_size": 8}


def updated_algo(compile_mode: str, updates: int = 3):
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo+", overrides={**TINY, "train.compile": compile_mode})
    torch.manual_seed(0)
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    replay = filled_replay(random_ends=True)
    torch.manual_seed(1)
    metrics = [algo.update(replay) for _ in range(updates)]
    return algo, metrics


def test_inductor_updates_match_eager_and_keep_parameter_names():
    eager, eager_metrics = updated_algo("none")
    compiled, compiled_metrics = updated_algo("inductor")
    assert compiled.policy.velocity._compiled_call_impl is not None  # the network really runs compiled
    for loss in ("td_loss", "extraction_loss"):  # and each loss as one whole graph, drawing eager's noise
        assert hasattr(getattr(compiled, loss), "_torchdynamo_orig_callable"), loss
        assert not hasattr(getattr(eager, loss), "_torchdynamo_orig_callable"), loss
    for name in ("policy", "critic", "policy_target", "critic_target"):
        a, b = eager.modules()[name].state_dict(), compiled.modules()[name].state_dict()
        assert a.keys() == b.keys(), name  # checkpoints load either way
        for key in a:
            torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=f"{name}.{key}")
    for m_eager, m_compiled in zip(eager_metrics, compiled_metrics):
        torch.testing.assert_close(m_compiled["actor/extraction_loss"], m_eager["actor/extraction_loss"], rtol=1e-4,
                                   atol=1e-6)


def updated_baseline(name: str, compile_mode: str, updates: int = 3):
    """A tiny baseline after `updates` updates (critic and actor), its metrics, and its acting on 5 states."""
    cfg = build_config("cpu", task="toy-bimodal", algo=name, overrides={
        **TINY, "qc.best_of_n": 4, "expo.num_samples": 4, "critic.discount": 0.9, "train.compile": compile_mode})
    torch.manual_seed(0)
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    if name == "dsrl":
        fill_noise_chunks(algo)
    replay = filled_replay(random_ends=True)
    torch.manual_seed(1)
    metrics = [algo.update(replay) for _ in range(updates)]
    acted = algo.act(torch.linspace(-1, 1, 5)[:, None], "sde", torch.Generator().manual_seed(2))
    return algo, metrics, acted


@pytest.mark.parametrize("name", ["qc", "dsrl", "expo"])
def test_baselines_compiled_updates_and_acting_match_eager(name):
    eager, eager_metrics, eager_acted = updated_baseline(name, "none")
    compiled, compiled_metrics, compiled_acted = updated_baseline(name, "inductor")
    assert hasattr(compiled.td_loss, "_torchdynamo_orig_callable")  # the TD loss (best-of-N targets) as one graph
    for name_, module in eager.modules().items():
        a, b = module.state_dict(), compiled.modules()[name_].state_dict()
        assert a.keys() == b.keys(), name_
        for key in a:
            torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=f"{name_}.{key}")
    for m_eager, m_compiled in zip(eager_metrics, compiled_metrics):
        assert m_eager.keys() == m_compiled.keys()
        for key in m_eager:
            torch.testing.assert_close(m_compiled[key], m_eager[key], rtol=1e-4, atol=1e-5, msg=key)
    torch.testing.assert_close(compiled_acted, eager_acted, rtol=1e-4, atol=1e-5)


def test_cudagraphs_needs_cuda():
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo", overrides={**TINY, "train.compile": "cudagraphs"})
    with pytest.raises(OGPOError, match="CUDA"):
        make_algorithm(make_policy(1, 2, cfg.policy), cfg)
