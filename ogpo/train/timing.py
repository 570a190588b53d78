"""Where a run's wall time goes: seconds summed per named phase of the online loop.

Top-level phases (no slash) do not overlap, so with `other` (the loop's wall time minus their sum) they split the
loop's wall time: `sim` (training env steps), `act` (the rollout chunks: best-of-N chains and critic scoring),
`replay` (storing the chunk), `update`, `eval`, `checkpoint`, `log`. A name with a slash is a part of the phase
before its first slash: `update/critic`, `update/critic_success`, `update/actor`; `eval/<rule>/sim` and
`eval/<rule>/policy` for each evaluated rule (`online`, `acting`). On CUDA the phases time the host, which
queues kernels asynchronously; the split is meant for CPU runs and for the simulator's share.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator


class PhaseTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._start = time.perf_counter()

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - start

    def wall(self) -> float:
        """Seconds since the timer was made."""
        return time.perf_counter() - self._start

    def split(self) -> dict[str, float]:
        """Seconds per phase, with `other` (the wall time the top-level phases leave) and `wall`."""
        wall = self.wall()
        top = sum(s for phase, s in self.seconds.items() if "/" not in phase)
        return {**dict(sorted(self.seconds.items())), "other": max(0.0, wall - top), "wall": wall}


def shares(split: dict[str, float]) -> dict[str, float]:
    """Fractions of the wall time per phase of `PhaseTimer.split()` (parts as fractions of the whole wall time too)."""
    wall = split["wall"]
    return {phase: s / wall for phase, s in split.items() if phase != "wall"} if wall > 0 else {}
