"""`ogpo report`: closed-form statistics over seeds, curves on a common grid, grouping, and the CLI outputs."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import ogpo
from ogpo import OGPOError
from ogpo.cli import main
from ogpo.config import build_config
from ogpo.report import (
    bootstrap_iqm_ci,
    common_grid,
    dip,
    env_steps_cell,
    find_runs,
    group_runs,
    iqm,
    legend_labels,
    steps_to_threshold,
    summarize,
    t_interval,
    verdict,
    wall_cell,
    welch_interval,
)

T_975 = {1: 12.706204736174707, 2: 4.302652729911275, 4: 2.7764451051977987}  # Student-t 97.5% quantiles by df

# Two seeds with irregular eval steps (environments step in chunks), on the common grid 0, 2000, ..., 8000.
SEED_A = ((0, 0.4), (2005, 0.2), (4021, 0.5), (6010, 0.8), (8003, 0.9))
SEED_B = ((0, 0.4), (1990, 0.2), (3990, 0.5), (6000, 0.8), (8000, 0.8))


def write_run(path, evals, algo="ogpo+", seed=0, overrides=None, sweep=None, preset="cpu", commits=None,
              grid_file=None, start=None):
    """A fine-tuning run directory in the layout RunDir writes: config.json, metrics.jsonl (+ sweep.json, with
    `grid_file`; + provenance.json with `commits` and the BC `start`'s policy checksum)."""
    overrides = {"train.seed": seed, "train.eval_every": 2000, "train.env_steps": 8000, **(overrides or {})}
    cfg = build_config(preset, task="toy-pointmaze", algo=algo, overrides=overrides)
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(cfg.to_dict()))
    rows = [{"phase": "critic_pretrain", "env_steps": 0, "time_s": 0.1, "critic/loss": 1.0}]
    for i, (steps, success) in enumerate(evals):
        if steps:  # a training row before each evaluation after the BC start
            rows.append({"phase": "online", "env_steps": steps - 5, "time_s": i + 0.5, "train/success_rate": 0.0})
        rows.append({"phase": "online", "env_steps": steps, "time_s": i + 1.0, "eval/success_rate": success,
                     "eval/episodes": 64, "eval/return": success, "eval/length": 100.0})
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if sweep is not None:
        (path / "sweep.json").write_text(json.dumps({"task": "toy-pointmaze", "method": algo, "seed": seed,
                                                     "label": sweep, "grid_file": grid_file,
                                                     "overrides": {k: v for k, v in overrides.items() if k != "train.seed"}}))
    if commits is not None:
        start = {} if start is None else {"start": {"policy_sha256": start}}
        (path / "provenance.json").write_text(json.dumps({"ogpo_version": "0.1.0", "commits": commits, **start}))
    return path


def write_bc_run(path):
    """A clip-BC pretraining run: evaluations, but no online ones."""
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(build_config("cpu", task="toy-pointmaze").to_dict()))
    row = {"phase": "pretrain", "env_steps": 0, "time_s": 1.0, "bc_step": 250, "eval/success_rate": 0.3,
           "eval/episodes": 50, "eval/return": 0.3, "eval/length": 90.0}
    (path / "metrics.jsonl").write_text(json.dumps(row) + "\n")


def lerp(x, x0, y0, x1, y1):
    return y0 + (y1 - y0) * (x - x0) / (x1 - x0)


def test_t_interval_is_the_closed_form_student_t():
    mean, half = t_interval(np.array([0.2, 0.4, 0.6]))
    assert mean == pytest.approx(0.4)
    assert half == pytest.approx(T_975[2] * 0.2 / math.sqrt(3))
    curves = np.array([[0.0, 0.2], [0.0, 0.4], [0.0, 0.6]])  # (S=3, G=2): per grid point
    mean, half = t_interval(curves)
    np.testing.assert_allclose(mean, [0.0, 0.4])
    np.testing.assert_allclose(half, [0.0, T_975[2] * 0.2 / math.sqrt(3)])
    assert t_interval(np.array([0.7]))[1] is None  # one seed: no band


