"""The method registry and interface: every entry builds a method that implements `Method` and is what its entry
says; the docs' method table lists the registry; and the worked example of adding a method (`ogpo+rank`, one file
and one entry) ranks its chains, is listed by the CLI and trains on toy-pointmaze."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from ogpo import OGPOError
from ogpo.algos import ALGORITHMS, MethodSpec, make_algorithm
from ogpo.algos.base import Method, state_groups
from ogpo.algos.ogpo_rank import OGPORank, rank_advantages
from ogpo.cli import main
from ogpo.config import build_config, import_object
from ogpo.policies import Actor, make_policy
from test_pipeline import POINTMAZE_SMALL, pointmaze_bc_start

TINY = {"policy.hidden_dim": 16, "policy.num_layers": 2, "critic.hidden_dim": 16, "critic.num_layers": 2,
        "critic.num_critics": 2, "actor.num_states": 4, "actor.group_size": 4, "critic.batch_size": 8,
        "actor.bc_batch_size": 8, "dppo.ft_steps": 2, "train.warmup_env_steps": 100}


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_entry_builds_a_method_that_is_what_its_entry_says(name):
    spec = ALGORITHMS[name]
    cfg = build_config("cpu", task="toy-bimodal", algo=name, overrides={**TINY, "policy.kind": spec.policies[0]})
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg, training=False)
    assert isinstance(algo, spec.cls) and isinstance(algo, Method) and isinstance(algo.evaluation_policy(), Actor)
    assert (algo.critic is not None) == spec.q_critic
    assert set(algo.acting_modules()) <= set(algo.modules())
    groups = state_groups(algo)
    assert list(groups) == [*algo.modules(), "algo"] and "counters" in groups["algo"]
    chunks = algo.act(torch.zeros(3, 1), "sde")
    assert chunks.shape == (3, algo.policy.chunk_dim) and chunks.abs().max() <= 1


def test_an_entry_refuses_what_it_does_not_take():
    cfg = build_config("cpu", task="toy-bimodal", algo="awr", overrides={**TINY, "policy.kind": "diffusion"})
    with pytest.raises(OGPOError, match="awr does not take a diffusion policy; it accepts flow"):
        make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    with pytest.raises(OGPOError, match="unknown algorithm 'nope'.*ogpo\\+rank"):
        build_config("cpu", task="toy-bimodal", algo="nope")
    with pytest.raises(OGPOError, match="method class 'ogpo.algos.nope:Nope': cannot import"):
        MethodSpec("ogpo.algos.nope:Nope", "missing").cls
    assert import_object("ogpo.algos.ogpo_rank:OGPORank") is OGPORank


ROOT = Path(__file__).resolve().parents[1]


def test_the_methods_page_lists_the_registry_and_shows_the_example_file_as_it_is():
    text = (ROOT / "docs" / "methods.md").read_text()
    header, *listed = re.findall(r"^\| `([^`]+)` \|", text.split("## The baselines' public code")[0], re.MULTILINE)
    assert header == "--algo" and listed == list(ALGORITHMS)
    source = (ROOT / "ogpo" / "algos" / "ogpo_rank.py").read_text()
    code = source[source.index("from __future__"):].rstrip("\n")
    assert f"```python\n{code}\n```" in text.split("## Adding a method")[1]


# --------------------------------------------------------------------------------------------------------------
# The worked example: ogpo+rank


def test_rank_advantages_keep_only_each_groups_order():
    scores = torch.tensor([[3.0, 1.0, 2.0, 2.5], [0.0, -1.0, 5.0, 4.0]])
    expected = torch.tensor([[0.5, -0.5, -1 / 6, 1 / 6], [-1 / 6, -0.5, 0.5, 1 / 6]])
    torch.testing.assert_close(rank_advantages(scores), expected)
    torch.testing.assert_close(rank_advantages(100 * scores.exp()), expected)  # any increasing transform of Q
    assert torch.allclose(rank_advantages(scores).sum(-1), torch.zeros(2), atol=1e-6)


def test_ogpo_rank_is_ogpo_plus_but_for_its_advantages():
    cfg = build_config("cpu", task="toy-bimodal", algo="ogpo+rank", overrides=TINY)
    plus = build_config("cpu", task="toy-bimodal", algo="ogpo+", overrides=TINY)
    assert {**cfg.to_dict(), "train": {}} == {**plus.to_dict(), "train": {}}  # the same recipe, switches and all
    algo = make_algorithm(make_policy(1, 2, cfg.policy), cfg)
    q = torch.randn(2, 5, 4)  # [M, B, G]
    torch.testing.assert_close(algo.advantages(q), rank_advantages(q.mean(0)))


def test_ogpo_rank_is_listed_by_the_cli_and_trains_on_toy_pointmaze(tmp_path_factory, capsys):
    assert main(["algos"]) == 0 and "ogpo+rank" in capsys.readouterr().out
    _, bc = pointmaze_bc_start(tmp_path_factory, POINTMAZE_SMALL)
    run = tmp_path_factory.mktemp("ft") / "rank"
    flags = [f"--{k}={v}" for k, v in {**POINTMAZE_SMALL, "train.env_steps": 400}.items()
             if not k.startswith(("pretrain.", "policy."))]
    assert main(["finetune", "--algo", "ogpo+rank", "--policy", str(bc), "--run-dir", str(run), *flags]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["env_steps"] == 400 and summary["updates"] > 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    ranked = [r["actor/adv_abs"] for r in rows if "actor/adv_abs" in r]
    assert ranked and all(abs(v - 1 / 3) < 1e-6 for v in ranked)  # G = 4 ranks: mean |A| = (1/2 + 1/6) / 2
    assert json.loads((run / "config.json").read_text())["train"]["algo"] == "ogpo+rank"
