"""scripts/rl_benchmark.py end to end at a tiny budget: training, the per-episode evaluation,
the statistics page (formation_rl.report), --report-only, and shipped policies reproduced by
``python -m baselines.evaluate --policy models/<dir>``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from rl_helpers import MAX_STEPS, load_script  # noqa: E402

from baselines import evaluate as evaluate_cli  # noqa: E402
from formation_rl import report  # noqa: E402
from formation_rl.config import EVAL_SEED  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "rl_benchmark.py"
EPISODES = 3


def tiny_argv(tmp_path: Path, tasks, conditions, modes, *extra: str) -> list[str]:
    return [
        "--tasks",
        *tasks,
        "--conditions",
        *conditions,
        "--modes",
        *modes,
        "--seeds",
        "0",
        "--timesteps",
        "512",
        "--episodes",
        str(EPISODES),
        "--max-steps",
        str(MAX_STEPS),
        "--n-envs",
        "2",
        "--hp",
        "n_steps=64",
        "--hp",
        "batch_size=256",
        "--runs",
        str(tmp_path / "runs"),
        "--doc",
        str(tmp_path / "docs" / "rl_benchmark.md"),
        "--no-diagnostics",
        *extra,
    ]


def evaluate_exported(tmp_path: Path, model: Path, task: str, cond: str) -> list[float]:
    """The exported policy through the evaluation CLI: its per-episode costs."""
    out = tmp_path / "cli" / model.name
    argv = [
        "--policy",
        str(model),
        "--task",
        task,
        "--conditions",
        cond,
        "--episodes",
        str(EPISODES),
        "--seed",
        str(EVAL_SEED),
        "--max-steps",
        str(MAX_STEPS),
        "--no-progress",
        "--out",
        str(out),
    ]
    assert evaluate_cli.main(argv) == 0
    with (out / "episodes.csv").open() as fh:
        return [float(r["cost"]) for r in csv.DictReader(fh)]


def check_pipeline(tmp_path: Path, tasks, conditions, modes) -> None:
    bench = load_script("rl_benchmark")
    doc = tmp_path / "docs" / "rl_benchmark.md"
    models = tmp_path / "models"
    argv = tiny_argv(tmp_path, tasks, conditions, modes, "--export-models", str(models))
    results = bench.main(argv)
    text = doc.read_text()
    head = "\n".join(text.splitlines()[:5])  # the one command that regenerates the page
    assert f"    python scripts/rl_benchmark.py --tasks {' '.join(tasks)}" in head
    for section in report.SECTIONS:
        assert section in text, section
    assert "Δ cost vs baseline (IQM over seeds) [95% CI]" in text  # the goal table
    assert "IQM episode cost [95% CI]" in text and "agent-steps/s" in text
    assert "None: every run of the command finished." in text
    for task in tasks:
        for cond in conditions:
            assert set(results[f"{task}/{cond}"]) == {"baseline", *modes}
            assert (doc.parent / "figures" / f"rl_benchmark_{task}_{cond}.png").is_file()
            episodes = report.read_episodes(bench.episodes_csv(doc, task, cond))
            for mode in modes:
                exported = models / f"{task}-{cond}-{mode}-seed0"
                assert sorted(p.name for p in exported.iterdir()) == [
                    "model.pt",
                    "run.json",
                    "vecnormalize.json",
                ]
                # the shipped policy reproduces the benchmark's episodes exactly
                costs = evaluate_exported(tmp_path, exported, task, cond)
                assert costs == episodes[mode].cost[0].tolist()
                assert results[f"{task}/{cond}"][mode] == [pytest.approx(np.mean(costs))]
    # a hand-written analysis survives; finished runs of every mode are reused (--reuse
    # refuses to train); --report-only trains nothing and marks the missing runs
    doc.write_text(text.replace("_(no analysis written yet)_", "KEEP ME"))
    run_dirs = [tmp_path / "runs" / f"{tasks[0]}-{conditions[0]}-ppo-{m}-seed0" for m in modes]
    stamps = [(d / "model.pt").stat().st_mtime_ns for d in run_dirs]
    assert bench.main([*tiny_argv(tmp_path, tasks, conditions, modes), "--reuse"]) == results
    assert [(d / "model.pt").stat().st_mtime_ns for d in run_dirs] == stamps
    run0, stamp = run_dirs[0], stamps[0]
    bench.main(
        [
            *tiny_argv(tmp_path, tasks, conditions, modes),
            "--seeds",
            "0",
            "1",
            "--report-only",
            "--allow-missing",
        ]
    )
    after = doc.read_text()
    assert "KEEP ME" in after
    assert (run0 / "model.pt").stat().st_mtime_ns == stamp
    assert not (tmp_path / "runs" / f"{tasks[0]}-{conditions[0]}-ppo-{modes[0]}-seed1").exists()
    assert f"- {tasks[0]} / {conditions[0]}: " in after and f"{modes[0]} seed 1" in after


def test_benchmark_pipeline(tmp_path):
    """2 tasks × 2 conditions × 3 modes × 1 seed (the issue's smoke size, ~20 s): page,
    goals, intervals, export round trip, reuse, --report-only with missing runs."""
    check_pipeline(
        tmp_path, ["displacement", "distance"], ["nominal", "hard"], ["residual", "passive", "pure"]
    )


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--timesteps", "0"], "--timesteps must be a positive integer"),
        (["--tasks", "bogus"], "unknown task 'bogus'"),
        (["--seeds", "-1"], "--seed must be an integer in [0, 2**32)"),
        (["--episodes", "0"], "--episodes must be a positive integer"),
        (["--hp", "gamma=abc"], "gamma"),
    ],
)
def test_bad_arguments_are_cli_errors_before_any_work(tmp_path, capsys, extra, message):
    bench = load_script("rl_benchmark")
    runs, doc = tmp_path / "runs", tmp_path / "page.md"
    with pytest.raises(SystemExit) as exc:
        bench.main(["--runs", str(runs), "--doc", str(doc), "--report-only", *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and message in err and "Traceback" not in err
    assert not runs.exists() and not doc.exists()


def test_paths_that_are_files_are_refused(tmp_path, capsys):
    bench = load_script("rl_benchmark")
    afile = tmp_path / "afile"
    afile.write_text("x")
    for flag in ("--runs", "--export-models"):
        with pytest.raises(SystemExit):
            bench.main([flag, str(afile), "--doc", str(tmp_path / "p.md"), "--report-only"])
        assert f"{flag} {afile} is a file" in capsys.readouterr().err
    assert afile.read_text() == "x"


def test_the_benchmarks_runs_keep_their_configuration_under_the_new_train_defaults():
    """train.py's defaults moved (32 staggered copies, per-agent rewards); the sweep pins the
    configuration its 90 runs were trained with, so every shipped model is still the run the
    sweep would reuse, not one it would retrain."""
    import json

    from formation_rl.config import TrainConfig

    models = sorted((SCRIPT.parents[1] / "models").glob("*-seed*"))
    if not models:
        pytest.skip("no shipped models")
    bench = load_script("rl_benchmark")
    base = bench.train_args(bench.parse_args([]))
    for model in models:
        saved = TrainConfig.from_dict(json.loads((model / "run.json").read_text())["config"])
        assert (saved.local_reward, saved.stagger, saved.n_envs) == (0.0, False, 8), model.name
        assert bench.run_config(base, saved.task, saved.conditions, saved.mode, saved.seed) == saved
    assert TrainConfig().stagger and TrainConfig().local_reward > 0  # the defaults did move
