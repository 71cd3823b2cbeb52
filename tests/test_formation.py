"""Formation specs (theory §5): realisation, rigidity, ``from_shape`` and validation errors."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from scipy.spatial import Delaunay

from formation_envs import TASKS, Angle, Bearing, Displacement, Distance, Formation
from formation_envs.constraints import REGISTRY
from formation_envs.formation import RANK_RTOL, SPARSE_RIGIDITY_DOF, closest_pair
from formation_envs.shapes import lattice_positions, ring, triangulated

R2 = float(np.sqrt(2.0))
B3 = ((0, 1), (1, 2), (2, 3), (3, 0), (3, 1))  # graph B3 of the paper (0-based)
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def spread_points(rng: np.random.Generator, n: int, dim: int, min_gap: float = 0.3) -> np.ndarray:
    while True:
        pos = rng.uniform(-2.0, 2.0, size=(n, dim))
        gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        if gaps.min() > min_gap:
            return pos


def triangulation(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random points in the plane and their Delaunay triangles (no sliver triangles)."""
    while True:
        pos = spread_points(rng, n, 2)
        tri = Delaunay(pos).simplices
        sides = np.linalg.norm(pos[tri] - pos[np.roll(tri, 1, axis=1)], axis=-1)
        u, v = pos[tri[:, 1]] - pos[tri[:, 0]], pos[tri[:, 2]] - pos[tri[:, 0]]
        area = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        if np.min(area / sides.max(axis=1) ** 2) > 0.02:
            return pos, tri


def delaunay_edges(tri: np.ndarray) -> list[tuple[int, int]]:
    edges = {tuple(sorted((int(a), int(b)))) for t in tri for a, b in itertools.combinations(t, 2)}
    return sorted(edges)


def delaunay_angles(tri: np.ndarray) -> list[Angle]:
    """Two angles of every triangle (each triangle's shape is then fixed up to similarity)."""
    out = []
    for a, b, c in tri:
        out += [Angle(int(a), int(b), int(c)), Angle(int(b), int(a), int(c))]
    return out


# ---------------------------------------------------------------------------- realisation
def test_paper_printed_distance_targets_cannot_be_realised():
    """theory §4 erratum: sides √2/2 with diagonal 2 on B3 is not a configuration of 4 points."""
    targets = (R2 / 2, R2 / 2, R2 / 2, R2 / 2, 2.0)
    with pytest.raises(ValueError, match="cannot be realised") as info:
        Formation(4, 2, [Distance(t, h, d) for (t, h), d in zip(B3, targets, strict=True)])
    assert "Distance(" in str(info.value), "the message must name the unmet constraints"


def test_realisation_meets_targets_without_reference(rng):
    pos = spread_points(rng, 5, 2)
    cons = [Distance(i, j) for i, j in itertools.combinations(range(5), 2)]
    given = Formation.from_shape(pos, cons)
    found = Formation(5, 2, given.constraints)  # no reference: least squares must find one
    assert found.max_error(found.reference_positions)[0] < 1e-6
    gaps = np.linalg.norm(
        found.reference_positions[:, None] - found.reference_positions[None], axis=-1
    )
    np.testing.assert_allclose(gaps, np.linalg.norm(pos[:, None] - pos[None], axis=-1), atol=1e-6)


def test_from_shape_fills_spec_targets():
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 0.0]])
    f = Formation.from_shape(
        pos, [Displacement(0, 1), Distance(0, 1), Bearing(0, 1), Angle(2, 0, 1), Distance(1, 2)]
    )
    disp, dist, bear, ang, _ = f.constraints
    assert disp.target == pytest.approx((3.0, 4.0))  # z* = q_head − q_tail
    assert dist.target == pytest.approx(5.0)  # the distance, not its square
    assert bear.target == pytest.approx((0.6, 0.8))
    assert ang.target == pytest.approx(np.pi / 2)  # radians
    np.testing.assert_allclose(f.reference_positions, pos)
    assert f.max_error(pos)[0] < 1e-12


# ---------------------------------------------------------------------------- rigidity
@pytest.mark.parametrize(
    ("task", "preset"), [(t, p) for t in TASKS for p in TASKS[t].presets], ids=lambda x: str(x)
)
def test_paper_frameworks_are_rigid(task, preset):
    f = TASKS[task].presets[preset].formation
    report = f.rigidity()
    assert report.is_rigid, f"{task}/{preset}: {report}"
    assert report.rank == report.required_rank
    assert f.max_error(f.reference_positions)[0] < 1e-6


