"""OGPO+rank: OGPO+ whose advantages are the chains' ranks within their group, not their centred critic values.
The worked example of adding a method (docs/methods.md, "Adding a method"): this file and one registry entry.

OGPO's advantage A = Q - mean_group(Q) scales the PPO step with the critic's values, which drift and spread while
TD learns (`actor.group_std_norm`, GRPO's normalisation, divides by the group's spread instead). A rank keeps only
the order of a state's G chains: the best gets +1/2, the worst -1/2, the others evenly in between, whatever the
scale of Q or a single outlier.
"""

from __future__ import annotations

from torch import Tensor

from ogpo.algos.ogpo import OGPO
from ogpo.critics import aggregate


def rank_advantages(scores: Tensor) -> Tensor:
    """Centred ranks [B, G] in [-1/2, 1/2] of the group scores [B, G] (ties in index order); each row sums to 0."""
    ranks = scores.argsort(-1).argsort(-1).to(scores.dtype)  # [B, G]: 0 for a state's lowest-scored chain
    return ranks / (scores.shape[-1] - 1) - 0.5


class OGPORank(OGPO):
    """OGPO(+) with rank advantages; the critic, the chains, the clipped surrogate and the cloning term are OGPO's."""

    name = "ogpo+rank"

    def advantages(self, q: Tensor) -> Tensor:
        """q [M, B, G] -> [B, G]: the ranks of the heads' aggregate (`critic.target_aggregation`) in each group."""
        return rank_advantages(aggregate(q, self.cfg.critic.target_aggregation))