def test_iqm_is_the_mean_of_the_middle_half_with_a_deterministic_bootstrap():
    values = np.array([0.0, 0.1, 0.5, 0.6, 0.7, 1.0, 0.2, 0.9])  # sorted middle four: 0.2, 0.5, 0.6, 0.7
    assert iqm(values) == pytest.approx(0.5)
    assert iqm(np.array([0.1, 0.3, 0.4, 0.5, 0.9])) == pytest.approx(0.4)  # 5 seeds: one trimmed at each end
    low, high = bootstrap_iqm_ci(values)
    assert low < 0.5 < high and (low, high) == bootstrap_iqm_ci(values)
    assert bootstrap_iqm_ci(np.full(6, 0.25)) == pytest.approx((0.25, 0.25))


def test_curves_on_the_common_grid_thresholds_and_dip(tmp_path):
    runs = find_runs([write_run(tmp_path / "a", SEED_A, seed=0), write_run(tmp_path / "b", SEED_B, seed=1)])
    s = summarize(sorted(runs, key=lambda r: r.seed))
    grid = [0, 2000, 4000, 6000, 8000]
    assert s["curve"]["env_steps"] == grid
    a = [0.4, lerp(2000, 0, 0.4, 2005, 0.2), lerp(4000, 2005, 0.2, 4021, 0.5), lerp(6000, 4021, 0.5, 6010, 0.8),
         lerp(8000, 6010, 0.8, 8003, 0.9)]
    b = [0.4, lerp(2000, 1990, 0.2, 3990, 0.5), lerp(4000, 3990, 0.5, 6000, 0.8), 0.8, 0.8]
    mean = (np.array(a) + np.array(b)) / 2
    np.testing.assert_allclose(s["curve"]["mean"], mean)
    assert mean[2] < 0.5 < mean[3] and mean[3] < 0.8 < mean[4]  # interpolation moves the crossings off 4000/6000
    assert s["steps_to"]["0.5"] == {"env_steps": 6000, "seeds_reached": 2}
    assert s["steps_to"]["0.8"] == {"env_steps": 8000, "seeds_reached": 2}
    assert steps_to_threshold(np.array(grid), mean, 0.95) is None
    assert s["start"] == pytest.approx(0.4)
    assert s["dip"]["value"] == pytest.approx(0.4 - mean[1]) and s["dip"]["env_steps"] == 2000
    assert dip(np.array([0, 1, 2]), np.array([0.5, 0.6, 0.7])) == (0.0, 0)  # never below the start
    assert env_steps_cell(s) == "8,000"  # the seeds reached their budget
    stopped = summarize(find_runs([write_run(tmp_path / "c", SEED_A[:3], seed=0)]))  # a run stopped at 4k of 8k
    assert stopped["evaluated_to"] == 4000 and env_steps_cell(stopped) == "4,000 of 8,000"
    assert s["final"]["mean"] == pytest.approx(0.85)
    assert s["final"]["ci"] == pytest.approx(T_975[1] * np.std([0.9, 0.8], ddof=1) / math.sqrt(2))
    assert s["final_iqm"] is None  # fewer than 5 seeds
    # The grid stops at the last step every seed reached.
    assert common_grid([np.array([0, 2005, 3990]), np.array([0, 1990, 4021, 6000])], 2000).tolist() == [0, 2000]