def test_required_ranks_follow_the_invariances():
    """dN minus the trivial motions (docs/theory.md §5) for each type and for mixes."""
    expected = {"displacement": 8 - 2, "distance": 8 - 3, "bearing": 8 - 3, "angle": 8 - 4}
    for task, want in expected.items():
        assert TASKS[task].presets["paper"].formation.rigidity().required_rank == want, task
    # heterogeneous = distance + bearing + angle: only translations preserve all of them
    assert TASKS["heterogeneous"].presets["paper"].formation.rigidity().required_rank == 8 - 2
    pos3 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    edges = list(itertools.combinations(range(4), 2))
    assert Formation.from_shape(pos3, [Distance(*e) for e in edges]).rigidity().required_rank == 6
    assert Formation.from_shape(pos3, [Bearing(*e) for e in edges]).rigidity().required_rank == 8


def test_four_cycle_of_distances_is_not_rigid():
    f = Formation.from_shape(
        SQUARE, [Distance(0, 1), Distance(1, 2), Distance(2, 3), Distance(3, 0)]
    )
    report = f.rigidity()
    assert not report.is_rigid
    assert report.rank == 4 and report.required_rank == 5
    with pytest.raises(ValueError, match="unique shape"):
        f.require_rigid()
    # the brace (a diagonal) makes it rigid: the check distinguishes the two
    braced = Formation.from_shape(SQUARE, [*f.constraints, Distance(0, 2)])
    assert braced.rigidity().is_rigid


@pytest.mark.parametrize("kind", ["distance", "bearing", "angle"])
def test_from_shape_of_random_triangulation_is_rigid(kind, rng):
    for n in (5, 8, 12):
        pos, tri = triangulation(rng, n)
        if kind == "angle":
            cons = delaunay_angles(tri)
        else:
            cls = Distance if kind == "distance" else Bearing
            cons = [cls(i, j) for i, j in delaunay_edges(tri)]
        f = Formation.from_shape(pos, cons)
        report = f.rigidity()
        assert report.is_rigid, f"{kind}, n={n}: {report}"


@pytest.mark.parametrize("kind", ["distance", "bearing"])
def test_triangle_strip_minus_one_edge_is_not_rigid(kind, rng):
    """A triangle strip has exactly 2N − 3 edges: removing any one makes it flexible."""
    n = 7
    pos = np.column_stack([np.arange(n) * 0.8, np.where(np.arange(n) % 2, 0.7, 0.0)])
    pos += rng.normal(scale=0.05, size=pos.shape)
    edges = [(i, i + 1) for i in range(n - 1)] + [(i, i + 2) for i in range(n - 2)]
    cls = Distance if kind == "distance" else Bearing
    assert Formation.from_shape(pos, [cls(*e) for e in edges]).rigidity().is_rigid
    drop = int(rng.integers(len(edges)))
    flexible = Formation.from_shape(pos, [cls(*e) for k, e in enumerate(edges) if k != drop])
    assert not flexible.rigidity().is_rigid


@pytest.mark.parametrize("kind", ["distance", "bearing"])
def test_henneberg_framework_in_3d_is_rigid(kind, rng):
    """3-D: a tetrahedron, then every new agent linked to three earlier ones."""
    n = 7
    pos = spread_points(rng, n, 3)
    edges = list(itertools.combinations(range(4), 2))
    for k in range(4, n):
        edges += [(int(j), k) for j in rng.choice(k, size=3, replace=False)]
    cls = Distance if kind == "distance" else Bearing
    report = Formation.from_shape(pos, [cls(*e) for e in edges]).rigidity()
    assert report.is_rigid, report
    # the last agent flexes when under-linked: a distance needs 3 links in 3-D (each fixes one
    # coordinate), a bearing 2 (each fixes two); with one link fewer than that it is free
    keep = 2 if kind == "distance" else 1
    report = Formation.from_shape(pos, [cls(*e) for e in edges[: len(edges) - 3 + keep]]).rigidity()
    assert not report.is_rigid, report


