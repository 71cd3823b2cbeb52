"""train.py's --reward (docs/theory.md §12): 'log' by default for pure RL, the honest 'cost'
for residual and passive runs and for runs saved before the option; evaluations stay honest."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
from rl_helpers import load_script

from formation_rl import cli
from formation_rl.baseline import baseline_controller
from formation_rl.config import MODE_REWARDS, TrainConfig
from formation_rl.evaluation import episode_costs


@pytest.mark.parametrize("mode", sorted(MODE_REWARDS))
def test_each_mode_has_its_default_reward(mode):
    cfg = TrainConfig(mode=mode, task="bearing")
    assert cfg.reward == MODE_REWARDS[mode] == ("log" if mode == "pure" else "cost")
    assert cfg.env_config().reward == cfg.reward
    # the honest reward adds nothing to the env arguments: old runs keep the same ones
    assert ("reward" in cfg.env_args) == (cfg.reward != "cost")


def test_the_flag_overrides_the_default_and_is_recorded():
    args = cli.parse_args(["--mode", "pure", "--reward", "cost", "--task", "distance"])
    cfg = cli.config_from_args(args)
    assert cfg.reward == "cost" and "reward" not in cfg.env_args
    assert asdict(cfg)["reward"] == "cost"  # run.json["config"]
    res = cli.config_from_args(cli.parse_args(["--mode", "residual", "--reward", "log"]))
    assert res.env_args["reward"] == "log"


def test_a_run_saved_before_the_option_trained_on_the_honest_cost():
    saved = {k: v for k, v in asdict(TrainConfig(mode="pure")).items() if k != "reward"}
    assert TrainConfig.from_dict(saved).reward == "cost"
    assert TrainConfig.from_dict(asdict(TrainConfig(mode="pure"))).reward == "log"


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"reward": "lgo"}, "--reward: unknown reward 'lgo' .*did you mean 'log'"),
        ({"reward": 3}, "--reward: reward must be one of"),
        ({"env_kwargs": {"reward": "log"}}, "--reward, not in env_kwargs"),
    ],
)
def test_bad_rewards_name_the_flag(kwargs, named):
    with pytest.raises(ValueError, match=named):
        TrainConfig(mode="pure", **kwargs)


def test_the_cli_reports_a_bad_reward(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--reward", "quadratic", "--no-progress"])
    assert exc.value.code == 2
    assert "error: --reward: unknown reward 'quadratic'" in capsys.readouterr().err


def test_evaluation_measures_the_honest_cost_of_a_log_run():
    pure, honest = TrainConfig(mode="pure", task="bearing"), TrainConfig(task="bearing")
    policy = baseline_controller(honest.env_config())
    np.testing.assert_array_equal(episode_costs(policy, pure, 3), episode_costs(policy, honest, 3))


# ------------------------------------------------------------------ scripts/learnability.py
def _rows(learn, learner, seed, costs, base=None):
    rows = learn.metric_rows(learn.BASELINE, "", "", base) if base else []
    return rows + learn.metric_rows(learner, seed, 100, costs)


class _M:
    def __init__(self, cost, terminated=False, success=True):
        self.cost, self.terminated, self.success = cost, terminated, success


def test_learnability_ratio_is_pooled_over_the_seeds_episodes():
    learn = load_script("learnability")
    base = [_M(1.0), _M(3.0)]
    rows = _rows(learn, "sb3-ppo", 0, [_M(2.0), _M(2.0)], base)
    rows += _rows(learn, "sb3-ppo", 1, [_M(1.0, True, False), _M(7.0)])
    rows = [{k: str(v) for k, v in r.items()} for r in rows]
    s = learn.summary(rows, "sb3-ppo", 100)
    assert s["ratio"] == pytest.approx(12.0 / 8.0)
    assert s["per_seed"] == pytest.approx([1.0, 2.0])
    assert s["terminated"] == pytest.approx(0.25) and s["success"] == pytest.approx(0.75)
    assert learn.summary(rows, "sb3-ppo", 200) is None  # another budget is another run


def test_learnability_report_only_marks_a_pilot_and_missing_runs(tmp_path):
    learn = load_script("learnability")
    doc = tmp_path / "learnability.md"
    data = learn.data_file(doc, "bearing", "nominal")
    learn.write_rows(data, _rows(learn, "sb3-ppo", 0, [_M(0.5)] * 3, [_M(1.0)] * 3))
    argv = ["--learners", "sb3-ppo", "mappo", "--tasks", "bearing", "--conditions", "nominal"]
    argv += ["--seeds", "0", "1", "--timesteps", "100", "--episodes", "3", "--report-only"]
    argv += ["--doc", str(doc), "--runs", str(tmp_path / "runs")]
    assert learn.main(argv) == 0
    text = doc.read_text()
    assert "**Pilot, not the learnability table**" in text
    assert "| bearing | nominal | sb3-ppo | 0 | 0.5 | 0.5× (0.50) | 0% | 100% |" in text
    assert "| bearing | nominal | mappo | missing |" in text
    assert "no verdict" in text


def test_learnability_rejects_bad_arguments(tmp_path, capsys):
    learn = load_script("learnability")
    assert learn.main(["--conditions", "nonsense", "--doc", str(tmp_path / "x.md")]) == 2
    assert "error: --conditions: unknown conditions 'nonsense'" in capsys.readouterr().err
    argv = ["--learners", "mappo", "--benchmarl-python", str(tmp_path / "nothing")]
    assert learn.main([*argv, "--doc", str(tmp_path / "x.md")]) == 2
    assert "cannot import benchmarl" in capsys.readouterr().err


def test_learnability_gives_each_complete_learner_its_verdict(tmp_path):
    """A learner whose whole sweep is there is judged although another learner's is missing."""
    learn = load_script("learnability")
    doc = tmp_path / "learnability.md"
    budget = learn.DEFAULT_TIMESTEPS
    for task in learn.TASKS:
        for cond in learn.DEFAULT_CONDITIONS:
            rows = learn.metric_rows(learn.BASELINE, "", "", [_M(1.0)] * 2)
            for seed in learn.DEFAULT_SEEDS:
                rows += learn.metric_rows("sb3-ppo", seed, budget, [_M(0.9)] * 2)
            learn.write_rows(learn.data_file(doc, task, cond), rows)
    assert learn.main(["--report-only", "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert "Pilot" not in text
    assert "- **sb3-ppo**: goal met." in text
    assert "- **mappo**: no verdict (its runs are missing)." in text


def test_learnability_goes_on_past_a_failed_run(tmp_path, capsys):
    """A MAPPO run that dies (e.g. NaN actions) is reported, left out of the page and tried
    again next time; the sweep's exit status says so."""
    learn = load_script("learnability")
    fake = tmp_path / "python"  # imports benchmarl (the probe), fails every training run
    fake.write_text('#!/bin/sh\n[ "$1" = -c ] && exit 0\nexit 3\n')
    fake.chmod(0o755)
    doc = tmp_path / "learnability.md"
    data = learn.data_file(doc, "bearing", "nominal")
    learn.write_rows(data, learn.metric_rows(learn.BASELINE, "", "", [_M(1.0)]))
    argv = ["--learners", "mappo", "--tasks", "bearing", "--conditions", "nominal", "--seeds",
            "0", "1", "--benchmarl-python", str(fake), "--runs", str(tmp_path / "runs"),
            "--doc", str(doc)]  # fmt: skip
    assert learn.main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("error: MAPPO run") == 2 and "2 run(s) failed" in err
    assert "| bearing | nominal | mappo | missing |" in doc.read_text()