def test_runs_group_by_sweep_label_and_label_by(tmp_path):
    write_run(tmp_path / "ppo0", SEED_A, seed=0)
    write_run(tmp_path / "nested" / "ppo1", SEED_B, seed=1)
    write_run(tmp_path / "bon0", SEED_A, seed=0, overrides={"actor.extraction": "best_of_n"})
    write_run(tmp_path / "sweep" / "dppo0", SEED_B, algo="dppo", seed=0, sweep="dppo long")
    write_bc_run(tmp_path / "bc")
    with pytest.raises(OGPOError, match="both seed 0 of 'ogpo\\+'.*--label-by"):
        group_runs(find_runs([tmp_path]))
    runs = find_runs([tmp_path, tmp_path / "ppo0"], ("actor.extraction",))  # overlapping paths count once
    labels = {label: [r.seed for r in group] for label, group in group_runs(runs)["toy-pointmaze"].items()}
    assert labels == {"dppo long actor.extraction=ppo": [0], "ogpo+ actor.extraction=best_of_n": [0],
                      "ogpo+ actor.extraction=ppo": [0, 1]}
    with pytest.raises(OGPOError, match="actor.nope"):
        find_runs([tmp_path], ("actor.nope",))
    # a run written before a config field existed reads as that field's default
    config = json.loads((tmp_path / "bon0" / "config.json").read_text())
    del config["actor"]["critic_warmup_updates"]
    (tmp_path / "bon0" / "config.json").write_text(json.dumps(config))
    runs = find_runs([tmp_path / "bon0", tmp_path / "ppo0"], ("actor.critic_warmup_updates",))
    assert sorted(r.label for r in runs) == ["ogpo+ actor.critic_warmup_updates=0"] * 2


def test_cli_writes_plot_markdown_and_json(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for seed in range(5):
        evals = [(s + int(rng.integers(0, 30)) * (s > 0), float(v)) for s, v in
                 zip(range(0, 8001, 2000), np.clip([0.4, 0.3, 0.6, 0.8, 0.9] + rng.normal(0, 0.05, 5), 0, 1))]
        write_run(tmp_path / "runs" / f"ogpo+-{seed}", evals, seed=seed)
    write_run(tmp_path / "runs" / "dppo-0", SEED_A, algo="dppo", seed=0)
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--title", "toy sweep"]) == 0
    assert (out / "toy-pointmaze.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "report.md").read_text()
    assert capsys.readouterr().out == text
    assert text.startswith("# toy sweep") and "![toy-pointmaze](toy-pointmaze.png)" in text
    report = json.loads((out / "report.json").read_text())
    labels = report["tasks"]["toy-pointmaze"]["labels"]
    assert labels["ogpo+"]["seeds"] == [0, 1, 2, 3, 4] and labels["dppo"]["seeds"] == [0]
    final = labels["ogpo+"]["final"]
    assert final["mean"] == pytest.approx(np.mean(final["values"]))
    assert final["ci"] == pytest.approx(T_975[4] * np.std(final["values"], ddof=1) / math.sqrt(5))
    assert labels["ogpo+"]["final_iqm"]["iqm"] == pytest.approx(np.mean(np.sort(final["values"])[1:4]))
    assert labels["dppo"]["final_iqm"] is None and labels["dppo"]["curve"]["ci_low"] is None
    row = next(line for line in text.splitlines() if line.startswith("| ogpo+ |"))
    assert f"{final['mean']:.2f} ± {final['ci']:.2f}" in row and "| 8,000 | 64 |" in row
    dppo_row = next(line for line in text.splitlines() if line.startswith("| dppo |"))
    assert "| 1 | 0.40 | 0.90 | — |" in dppo_row


def test_the_episodes_column_names_a_final_evaluation_larger_than_those_between(tmp_path):
    run = write_run(tmp_path / "runs" / "a", SEED_A, overrides={"train.eval_episodes": 25,
                                                                 "train.endpoint_eval_episodes": 50})
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    rows[-1]["eval/episodes"] = 50  # the endpoint evaluation, as the loop runs it
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    report, text = ogpo.report.build_report([tmp_path / "runs"], tmp_path / "out")
    summary = report["tasks"]["toy-pointmaze"]["labels"]["ogpo+"]
    assert (summary["eval_episodes"], summary["final_episodes"]) == ([25], [50])
    assert "| 8,000 | 25 (final 50) |" in text


def test_report_gives_each_runs_wall_time(tmp_path):
    write_run(tmp_path / "runs" / "a", SEED_A, seed=0)
    write_run(tmp_path / "runs" / "b", SEED_B, seed=1)
    report, text = ogpo.report.build_report([tmp_path / "runs"], tmp_path / "out")
    # the last metrics row's time_s and env steps (write_run: the i-th evaluation at time_s i + 1)
    assert report["tasks"]["toy-pointmaze"]["labels"]["ogpo+"]["wall"] == [
        {"seed": 0, "seconds": 5.0, "env_steps": 8003}, {"seed": 1, "seconds": 5.0, "env_steps": 8000}]
    assert "- toy-pointmaze ogpo+: seed 0: 5 s for 8,003 env steps (1600.6 env steps/s); seed 1: 5 s" in text
    assert (wall_cell({"seed": 2, "seconds": 5580.0, "env_steps": 50_000})
            == "seed 2: 1 h 33 min for 50,000 env steps (9.0 env steps/s)")


def test_no_runs_is_a_clear_error(tmp_path, capsys):
    write_bc_run(tmp_path / "bc")  # only a pretraining run: nothing to report
    with pytest.raises(OGPOError, match=f"no fine-tuning runs .* under {tmp_path}"):
        find_runs([tmp_path])
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "report")]) == 2
    assert str(tmp_path) in capsys.readouterr().err and not (tmp_path / "report").exists()


