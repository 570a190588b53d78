"""WSRL on the shared core: a warm-started critic fine-tuned online without the offline data, under OGPO's
policy extraction.

WSRL (Zhou, Peng, Li, Levine, Kumar, "Efficient Online Reinforcement Learning Fine-Tuning Need Not Retain
Offline Data", ICLR 2025, arXiv 2412.07762; code github.com/zhouzypaul/wsrl, read here in its fork
andypeng05/wsrl: `finetune.py`, `experiments/scripts/og_bench_manip/launch_wsrl_finetune.sh`): pretrain offline
(Cal-QL there), then fine-tune online with *no* offline data retained. A warm-up phase first collects
K env steps with the frozen pretrained policy and no updates (`--warmup_steps 5000` in its OGBench scripts),
so the first online batches already match the online state distribution; then plain online TD at a high
update-to-data ratio (`--utd 4`: `update_high_utd` takes 4 critic steps, then one actor step).

Here:

- offline: the same Cal-QL critic pretraining as `calql` (the `calql` section's objective and
  `calql.critic_pretrain_steps`), the actor staying the clip-BC GCP;
- warm-up: the online loop's `train.warmup_env_steps` has exactly WSRL's semantics (the EMA policy acts, which
  nothing updates before then, and nothing touches the pretrained critic); the preset sets WSRL's 5000;
- online: the shared core's plain TD update (no regulariser) on the online replay buffer only
  (`train.demos_in_buffer` must be off), `wsrl.utd` critic updates per update call followed by one actor
  update, so the critic's UTD is `train.utd * wsrl.utd` (paper preset: 1 x 4 = WSRL's 4; cpu preset:
  0.25 x 4 = 1, four times the other methods' critic updates at the same actor-update count).
"""

from __future__ import annotations

from collections import defaultdict

from torch import Tensor

from ogpo import OGPOError
from ogpo.algos.base import Algorithm
from ogpo.algos.calql import CalQL
from ogpo.buffers import ReplayBuffer


class WSRL(CalQL):
    """Cal-QL-pretrained critic, warm-up without updates, then high-UTD plain TD on online data only."""

    name = "wsrl"

    def check_config(self) -> None:
        t = self.cfg.train
        if t.demos_in_buffer:
            raise OGPOError("wsrl does not retain offline data: set train.demos_in_buffer false (the wsrl preset does)")
        if self.cfg.wsrl.utd < 1:
            raise OGPOError(f"wsrl.utd must be at least 1, got {self.cfg.wsrl.utd}")
        if t.warmup_env_steps >= t.env_steps:
            raise OGPOError(f"wsrl's warm-up (train.warmup_env_steps {t.warmup_env_steps}) covers the whole run "
                            f"(train.env_steps {t.env_steps}), so no update would run; lower train.warmup_env_steps")

    make_replay = Algorithm.make_replay  # a plain buffer: online TD needs no Monte-Carlo returns
    update_critic = Algorithm.update_critic  # plain TD (half from the success buffer with actor.critic_on_success)

    def update(self, replay: ReplayBuffer) -> dict[str, Tensor]:
        """`wsrl.utd` critic updates, then an actor update on every `train.actor_update_every`-th call."""
        utd = self.cfg.wsrl.utd
        with_actor = (self.critic_updates // utd) % self.cfg.train.actor_update_every == 0
        sums: dict[str, Tensor] = defaultdict(float)
        for _ in range(utd):
            for k, v in self.update_critic(replay).items():
                sums[k] = sums[k] + v
        metrics = {k: v / utd for k, v in sums.items()}
        if with_actor:
            metrics.update(self.update_actor(replay))
        return metrics
