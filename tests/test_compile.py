"""`train.compile`: compiled networks and losses give the eager updates and the eager checkpoint layout."""

from __future__ import annotations

import pytest
import torch

from helpers import filled_replay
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


def test_cudagraphs_needs_cuda():
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo", overrides={**TINY, "train.compile": "cudagraphs"})
    with pytest.raises(OGPOError, match="CUDA"):
        make_algorithm(make_policy(1, 2, cfg.policy), cfg)