def test_max_env_steps_compares_runs_of_different_lengths_at_one_budget(tmp_path):
    write_run(tmp_path / "a", SEED_A, seed=0)
    write_run(tmp_path / "b", SEED_B, seed=1)
    runs = find_runs([tmp_path], max_env_steps=4021)
    s = summarize(sorted(runs, key=lambda r: r.seed))
    assert s["curve"]["env_steps"] == [0, 2000]  # seed B's last evaluation within the budget is at 3990
    assert s["final"]["values"] == [0.5, 0.5]  # each seed's last evaluation at or below 4021
    assert s["env_steps"] == [4021]


def test_report_pools_the_last_q_vs_mc_evaluation_and_reads_the_chosen_metric(tmp_path):
    from ogpo.report import build_report
    from ogpo.train.rundir import write_q_vs_mc

    for seed, bias in ((0, 1.0), (1, 3.0)):
        run = write_run(tmp_path / f"seed{seed}", SEED_A, seed=seed)
        write_q_vs_mc(run, 0, [(0.0, -5.0), (1.0, -4.0)])  # an earlier evaluation: not the one reported
        write_q_vs_mc(run, 8003, [(mc + bias, mc) for mc in (-3.0, -2.0, -1.0)])
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        for row in rows:
            if "eval/success_rate" in row:
                row["eval_acting/success_rate"] = 1.0
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    report, text = build_report([tmp_path], tmp_path / "out")
    entry = report["tasks"]["toy-pointmaze"]
    per_run = entry["labels"]["ogpo+"]["q_vs_mc"]
    assert [r["bias"] for r in per_run] == [1.0, 3.0] and all(r["corr"] == pytest.approx(1.0) for r in per_run)
    assert (tmp_path / "out" / entry["q_vs_mc_plot"]).exists() and "| ogpo+ | 2.00 | 1.00 |" in text
    assert entry["labels"]["ogpo+"]["runs"] == ["seed0", "seed1"]  # relative: no machine's directories
    acting, _ = build_report([tmp_path], tmp_path / "acting", metric="eval_acting")
    assert acting["tasks"]["toy-pointmaze"]["labels"]["ogpo+"]["final"]["mean"] == 1.0
    assert "steps to 95%" in text