# ---------------------------------------------------------------------------- validation
BAD_SPECS = {
    "index out of range": (4, 2, [Distance(0, 4, 1.0)], "out of range"),
    "negative index": (4, 2, [Distance(-1, 2, 1.0)], "out of range"),
    "self edge": (4, 2, [Distance(1, 1, 1.0)], "distinct agents"),
    "angle self member": (4, 2, [Angle(0, 0, 1, 1.0)], "distinct agents"),
    "duplicate edge": (4, 2, [Distance(0, 1, 1.0), Distance(0, 1, 1.0)], "duplicate"),
    "duplicate reversed edge": (
        4,
        2,
        [Bearing(0, 1, (1.0, 0.0)), Bearing(1, 0, (-1.0, 0.0))],
        "duplicate",
    ),
    "duplicate angle": (4, 2, [Angle(0, 1, 2, 1.0), Angle(0, 2, 1, 1.0)], "duplicate"),
    "non-unit bearing": (4, 2, [Bearing(0, 1, (1.0, 1.0))], "unit vector"),
    "angle zero": (4, 2, [Angle(0, 1, 2, 0.0)], r"\(0, π\)"),
    "angle pi": (4, 2, [Angle(0, 1, 2, np.pi)], r"\(0, π\)"),
    "angle degrees": (4, 2, [Angle(0, 1, 2, 90.0)], r"\(0, π\)"),
    "angle in 3-D": (4, 3, [Angle(0, 1, 2, 1.0)], "dim=2"),
    "nan distance": (4, 2, [Distance(0, 1, float("nan"))], "finite"),
    "inf distance": (4, 2, [Distance(0, 1, float("inf"))], "finite"),
    "zero distance": (4, 2, [Distance(0, 1, 0.0)], "> 0"),
    "nan displacement": (4, 2, [Displacement(0, 1, (1.0, float("nan")))], "finite"),
    "wrong-size displacement": (4, 2, [Displacement(0, 1, (1.0, 0.0, 0.0))], "2 finite numbers"),
    "nan bearing": (4, 2, [Bearing(0, 1, (float("nan"), 0.0))], "finite"),
    "nan angle": (4, 2, [Angle(0, 1, 2, float("nan"))], r"\(0, π\)"),
    "missing target": (4, 2, [Distance(0, 1)], "from_shape"),
    "no constraints": (4, 2, [], "at least one constraint"),
    "one agent": (1, 2, [Distance(0, 0, 1.0)], "at least 2 agents"),
    "dim 1": (4, 1, [Distance(0, 1, 1.0)], "dim must be 2 or 3"),
}


@pytest.mark.parametrize("case", list(BAD_SPECS), ids=list(BAD_SPECS))
def test_bad_spec_gets_clear_error(case):
    n, d, cons, pattern = BAD_SPECS[case]
    with pytest.raises(ValueError, match=pattern):
        Formation(n, d, cons)


def test_error_message_names_the_offending_constraint():
    with pytest.raises(ValueError, match=r"Bearing\(2→3"):
        Formation(4, 2, [Distance(0, 1, 1.0), Bearing(2, 3, (0.5, 0.5))])


def test_not_a_constraint_is_a_type_error():
    with pytest.raises(TypeError, match="constraints must be") as info:
        Formation(4, 2, [(0, 1, 1.0)])
    assert all(t.__name__ in str(info.value) for t in REGISTRY.values())


@pytest.mark.parametrize(
    ("positions", "pattern"),
    [
        (np.zeros(4), "positions must be"),
        (np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]]), "finite"),
        (np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]]), "coincide"),
    ],
    ids=["1-d", "nan", "coincident"],
)
def test_from_shape_bad_positions(positions, pattern):
    with pytest.raises(ValueError, match=pattern):
        Formation.from_shape(positions, [Bearing(0, 1), Distance(1, 2)])


def test_reference_positions_shape_checked():
    with pytest.raises(ValueError, match="reference_positions must have shape"):
        Formation(3, 2, [Distance(0, 1, 1.0)], reference_positions=np.zeros((3, 3)))


# ------------------------------------------------------------- list and ndarray targets
#: Per registered type: agents and an invalid target, given as a list (also tried as an ndarray).
BAD_SEQUENCE_TARGETS = {
    "displacement": ((0, 1), [1.0, 0.0, 0.0], "2 finite numbers"),
    "distance": ((0, 1), [1.0, 2.0], "finite and > 0"),
    "bearing": ((0, 1), [2.0, 0.0], "unit vector"),
    "angle": ((0, 1, 2), [1.0, 2.0], r"\(0, π\)"),
    "signed_area": ((0, 1, 2), [1.0, 2.0], "finite number"),
}


def test_every_registered_type_has_a_bad_sequence_case():
    assert set(BAD_SEQUENCE_TARGETS) == set(REGISTRY)


@pytest.mark.parametrize("as_array", [False, True], ids=["list", "ndarray"])
@pytest.mark.parametrize("kind", list(REGISTRY))
def test_sequence_targets_get_the_intended_error(kind, as_array):
    agents, target, pattern = BAD_SEQUENCE_TARGETS[kind]
    spec = REGISTRY[kind]
    bad = spec(*agents, np.array(target) if as_array else list(target))
    with pytest.raises(ValueError, match=pattern) as info:
        Formation(4, 2, [bad])
    assert spec.__name__ in str(info.value)  # names the culprit, formatted without crashing
    assert bad.describe().startswith(spec.__name__)


