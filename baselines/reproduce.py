"""Reproduce the paper's Section 5: every example, its figures and a results table.

Usage::

    python -m baselines.reproduce --out results/paper            # runs, figures, tables
    python -m baselines.reproduce --out results/paper --docs     # + checks + docs page
    python -m baselines.reproduce --rigidity                     # rigidity evidence only
    python -m baselines.reproduce --out results/reduced --dt 0.05 --horizon-scale 0.1  # reduced

Writes into ``--out``: ``fig4_displacement.png``, ``fig6_distance.png``, ``fig8_bearing.png``,
``fig10_angle.png``, ``fig11_heterogeneous.png`` (formation and velocity-tracking errors, as the
paper's Figs. 4, 6, 8, 10, 11), ``trajectories_<example>.png``, ``hamiltonian.png`` (H^cl, log
scale), ``summary.md`` / ``summary.csv`` and ``timeseries_<example>.csv``. ``--checks`` adds the
H^cl-vs-control-period sweep and the env-vs-ODE agreement (``dt_sweep.*``, ``ode_agreement.*``,
``ode_error_vs_dt.png``); ``--docs`` implies ``--checks`` and also writes
``docs/paper_results.md`` with the figures copied to ``docs/figures/paper/``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from baselines.analysis import (
    OdePoint,
    SweepPoint,
    dt_sweep,
    folding_report,
    ode_agreement,
    rigidity_text,
)
from baselines.metrics import H_RTOL, SETTLING_THRESHOLD, fmt, markdown_table, write_csv
from baselines.paper import EXAMPLES, ExampleRun, component_labels, run_example
from baselines.passivity import Gains

#: Control periods of the H^cl sweep (the main run's dt is added).
SWEEP_DTS: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5)
#: Control periods of the env-vs-ODE comparison, and its time window (s).
ODE_DTS: tuple[float, ...] = (0.04, 0.02, 0.01, 0.005)
ODE_WINDOW = 5.0
#: At most this many control steps in one pass over the examples (``--dt``/``--horizon-scale``).
MAX_STEPS = 10_000_000
DOCS_FIGURES = Path("figures") / "paper"

_EVOLUTION = {  # figure file → (example keys, subtitles)
    "fig4_displacement.png": (
        ("displacement_line", "displacement_ring"),
        (" with acyclic graph", " with cyclic graph"),
    ),
    "fig6_distance.png": (("distance",), ("",)),
    "fig8_bearing.png": (("bearing",), ("",)),
    "fig10_angle.png": (("angle",), ("",)),
    "fig11_heterogeneous.png": (("heterogeneous",), ("",)),
}


def _settling(t: float | None) -> str:
    return "not settled" if t is None else f"{t:.2f}"


def summary_rows(runs: dict[str, ExampleRun]) -> tuple[list[dict], list[dict]]:
    """(Markdown rows, CSV rows) of the per-example table."""
    md, csv = [], []
    for key, run in runs.items():
        m, ex = run.metrics, run.example
        base = {"example": ex.title, "paper figure": f"Fig. {ex.figure}"}
        md.append(
            {
                **base,
                "dt [s]": f"{run.trace.dt:g}",
                "horizon [s]": f"{run.times[-1]:g}",
                "final max formation error": fmt(m.final_formation_error),
                "final max velocity error": fmt(m.final_velocity_error),
                "settling time to 1e-2 [s]": _settling(m.settling_time),
                "H^cl monotone": "yes" if m.hcl_monotone else "no",
                "largest H^cl increase": fmt(m.hcl_max_increase),
                "min inter-agent distance": fmt(m.min_distance),
            }
        )
        csv.append(
            {
                "key": key,
                "task": ex.task,
                "preset": ex.preset,
                "figure": ex.figure,
                "dt": run.trace.dt,
                "horizon": float(run.times[-1]),
                "final_formation_error": m.final_formation_error,
                "final_velocity_error": m.final_velocity_error,
                "settling_time": "" if m.settling_time is None else m.settling_time,
                "hcl_monotone": m.hcl_monotone,
                "hcl_max_increase": m.hcl_max_increase,
                "min_distance": m.min_distance,
                "terminated": m.terminated,
            }
        )
    return md, csv


def write_timeseries(run: ExampleRun, path: Path) -> None:
    """t, H^cl, every signed formation-error component and every velocity error, as CSV."""
    n, d = run.velocity_errors.shape[1:]
    head = ["t", "H_cl", *component_labels(run.example)]
    head += [f"v_{i + 1}{'xyz'[a]}" for i in range(n) for a in range(d)]
    data = np.column_stack(
        [
            run.times,
            run.trace.series("hamiltonian"),
            run.errors,
            run.velocity_errors.reshape(len(run.times), -1),
        ]
    )
    np.savetxt(path, data, delimiter=",", header=",".join(head), comments="", fmt="%.10g")


def sweep_table(points: Sequence[SweepPoint]) -> str:
    """Markdown: one row per example, one column per dt: monotone? / largest rise / settling."""
    dts = sorted({p.dt for p in points})
    rows = []
    for key in dict.fromkeys(p.key for p in points):
        row = {"example": key.replace("_", " ")}
        for dt in dts:
            p = next(q for q in points if q.key == key and q.dt == dt)
            mono = "monotone" if p.hcl_monotone else f"rises {fmt(p.hcl_max_increase_rel)}·H(0)"
            end = (
                "terminated"
                if p.terminated
                else f"settles {p.settling_time:.1f} s"
                if p.settling_time is not None
                else f"not settled (final error {fmt(p.final_formation_error)})"
            )
            row[f"dt = {dt:g} s"] = f"{mono}; {end}"
        rows.append(row)
    return markdown_table(rows)


def ode_table(points: Sequence[OdePoint]) -> str:
    """Markdown: max position deviation per example and dt, and the observed order."""
    dts = sorted({p.dt for p in points}, reverse=True)
    rows = []
    for key in dict.fromkeys(p.key for p in points):
        pts = {p.dt: p for p in points if p.key == key}
        row = {"example": key.replace("_", " ")}
        for dt in dts:
            row[f"dt = {dt:g} s"] = fmt(pts[dt].position_error)
        order = np.log(pts[dts[-2]].position_error / pts[dts[-1]].position_error) / np.log(
            dts[-2] / dts[-1]
        )
        row["observed order"] = f"{order:.2f}"
        rows.append(row)
    return markdown_table(rows)


def _bar(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, disable=disable)


def _steps(dt: float, scale: float) -> int:
    return sum(max(1, int(round(e.spec.horizon * scale / dt))) for e in EXAMPLES)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m baselines.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("results/paper"), help="output directory")
    p.add_argument("--dt", type=float, default=0.01, help="control period [s] (default 0.01)")
    p.add_argument(
        "--horizon-scale",
        type=float,
        default=1.0,
        help="fraction of each example's horizon to simulate (reduced runs)",
    )
    p.add_argument(
        "--checks",
        action="store_true",
        help="also run the H^cl-vs-dt sweep and the env-vs-ODE comparison",
    )
    p.add_argument(
        "--docs",
        action="store_true",
        help="write docs/paper_results.md and docs/figures/paper/ (implies --checks)",
    )
    p.add_argument("--docs-dir", type=Path, default=Path("docs"), help="docs directory")
    p.add_argument("--rigidity", action="store_true", help="print the rigidity report and exit")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return p


def check_args(args: argparse.Namespace) -> None:
    """ValueError naming the argument: ``--dt`` and ``--horizon-scale`` finite and positive and
    together at most :data:`MAX_STEPS` control steps per pass, ``--out`` (and with ``--docs``
    ``--docs-dir``) writable directories."""
    from formation_rl.runs import check_writable

    if not (np.isfinite(args.dt) and args.dt > 0):
        raise ValueError(f"--dt must be a finite number > 0, got {args.dt}")
    if not (np.isfinite(args.horizon_scale) and args.horizon_scale > 0):
        raise ValueError(f"--horizon-scale must be a finite number > 0, got {args.horizon_scale}")
    dts = [args.dt, *((*SWEEP_DTS, *ODE_DTS) if args.checks or args.docs else ())]
    need = max(_steps(dt, args.horizon_scale) for dt in dts)
    if need > MAX_STEPS:
        raise ValueError(
            f"--dt {args.dt:g} with --horizon-scale {args.horizon_scale:g} asks for {need:,} "
            f"control steps in one pass; at most {MAX_STEPS:,}"
        )
    check_writable(args.out, "--out")
    if args.docs:
        check_writable(args.docs_dir, "--docs-dir")


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``error: …``, exit status 2, for a bad argument or a failed write)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.rigidity:
        print(rigidity_text(), end="")
        return 0
    try:
        check_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        return _run(args, argv)
    except OSError as exc:  # e.g. a full disk
        where = f"{exc.filename}: " if exc.filename else ""
        parser.exit(2, f"error: {where}{exc.strerror or exc}\n")


def _run(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    """The checked run of :func:`main`."""
    checks = args.checks or args.docs
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    quiet = args.no_progress
    shown = [a for a in (sys.argv[1:] if argv is None else list(argv)) if a != "--no-progress"]
    command = "python -m baselines.reproduce " + " ".join(shown)

    with _bar(_steps(args.dt, args.horizon_scale), "paper examples", quiet) as bar:
        runs = {e.key: run_example(e, args.dt, args.horizon_scale, progress=bar) for e in EXAMPLES}

    figures = []
    for name, (keys, subtitles) in _EVOLUTION.items():
        from baselines.figures import evolution_figure

        evolution_figure([runs[k] for k in keys], out / name, subtitles)
        figures.append(name)
    from baselines.figures import hamiltonian_figure, ode_figure, trajectory_figure

    for key, run in runs.items():
        trajectory_figure(run, out / f"trajectories_{key}.png")
        figures.append(f"trajectories_{key}.png")
        write_timeseries(run, out / f"timeseries_{key}.csv")
    hamiltonian_figure(list(runs.values()), out / "hamiltonian.png")
    figures.append("hamiltonian.png")

    md_rows, csv_rows = summary_rows(runs)
    summary = markdown_table(md_rows)
    (out / "summary.md").write_text(f"Generated by `{command}`\n\n{summary}")
    write_csv(out / "summary.csv", csv_rows)
    print(summary, end="")

    sections = {}
    if checks:
        sweep_dts = tuple(sorted({args.dt, *SWEEP_DTS}))
        total = sum(_steps(dt, args.horizon_scale) for dt in sweep_dts)
        with _bar(total, "H^cl vs dt", quiet) as bar:
            sweep = dt_sweep(sweep_dts, args.horizon_scale, progress=bar)
        window = ODE_WINDOW * min(args.horizon_scale, 1.0)
        total = len(EXAMPLES) * sum(int(round(window / dt)) for dt in ODE_DTS)
        with _bar(total, "env vs ODE", quiet) as bar:
            ode = ode_agreement(ODE_DTS, window, progress=bar)
        with _bar(2 * int(round(20 * args.horizon_scale / args.dt)), "folding", quiet) as bar:
            fold = folding_report(args.dt, args.horizon_scale, progress=bar)
        sections = {
            "sweep": sweep_table(sweep),
            "ode": ode_table(ode),
            "fold": fold,
            "window": window,
        }
        (out / "dt_sweep.md").write_text(f"Generated by `{command}`\n\n{sections['sweep']}")
        write_csv(out / "dt_sweep.csv", [vars(p) for p in sweep])
        (out / "ode_agreement.md").write_text(f"Generated by `{command}`\n\n{sections['ode']}")
        write_csv(out / "ode_agreement.csv", [vars(p) for p in ode])
        ode_figure(ode, out / "ode_error_vs_dt.png")
        figures.append("ode_error_vs_dt.png")

    if args.docs:
        fig_dir = args.docs_dir / DOCS_FIGURES
        fig_dir.mkdir(parents=True, exist_ok=True)
        for name in figures:
            shutil.copyfile(out / name, fig_dir / name)
        page = docs_page(command, args, runs, summary, sections)
        (args.docs_dir / "paper_results.md").write_text(page)
        print(f"wrote {args.docs_dir / 'paper_results.md'}", file=sys.stderr)
    return 0


def _img(name: str, alt: str) -> str:
    return f"![{alt}]({(DOCS_FIGURES / name).as_posix()})\n"


def docs_page(command: str, args, runs: dict[str, ExampleRun], summary: str, sections: dict) -> str:
    """docs/paper_results.md: every number and figure comes from this run."""
    g = Gains()
    fold = sections["fold"]
    lines = [
        "# Reproduction of the paper's Section 5\n",
        f"Generated by `{command}`; do not edit by hand (re-run the command). Control period "
        f"dt = {args.dt:g} s, horizon scale {args.horizon_scale:g}. Errata and choices: "
        "[paper_choices.md](paper_choices.md).\n",
        "Every example runs the PettingZoo environment from the paper's q(0) with "
        "`baselines.PassivityController` (paper gains: "
        f"D^t = {g.D_t:g}, D^f = {g.D_f:g}, D^d = {g.D_d:g}, D^b = {g.D_b:g}, d^a = {g.d_a:g}), "
        "which computes each agent's force from that agent's local observation only; the "
        "plant is integrated exactly under a zero-order hold.\n",
        "## Summary\n",
        f"Settling time: the first time after which the max formation error and the max "
        f"velocity error both stay below {SETTLING_THRESHOLD:g}. H^cl monotone: no control step "
        f"raises H^cl by more than {H_RTOL:g}·H^cl(0) (largest increase: the largest one-step "
        "rise, 0 if none). Min inter-agent distance: over all pairs and the whole run.\n",
        summary,
        "## Figures\n",
        "Formation errors use the docs/theory.md §2 errors (displacement z_j − z_j*, distance "
        "|z_j|² − d_j*², bearing s_j − s_j*, angle cos θ − cos θ*); velocity-tracking errors "
        "are q̇_i − v*. In the trajectory plots, panel (b) subtracts v* t so the shape is "
        "visible; edge constraints are arrows tail → head, angles are arcs at their vertex.\n",
    ]
    for name, (keys, _) in _EVOLUTION.items():
        ex = runs[keys[0]].example
        lines.append(f"### Fig. {ex.figure}: {', '.join(runs[k].example.title for k in keys)}\n")
        lines.append(_img(name, f"Fig. {ex.figure} reproduced"))
        lines += [_img(f"trajectories_{k}.png", f"trajectories {k}") for k in keys]
    lines += ["### Closed-loop Hamiltonian\n", _img("hamiltonian.png", "H^cl of every example")]
    s1, s3 = fold.side_start
    r1, r3 = fold.side_target
    lines += [
        "## Distance example: the folded realisation\n",
        "Agents 1 and 3 share no constraint of graph B3, so the diamond has a *folded* "
        "realisation in which they coincide and every distance error is still zero. Signed "
        "side of diagonal 2 → 4 (cross product; equal signs = same side): paper q(0): agent 1 "
        f"{s1:+.3g}, agent 3 {s3:+.3g}; target diamond: agent 1 {r1:+.3g}, agent 3 {r3:+.3g}.\n",
        f"* From the paper's q(0): final max formation error {fmt(fold.final_error)}, final "
        f"|q1 − q3| = {fmt(fold.final_gap_13)} m, min inter-agent distance over the run "
        f"{fmt(fold.min_distance)} m (folded).",
        f"* From q(0) with agent 3 mirrored across 2–4, to ({fold.mirrored_start[0]:.3g}, "
        f"{fold.mirrored_start[1]:.3g}): final max formation error "
        f"{fmt(fold.mirrored_final_error)}, final |q1 − q3| = "
        f"{fmt(fold.mirrored_final_gap_13)} m, settling time "
        f"{_settling(fold.mirrored_settling_time)} s (the intended diamond).\n",
        "## H^cl and the control period\n",
        "Each example over its full horizon at several control periods (the law is clipped to "
        '±1e12 N only so that diverging runs stay finite). "rises x·H(0)": the largest '
        "one-step increase of H^cl relative to H^cl(0).\n",
        sections["sweep"],
        "## Agreement with the continuous closed loop\n",
        f"Max over t ∈ [0, {sections['window']:g} s] and agents of |q_i^env − q_i^ODE| [m], where "
        "the reference is scipy `solve_ivp` (DOP853, rtol = atol = 1e-10) of the continuous "
        "closed loop u = u^v + u^f assembled from the *global* state with the `Formation` "
        "kernels (`baselines/reference.py`), independent of the observation path. A "
        "zero-order-hold controller is first-order accurate: the error halves with dt "
        "(observed order from the two smallest dt). The deviation is dominated by the common "
        "velocity-tracking transient, so it scales with |v*| (examples 4 and 5 track a faster "
        "v*). The test suite checks the same with a 2 s window "
        "(`tests/test_passivity.py::test_env_closed_loop_matches_ode_to_first_order_in_dt`: "
        "error ≤ 3·dt m and a ratio of 1.8–2.2 when dt halves).\n",
        sections["ode"],
        _img("ode_error_vs_dt.png", "env vs ODE error against dt"),
        "## Rigidity\n",
        "Output of `python -m baselines.reproduce --rigidity` (agents numbered 1–4 as in the "
        "paper in the candidate lists; 0-based in `Formation` reprs and its error messages):\n",
        "```text\n" + rigidity_text() + "```\n",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