def test_kept_records_rebuild_the_report_once_the_run_directories_are_gone(tmp_path):
    from ogpo.train.rundir import write_q_vs_mc

    for seed, evals in ((0, SEED_A), (1, SEED_B)):
        run = write_run(tmp_path / "sweep" / "toy" / f"seed{seed}", evals, seed=seed, sweep="ogpo+", commits=["abc"])
        write_q_vs_mc(run, 0, [(0.0, -5.0), (1.0, -4.0)])
        write_q_vs_mc(run, int(evals[-1][0]), [(mc + seed, mc) for mc in (-3.0, -2.0, -1.0)])
        (run / "checkpoints").mkdir()
        (run / "checkpoints" / "model.safetensors").write_bytes(b"weights")
    out = tmp_path / "report"
    interim = out / "runs" / "toy" / "seed0" / "q_vs_mc"  # an interim report kept an earlier evaluation
    interim.mkdir(parents=True)
    (interim / "4000.json").write_text("[]")
    assert main(["report", str(tmp_path / "sweep"), "--out", str(out), "--keep-records"]) == 0
    first = json.loads((out / "report.json").read_text())
    kept = sorted(str(p.relative_to(out / "runs")) for p in (out / "runs").rglob("*") if p.is_file())
    assert kept == [f"toy/seed{s}/{name}" for s in (0, 1) for name in
                    ("config.json", "metrics.jsonl", "provenance.json", f"q_vs_mc/{8003 if s == 0 else 8000}.json",
                     "sweep.json")]  # the last Q-vs-MC evaluation only, and no checkpoints
    shutil.rmtree(tmp_path / "sweep")
    assert main(["report", str(out / "runs"), "--out", str(out), "--keep-records"]) == 0
    assert json.loads((out / "report.json").read_text()) == first


def test_legend_labels_keep_only_the_words_that_differ():
    labels = ["ogpo+ actor.lr=0.0001 actor.tau=0.02", "ogpo+ actor.lr=1e-05 actor.tau=0.02", "ogpo actor.lr=0.0001 actor.tau=0.02"]
    assert legend_labels(labels) == ["ogpo+ actor.lr=0.0001", "ogpo+ actor.lr=1e-05", "ogpo actor.lr=0.0001"]
    assert legend_labels(["ogpo+ actor.lr=0.0001"]) == ["ogpo+ actor.lr=0.0001"]  # one line keeps its whole label
    assert legend_labels(["ogpo+", "ogpo+ x=1"]) == ["ogpo+", "x=1"]