def test_issue_example_bearing_list_targets():
    with pytest.raises(ValueError, match=r"Bearing\(0→1, target=\(2, 0\)\).*unit vector"):
        Formation(3, 2, [Bearing(0, 1, [2.0, 0.0]), Bearing(1, 2, [0.0, 1.0])])


def test_valid_sequence_targets_work_and_describe():
    f = Formation(
        3,
        2,
        [Bearing(0, 1, [1.0, 0.0]), Displacement(1, 2, np.array([0.0, 1.0])), Distance(0, 2, 1.5)],
    )
    assert f.max_error(f.reference_positions)[0] < 1e-6
    # a duplicate with list targets is reported (both constraints described)
    with pytest.raises(ValueError, match=r"duplicate.*Bearing\(1→0, target=\(-1, 0\)\)"):
        Formation(3, 2, [Bearing(0, 1, [1.0, 0.0]), Bearing(1, 0, [-1.0, 0.0])])
    # unrealisable list targets are named in the realiser's message
    with pytest.raises(ValueError, match=r"cannot be realised.*Displacement\(0→2, target=\(5, 5\)"):
        Formation(
            3,
            2,
            [
                Displacement(0, 1, [1.0, 0.0]),
                Displacement(1, 2, [0.0, 1.0]),
                Displacement(0, 2, np.array([5.0, 5.0])),
            ],
        )


def test_non_numeric_targets_are_value_errors():
    for c in (Distance(0, 1, "far"), Bearing(0, 1, "east"), Angle(0, 1, 2, "right")):
        with pytest.raises(ValueError, match=type(c).__name__):
            Formation(3, 2, [c])


# ---------------------------------------------------------------------------- realiser (issue 11.4)
def _lattice(n: int, kind=Distance, spacing: float = 1.0) -> tuple[np.ndarray, list]:
    pos, pairs = lattice_positions(n, spacing)
    return pos, list(Formation.from_shape(pos, [kind(t, h) for t, h in pairs]).constraints)


def _all_gaps(pos: np.ndarray) -> np.ndarray:
    return np.linalg.norm(pos[:, None] - pos[None], axis=-1)


@pytest.mark.parametrize("n", [9, 12, 16, 20, 30, 100])
def test_lattice_distance_targets_are_realised_quickly(n):
    """These used to be rejected ("cannot be realised (best max error 1e-16) … not met:" and an
    empty list): least squares from random starts folds the lattice onto itself."""
    pos, cons = _lattice(n)
    start = time.perf_counter()
    f = Formation(n, 2, cons)  # no reference: the realiser must find one
    elapsed = time.perf_counter() - start
    q = f.reference_positions
    assert f.max_error(q)[0] < 1e-9
    assert f.rigidity().is_rigid
    # a triangulated lattice is globally rigid: the realisation is the lattice, up to congruence
    np.testing.assert_allclose(_all_gaps(q), _all_gaps(pos), atol=1e-8)
    assert elapsed < 20.0  # ~1 s for 100 agents on an idle core


@pytest.mark.parametrize("kind", [Bearing, Displacement])
def test_lattice_bearing_and_displacement_targets_are_realised(kind):
    pos, cons = _lattice(30, kind)
    f = Formation(30, 2, cons)
    gaps = _all_gaps(f.reference_positions)
    scale = np.sum(gaps) / np.sum(_all_gaps(pos))  # bearings fix the shape up to scale
    np.testing.assert_allclose(gaps, scale * _all_gaps(pos), atol=1e-8)


def test_lattice_angle_targets_are_realised():
    pos, pairs = lattice_positions(16)
    edges = {frozenset(p) for p in pairs}
    triangles = [
        t
        for t in itertools.combinations(range(16), 3)
        if all(frozenset(e) in edges for e in itertools.combinations(t, 2))
    ]
    ref = Formation.from_shape(
        pos, [Angle(a, b, c) for a, b, c in triangles] + [Angle(b, a, c) for a, b, c in triangles]
    )
    f = Formation(16, 2, ref.constraints)
    assert f.max_error(f.reference_positions)[0] < 1e-9 and f.rigidity().is_rigid
    assert closest_pair(f.reference_positions)[0] > 0.1


def test_three_hundred_agents_realise_in_seconds():
    pos, cons = _lattice(300)
    start = time.perf_counter()
    f = Formation(300, 2, cons)
    assert time.perf_counter() - start < 60.0  # ~3 s on an idle core
    assert f.max_error(f.reference_positions)[0] < 1e-9


