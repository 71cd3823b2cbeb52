"""The Section 5 reproduction command, in a reduced form (coarse dt, short horizon)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from baselines import reproduce
from baselines.analysis import angle_topology_candidates, rigidity_text
from baselines.paper import EXAMPLES, component_labels, run_example, signed_errors
from formation_envs.tasks import TASKS


def test_reduced_reproduction_writes_every_figure_table_and_the_docs_page(tmp_path, capsys):
    out, docs = tmp_path / "out", tmp_path / "docs"
    argv = [
        "--out",
        str(out),
        "--dt",
        "0.05",
        "--horizon-scale",
        "0.1",
        "--docs",
        "--docs-dir",
        str(docs),
        "--no-progress",
    ]
    assert reproduce.main(argv) == 0
    printed = capsys.readouterr().out
    assert "final max formation error" in printed

    figures = [
        *reproduce._EVOLUTION,
        "hamiltonian.png",
        "ode_error_vs_dt.png",
        *(f"trajectories_{e.key}.png" for e in EXAMPLES),
    ]
    for name in figures:
        assert (out / name).stat().st_size > 10_000, name
        assert (docs / reproduce.DOCS_FIGURES / name).is_file(), name
    for name in (
        "summary.md",
        "summary.csv",
        "dt_sweep.md",
        "dt_sweep.csv",
        "ode_agreement.md",
        "ode_agreement.csv",
    ):
        assert (out / name).is_file(), name

    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["key"] for r in rows] == [e.key for e in EXAMPLES]
    for r in rows:
        assert float(r["dt"]) == 0.05
        assert float(r["final_formation_error"]) >= 0
    # a tenth of the horizon: the distance example (2 s) cannot have settled yet
    assert next(r for r in rows if r["key"] == "distance")["settling_time"] == ""

    page = (docs / "paper_results.md").read_text()
    assert page.startswith("# Reproduction")
    assert "python -m baselines.reproduce --out" in page and "--docs" in page
    for name in figures:
        assert f"figures/paper/{name}" in page
    assert "rigid: rank 6 of required 6" in page

    ts = np.loadtxt(out / "timeseries_angle.csv", delimiter=",", skiprows=1)
    head = (out / "timeseries_angle.csv").read_text().splitlines()[0].split(",")
    assert head[:6] == ["t", "H_cl", r"\theta_1", r"\phi_1", r"\theta_2", r"\phi_2"]
    assert ts.shape[1] == len(head)


def test_rigidity_flag_prints_the_report(capsys):
    assert reproduce.main(["--rigidity"]) == 0
    text = capsys.readouterr().out
    assert text == rigidity_text()
    assert "printed five constraints: NOT rigid: rank 5 of required 6" in text
    assert "completed (chosen): rigid: rank 6 of required 6" in text
    assert "NOT full column rank" in text  # Assumption 1 cannot hold literally
    assert "cannot be realised" in text  # the printed distance targets
    assert "rank 1 of 432" in text  # the chosen angle topology is among the closest to q(0)


def test_chosen_angle_topology_ties_for_the_smallest_initial_error():
    spec = TASKS["angle"].presets["paper"]
    cands = angle_topology_candidates(spec.initial_positions)
    q0 = spec.initial_positions[None]
    chosen_err = float(np.max(np.abs(spec.formation.errors(q0)["angle"])))
    assert chosen_err == pytest.approx(cands[0][0], abs=1e-12)


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: e.key)
def test_error_components_and_labels_match_the_paper_names(example):
    labels = component_labels(example)
    f = example.formation
    errs = signed_errors(f, f.reference_positions[None])
    assert errs.shape == (1, len(labels))
    assert np.max(np.abs(errs)) < 1e-6  # zero at the reference shape
    first = {
        "displacement": "z_{1x}",
        "distance": "d_1",
        "bearing": "s_{1x}",
        "angle": r"\theta_1",
        "heterogeneous": r"\theta",
    }
    assert labels[0] == first[example.task]


def test_signed_errors_follow_constraint_order():
    ex = next(e for e in EXAMPLES if e.key == "heterogeneous")
    run = run_example(ex, 0.05, 0.02)
    q = np.asarray(run.trace.positions)
    cos = run.example.formation.groups["angle"].error(q)
    np.testing.assert_allclose(run.errors[:, 0], cos[:, 0])
    np.testing.assert_allclose(run.errors[:, 1], cos[:, 1])
    bear = run.example.formation.groups["bearing"].error(q)
    np.testing.assert_allclose(run.errors[:, 3:5], bear[:, 0])


@pytest.fixture
def no_work(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("examples ran before the bad argument was reported")

    monkeypatch.setattr(reproduce, "run_example", forbidden)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--dt", "-1"], "--dt must be a finite number > 0"),
        (["--dt", "0"], "--dt must be a finite number > 0"),
        (["--dt", "nan"], "--dt must be a finite number > 0"),
        (["--dt", "1e-9"], "control steps in one pass"),
        (["--horizon-scale", "0"], "--horizon-scale must be a finite number > 0"),
        (["--horizon-scale", "inf"], "--horizon-scale must be a finite number > 0"),
        (["--horizon-scale", "1e9"], "control steps in one pass"),
    ],
)
def test_bad_arguments_are_errors_with_status_2_before_any_work(
    tmp_path, capsys, no_work, argv, needle
):
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*argv, "--out", str(tmp_path / "out"), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err and needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag", ["--out", "--docs-dir"])
def test_output_folders_under_a_file_are_refused_before_any_work(tmp_path, capsys, no_work, flag):
    (tmp_path / "afile").write_text("x")
    paths = {"--out": tmp_path / "out", "--docs-dir": tmp_path / "docs"}
    paths[flag] = tmp_path / "afile" / "sub"
    argv = [a for k, v in paths.items() for a in (k, str(v))]
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*argv, "--docs", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"error: {flag}" in err and "is a file" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_read_only_out_is_refused_before_any_work(tmp_path, capsys, no_work, monkeypatch):
    import errno
    import tempfile

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)  # root ignores permission bits
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(tmp_path / "out"), "--no-progress"])
    assert exc.value.code == 2 and "error: --out" in capsys.readouterr().err


def test_a_failed_write_during_the_work_is_an_error(tmp_path, capsys, monkeypatch):
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "x.png"))

    monkeypatch.setattr(reproduce, "run_example", full)
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "error: " in err and "No space left" in err