def test_report_records_the_commit_grid_preset_and_overrides_the_runs_came_from(tmp_path):
    from ogpo.report import build_report

    a, b = "a" * 40, "b" * 40 + "+dirty"
    start, rebuilt = "d" * 64, "e" * 64  # one BC start's policy checksum, and a start rebuilt on another machine
    sweep = {"sweep": "ogpo+", "grid_file": "grids/toy.toml", "overrides": {"actor.lr": 1e-4}, "commits": [a],
             "start": start}
    for seed in (0, 1):
        write_run(tmp_path / "sweep" / f"seed{seed}", SEED_A, seed=seed, **sweep)
    report, text = build_report([tmp_path / "sweep"], tmp_path / "one")
    overrides = {"train.eval_every": 2000, "train.env_steps": 8000, "actor.lr": 1e-4}  # the sweep's, seed aside
    assert report["provenance"] == {"commit": a, "grid_file": "grids/toy.toml", "preset": "cpu", "overrides": overrides,
                                    "start": start}
    assert json.loads((tmp_path / "one" / "report.json").read_text())["provenance"] == report["provenance"]
    assert (f"Provenance: commit `{a[:12]}`, grid `grids/toy.toml`, preset `cpu`, overrides "
            f"`train.eval_every=2000, train.env_steps=8000, actor.lr=0.0001`, BC start `{start[:12]}`."
            ) in text.splitlines()

    # Runs that disagree: another commit (resumed under a third one) from another BC start, the paper preset, no
    # sweep, none recorded.
    write_run(tmp_path / "other" / "resumed", SEED_B, seed=2, commits=[b, a], start=rebuilt)
    write_run(tmp_path / "other" / "paper", SEED_B, seed=3, preset="paper", commits=[b])
    write_run(tmp_path / "other" / "old", SEED_B, seed=4)  # written before runs recorded their commit
    report, text = build_report([tmp_path], tmp_path / "all")
    provenance = report["provenance"]
    assert provenance["commit"] == [{"value": a, "runs": ["sweep/seed0", "sweep/seed1"]},
                                    {"value": f"{b}, {a}", "runs": ["other/resumed"]},
                                    {"value": b, "runs": ["other/paper"]}, {"value": None, "runs": ["other/old"]}]
    assert provenance["preset"] == [{"value": "cpu", "runs": ["sweep/seed0", "sweep/seed1", "other/resumed",
                                                               "other/old"]}, {"value": "paper", "runs": ["other/paper"]}]
    assert provenance["grid_file"] == [{"value": "grids/toy.toml", "runs": ["sweep/seed0", "sweep/seed1"]},
                                       {"value": "", "runs": ["other/resumed", "other/paper", "other/old"]}]
    line = next(line for line in text.splitlines() if line.startswith("Provenance: "))
    assert (f"commit `{a[:12]}` (2 runs); `{b[:12]}+dirty`, `{a[:12]}` (1 run); `{b[:12]}+dirty` (1 run); "
            "not recorded (1 run)") in line
    assert "preset `cpu` (4 runs); `paper` (1 run)" in line and "grid `grids/toy.toml` (2 runs); none (3 runs)" in line
    assert "not recorded (3 runs)" in line  # no sweep: the overrides of a plain run are not recorded
    assert provenance["start"] == [{"value": start, "runs": ["sweep/seed0", "sweep/seed1"]},
                                   {"value": rebuilt, "runs": ["other/resumed"]},
                                   {"value": None, "runs": ["other/paper", "other/old"]}]
    assert f"BC start `{start[:12]}` (2 runs); `{rebuilt[:12]}` (1 run); not recorded (2 runs)" in line


def test_runs_record_the_commit_they_were_trained_under(tmp_path, monkeypatch):
    """RunDir writes provenance.json at a run's start; a resume under other code adds its commit."""
    import subprocess

    from ogpo.train import rundir
    from ogpo.train.rundir import RunDir, read_provenance, source_commit

    cfg = build_config("cpu", task="toy-pointmaze")
    RunDir(tmp_path / "run", cfg).close()
    commit = source_commit()
    assert read_provenance(tmp_path / "run") == {"ogpo_version": ogpo.__version__, "commits": [commit] if commit else []}
    if commit is not None:  # ogpo runs from its git checkout here: the commit is HEAD's
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(ogpo.__file__).parent).stdout.strip()
        assert commit in (head, f"{head}+dirty")
    monkeypatch.setattr(rundir, "source_commit", lambda: "c" * 40)
    RunDir(tmp_path / "run", cfg, resume=True).close()
    RunDir(tmp_path / "run", cfg, resume=True).close()  # the same code again: no second entry
    assert read_provenance(tmp_path / "run")["commits"] == [*([commit] if commit else []), "c" * 40]
    assert read_provenance(tmp_path) is None


def test_welch_interval_is_scipys_unequal_variance_interval_and_the_verdict_reads_its_sign():
    a, b = np.array([0.96, 0.90, 1.00]), np.array([0.52, 0.80, 0.64, 0.70])
    interval = welch_interval(a, b)
    expected = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert interval["difference"] == pytest.approx(a.mean() - b.mean())
    assert (interval["ci_low"], interval["ci_high"]) == pytest.approx((expected.low, expected.high))
    assert verdict(interval) == "holds" and verdict(welch_interval(b, a)) == "does not hold"
    assert verdict(welch_interval(a, a[::-1] - 0.01)) == "not shown"  # the interval covers 0
    assert welch_interval(a, b[:1]) is None and verdict(None) == "not shown"
    constant = welch_interval(np.ones(3), np.full(3, 0.5))  # no spread: the interval is the difference
    assert constant["ci_low"] == constant["ci_high"] == 0.5 and verdict(constant) == "holds"