@pytest.mark.parametrize("spacing", [1e-4, 1e-7, 1e5])
def test_tiny_and_huge_distance_targets_keep_their_shape(spacing):
    """The "met" test is relative to the formation's length scale: tiny targets used to be
    "met" by nearly coincident agents (|z|² − d*² is tiny for any small configuration)."""
    pos, cons = _lattice(12, spacing=spacing)
    f = Formation(12, 2, cons)
    np.testing.assert_allclose(
        _all_gaps(f.reference_positions), _all_gaps(pos), atol=1e-8 * spacing
    )


def test_zero_displacement_target_names_the_coinciding_agents():
    with pytest.raises(ValueError, match="distinct agent positions") as info:
        Formation(3, 2, [Displacement(0, 1, (0.0, 0.0)), Displacement(1, 2, (1.0, 0.0))])
    msg = str(info.value)
    assert "agents 0 and 1" in msg and "Displacement(0→1" in msg
    assert "Constraints not met" not in msg


def test_displacements_that_bring_unrelated_agents_together_are_rejected():
    cons = [Displacement(0, 1, (1.0, 0.0)), Displacement(1, 2, (-1.0, 0.0))]
    with pytest.raises(ValueError, match="agents 0 and 2 at the same place"):
        Formation(3, 2, cons)
    with pytest.raises(ValueError, match="agents 0 and 2"):  # given positions too
        Formation.from_shape(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), cons)


def test_printed_distance_targets_still_name_the_unmet_constraints():
    targets = (R2 / 2, R2 / 2, R2 / 2, R2 / 2, 2.0)
    with pytest.raises(ValueError, match="cannot be realised") as info:
        Formation(4, 2, [Distance(t, h, d) for (t, h), d in zip(B3, targets, strict=True)])
    listed = str(info.value).split("Constraints not met: ")[1]
    assert listed.count("Distance(") >= 1 and "off by" in listed


def test_unmet_constraints_tied_to_the_printed_digits_keep_their_own_order(monkeypatch):
    """The message must not depend on the solver's round-off: errors equal to the 3 printed
    digits are listed in the constraints' order, a clearly larger one first."""
    f = Formation.from_shape(
        np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
        [Distance(0, 1), Distance(1, 2), Distance(0, 2)],
    )
    noise = np.array([0.4 - 1e-12, 0.4 + 1e-12, 0.9])  # ties up to round-off, then the worst
    monkeypatch.setattr(f, "constraint_errors", lambda pos: noise[None])
    order = [f.constraints.index(c) for c, _ in f._unmet(f.reference_positions)]
    assert order == [2, 0, 1]


def test_given_positions_that_meet_the_targets_skip_the_search(monkeypatch):
    import formation_envs.formation as formation_module

    pos, cons = _lattice(100)
    monkeypatch.setattr(formation_module, "least_squares", None)  # any search would fail
    f = Formation(100, 2, cons, reference_positions=pos)
    np.testing.assert_array_equal(f.reference_positions, pos)


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e200])
def test_reference_positions_must_be_finite_and_bounded(bad):
    """Issue 11: a NaN (or inf, or 1e200) reference shape is named, not a raw scipy error."""
    ref = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    ref[1, 0] = bad
    cons = [Distance(0, 1, 1.0), Distance(1, 2, R2), Distance(0, 2, 1.0)]
    with pytest.raises(ValueError, match="reference_positions must be finite"):
        Formation(3, 2, cons, reference_positions=ref)


def _dense_rank(formation) -> int:
    jac = formation.jacobian(formation.reference_positions)[0]
    sv = np.linalg.svd(jac, compute_uv=False)
    return int(np.sum(sv > RANK_RTOL * max(sv.max(), 1.0)))


@pytest.mark.parametrize(
    "make",
    [
        lambda: ring(250),
        lambda: triangulated(250, "distance"),
        lambda: triangulated(250, "bearing"),
    ],
)
def test_sparse_rigidity_matches_dense_svd(make, monkeypatch):
    formation = make()
    rank = _dense_rank(formation)
    assert formation.n_agents * formation.dim > SPARSE_RIGIDITY_DOF
    monkeypatch.setattr(np.linalg, "svd", None)  # the sparse certificate must decide alone
    report = formation.rigidity()
    assert report.is_rigid and report.rank == rank == report.required_rank


def test_sparse_rigidity_falls_back_for_flexible_formations():
    formation = ring(250, "distance")  # a cycle of distances is flexible for N > 3
    report = formation.rigidity()
    assert not report.is_rigid and report.rank == _dense_rank(formation)
