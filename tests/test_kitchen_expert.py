"""The scripted Franka Kitchen expert, its three data regimes, and the Minari data sets written from them."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from ogpo import OGPOError
from ogpo.data import read_demos, write_demos
from ogpo.envs.registry import get_task
from tests.test_readers import kitchen_episode, write_public_minari

pytest.importorskip("gymnasium_robotics")

EPISODES = 3  # about 1.3 s each on one core


def completed(record: dict) -> set[str]:
    """The subtasks an episode record reports completed (over all seven the rollout env tracks)."""
    prefix = "infos/step_task_completions/"
    return {key[len(prefix):] for key, flags in record.items() if key.startswith(prefix) and flags.any()}


@pytest.fixture(scope="module")
def demos() -> dict:
    """Each regime's expert rollouts, shared by the tests (seeded, with the default action noise)."""
    names = ("kitchen-complete", "kitchen-partial", "kitchen-mixed")
    return {name: get_task(name).expert(EPISODES, 0) for name in names}


def test_complete_episodes_do_the_four_subtasks_and_succeed(demos) -> None:
    complete = demos["kitchen-complete"]
    assert complete.num_episodes >= EPISODES - 1 and complete.success.all()  # failures (if any) are dropped
    for record, end, start in zip(complete.episodes, complete.episode_ends, complete.episode_starts):
        assert completed(record) >= {"microwave", "kettle", "light switch", "slide cabinet"}
        assert len(record["actions"]) == end - start <= 280
        assert record["rewards"].sum() == 4 and record["terminations"][-1] and not record["truncations"].any()


def test_partial_and_mixed_episodes_have_the_regimes_structure() -> None:
    from ogpo.envs.kitchen import MICROWAVE_KETTLE_BOTTOM_BURNER_LIGHT, MICROWAVE_KETTLE_LIGHT_SLIDER
    from ogpo.envs.kitchen_expert import draw_plan

    rng = np.random.default_rng(0)
    partial = [draw_plan("partial", MICROWAVE_KETTLE_LIGHT_SLIDER, rng) for _ in range(200)]
    assert {len(plan) for plan in partial} == {1, 2, 3, 4}
    assert all(plan == MICROWAVE_KETTLE_LIGHT_SLIDER[: len(plan)] for plan in partial)
    mixed = [draw_plan("mixed", MICROWAVE_KETTLE_BOTTOM_BURNER_LIGHT, rng) for _ in range(200)]
    assert all(len(plan) == 4 and "slide cabinet" in plan for plan in mixed)
    assert not any(set(plan) >= set(MICROWAVE_KETTLE_BOTTOM_BURNER_LIGHT) for plan in mixed)


def test_partial_and_mixed_rollouts_are_labelled_for_the_tasks_own_subtasks(demos) -> None:
    partial, mixed = demos["kitchen-partial"], demos["kitchen-mixed"]
    assert partial.success.any() and not partial.success.all()  # seed 0: one full episode, two cut short
    assert not mixed.success.any()
    task_sets = {"kitchen-partial": {"microwave", "kettle", "light switch", "slide cabinet"},
                 "kitchen-mixed": {"microwave", "kettle", "bottom burner", "light switch"}}
    for name, subtasks in task_sets.items():
        for record, success in zip(demos[name].episodes, demos[name].success):
            # The reward counts only the task's subtasks: the mixed episodes' slide cabinet earns nothing.
            assert record["rewards"].sum() == len(completed(record) & subtasks)
            assert success == (completed(record) >= subtasks) == record["terminations"].any()
            assert set(k.split("/")[-1] for k in record if k.startswith("observations/desired_goal/")) == subtasks
    assert any("slide cabinet" in completed(record) for record in mixed.episodes)


def test_the_expert_does_its_planned_subtasks_despite_the_action_noise(demos) -> None:
    """Nearly every subtask the partial and mixed episodes planned (redrawn from their seeds) gets done."""
    from ogpo.envs.kitchen_expert import draw_plan
    from ogpo.envs.registry import episode_seed

    planned = done = 0
    for name in ("kitchen-partial", "kitchen-mixed"):
        prefix = "observations/desired_goal/"
        subtasks = tuple(key[len(prefix):] for key in demos[name].episodes[0] if key.startswith(prefix))
        for e, record in enumerate(demos[name].episodes):
            plan = draw_plan(name.split("-")[1], subtasks, np.random.default_rng([episode_seed(0, 0, e), 1]))
            planned, done = planned + len(plan), done + len(completed(record) & set(plan))
    assert done >= 0.8 * planned, (done, planned)


def test_minari_files_round_trip_bit_for_bit(tmp_path: Path, demos) -> None:
    from ogpo.pipeline import generate_demos

    for name, expected in demos.items():
        task = get_task(name)
        path = write_demos(tmp_path / name / task.demo_file, expected)
        assert path == tmp_path / name / "D4RL" / "kitchen" / f"{name.split('-')[1]}-v2"
        back = read_demos(tmp_path / name, task)  # a data-set root: found through task.datasets
        for field in ("observations", "actions", "rewards", "episode_ends", "success"):
            np.testing.assert_array_equal(getattr(back, field), getattr(expected, field), err_msg=f"{name} {field}")
        assert back.env_meta["dataset_id"] == task.datasets[0]
        assert back.env_meta["total_episodes"] == expected.num_episodes
        assert back.env_meta["total_steps"] == len(expected.observations)
    # The pipeline writes the same data set under the directory it is given.
    again = generate_demos("kitchen-mixed", 1, 0, tmp_path / "run")
    np.testing.assert_array_equal(read_demos(tmp_path / "run", get_task("kitchen-mixed")).actions, again.actions)


def test_written_layout_matches_the_public_minari_files(tmp_path: Path, demos) -> None:
    write_demos(tmp_path / "ours", demos["kitchen-mixed"])
    write_public_minari(tmp_path / "public" / "data", [kitchen_episode(np.random.default_rng(0), 3, True)], {})

    def groups(path: Path) -> set[str]:
        with h5py.File(path / "data" / "main_data.hdf5", "r") as file:
            names: list[str] = []
            file["episode_0"].visit(names.append)
            return {name for name in names if isinstance(file["episode_0"][name], h5py.Group)}

    ours, public = groups(tmp_path / "ours"), groups(tmp_path / "public")
    assert public <= ours  # observations, its achieved/desired goal dicts, infos and infos/step_task_completions
    with h5py.File(tmp_path / "ours" / "data" / "main_data.hdf5", "r") as file:
        episode = file["episode_0"]
        steps = len(episode["actions"])
        assert episode["observations/observation"].shape == (steps + 1, 59)
        assert episode["actions"].shape == (steps, 9) and episode["infos/success"].shape == (steps + 1,)
        assert set(episode["observations/desired_goal"]) == {"microwave", "kettle", "bottom burner", "light switch"}
        assert episode.attrs["total_steps"] == steps


def test_writing_a_minari_dir_needs_the_full_episode_records(tmp_path: Path, demos) -> None:
    plain = demos["kitchen-mixed"].select_episodes(np.ones(EPISODES, dtype=bool))  # a DemoSet without records
    with pytest.raises(OGPOError, match="final observation"):
        write_demos(tmp_path / "D4RL" / "kitchen" / "mixed-v2", plain)