def test_versus_compares_final_success_and_area_and_withholds_a_verdict_from_unfinished_runs(tmp_path, capsys):
    steps = range(0, 8001, 2000)
    curves = {"ogpo+": [(0.4, 0.6, 0.8, 0.9, 0.95), (0.4, 0.7, 0.8, 0.9, 1.0), (0.4, 0.6, 0.9, 1.0, 0.9)],
              "qc": [(0.4, 0.3, 0.4, 0.5, 0.5), (0.4, 0.4, 0.5, 0.5, 0.6), (0.4, 0.3, 0.3, 0.4, 0.4)],
              "dsrl": [(0.4, 0.9, 1.0, 0.9, 1.0), (0.4, 0.2, 0.3, 0.5, 0.7), (0.4, 0.8, 0.9, 1.0, 1.0)],
              "expo": [(0.4, 0.2, 0.2, 0.3, 0.3), (0.4, 0.1, 0.2, 0.2, 0.3), (0.4, 0.2, 0.1)]}  # seed 2 stopped at 4k
    for label, seeds in curves.items():
        for seed, curve in enumerate(seeds):
            write_run(tmp_path / "runs" / label / f"seed{seed}", list(zip(steps, curve)), seed=seed, sweep=label)
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "runs"), "--out", str(out), "--versus", "ogpo+", "qc"]) == 0
    report = json.loads((out / "report.json").read_text())
    pairs = report["tasks"]["toy-pointmaze"]["versus"]["ogpo+"]
    assert report["versus"] == ["ogpo+", "qc"] and set(pairs) == {"qc", "dsrl", "expo"}
    against_qc = report["tasks"]["toy-pointmaze"]["versus"]["qc"]  # each reference against every other label
    assert against_qc["ogpo+"]["final"]["difference"] == pytest.approx(-pairs["qc"]["final"]["difference"])
    assert against_qc["ogpo+"]["final_verdict"] == "does not hold"
    ours = np.array(curves["ogpo+"])
    area = lambda c: (c.sum(-1) - (c[..., 0] + c[..., -1]) / 2) / (c.shape[-1] - 1)  # noqa: E731  trapezoid, on the grid
    qc = pairs["qc"]
    assert qc["final"]["difference"] == pytest.approx(ours[:, -1].mean() - 0.5)
    assert qc["area"]["difference"] == pytest.approx(area(ours).mean() - area(np.array(curves["qc"])).mean())
    assert qc["final_verdict"] == qc["area_verdict"] == "holds" and qc["area_to"] == 8000
    assert pairs["dsrl"]["final_verdict"] == pairs["dsrl"]["area_verdict"] == "not shown"  # its seeds straddle ours
    expo = pairs["expo"]  # far below, but one seed has not run its budget: its area is taken to 4k, no verdict
    assert not expo["finished"] and expo["area_to"] == 4000
    assert expo["final"]["ci_low"] > 0
    assert expo["final_verdict"] == expo["area_verdict"] == "not shown"
    text = capsys.readouterr().out
    row = next(line for line in text.splitlines() if line.startswith("| qc | 3 vs 3 |"))
    assert f"{qc['final']['difference']:+.2f} [" in row and row.count("| holds |") == 2
    assert "| not shown (unfinished) |" in next(line for line in text.splitlines() if line.startswith("| expo | 3 vs 3 |"))


def test_versus_names_the_labels_when_its_label_is_not_among_them(tmp_path, capsys):
    write_run(tmp_path / "runs" / "qc", SEED_A, algo="qc")
    assert main(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "r"), "--versus", "qc", "ogpo"]) == 2
    assert "--versus 'ogpo': not a label of these runs; their labels: qc" in capsys.readouterr().err
