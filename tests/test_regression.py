"""The recorded behaviour of every method stays the same (`tests/regression.py` writes the fixture from the code
before a refactor): the same rows, the same keys, the same numbers."""
from __future__ import annotations

import json
import math

import pytest

from regression import CUBE, FIXTURE, PLATFORM_BOUND, describes, platform_id, platform_rows, pointmaze_overrides, run_rows

RECORDED = json.loads(FIXTURE.read_text())
HERE = platform_id()
SAME_PLATFORM = describes(RECORDED["platform"], HERE)
RTOL = 0.0 if SAME_PLATFORM else 1e-3  # other CPUs' kernels round differently; see tests/regression.py
PLATFORM_ROWS = platform_rows(RECORDED, HERE)
"""This CPU's own rows of the platform-bound runs, where the fixture has them (compared bit for bit)."""


def assert_same_rows(got: list[dict], recorded: list[dict], rtol: float = RTOL) -> None:
    assert len(got) == len(recorded), f"{len(got)} rows, recorded {len(recorded)}"
    for index, (row, old) in enumerate(zip(got, recorded)):
        assert row.keys() == old.keys(), f"row {index}: keys {sorted(set(row) ^ set(old))} differ"
        for key, value in old.items():
            new = row[key]
            if isinstance(value, float) and isinstance(new, float):
                close = math.isclose(new, value, rel_tol=rtol, abs_tol=rtol * 1e-3) or (math.isnan(new) and math.isnan(value))
                assert close, f"row {index} (env step {old.get('env_steps')}): {key} = {new!r}, recorded {value!r}"
            else:
                assert new == value, f"row {index}: {key} = {new!r}, recorded {value!r}"


@pytest.mark.parametrize("name", sorted(RECORDED["runs"]))
def test_run_reproduces_the_recorded_rows(name, tmp_path):
    recorded, rtol = RECORDED["runs"][name], RTOL
    if name in PLATFORM_BOUND and not SAME_PLATFORM:
        if name not in PLATFORM_ROWS:
            pytest.skip(f"{name}'s rows depend on the CPU's rounding and the fixture has none of {HERE}: "
                        "`python tests/regression.py --platform` records them here (tests/regression.py)")
        recorded, rtol = PLATFORM_ROWS[name], 0.0
    task, method = name.split("/")
    overrides = CUBE if task == "cube-single" else pointmaze_overrides(method)
    demos = 10 if task == "cube-single" else 20
    assert_same_rows(run_rows(task, method, overrides, tmp_path, demos), recorded, rtol)
