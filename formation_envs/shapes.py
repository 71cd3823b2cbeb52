"""Formations of any size: rings, triangulated patches and the tasks' ``n_agents`` formations.

All have E = O(N) constraints, so a step costs O(N + E):

* :func:`ring` — N agents evenly on a circle, the cycle 0 → 1 → … → N−1 → 0. With
  displacement constraints it is rigid (a connected graph fixes every relative position);
  distance or bearing rings are flexible for N > 3 and need ``allow_flexible=True`` in an env.
* :func:`triangulated` — N agents on a triangular lattice (rows of ⌈√N⌉, unit spacing), every
  lattice neighbour pair constrained (E ≈ 3N): infinitesimally rigid for distance, bearing and
  displacement constraints, and well conditioned (equilateral triangles).

* :func:`lattice_formation` — the formation a task builds for ``n_agents=N, dim=d``
  (``<task>_v0.parallel_env(n_agents=6)``, :meth:`~formation_envs.tasks.Task.sized_formation`):
  N agents of a compact patch of the triangular (d = 2) or face-centred cubic (d = 3) lattice
  at unit spacing, constrained along every nearest-neighbour edge (angles: at two corners of
  every unit triangle). Rigid for every N ≥ 3 (``Formation.rigidity()`` is checked when it is
  built).

Targets are read off the reference shape, so they are realisable by construction.

Random starts (``preset=None``) reject any pair of agents closer than 4 × ``collision_radius``;
with hundreds of agents the default ``start_noise`` (0.3 edge lengths) rarely passes, so give
large formations a smaller one (e.g. ``start_noise=0.1``) or ``initial_positions``.
"""

from __future__ import annotations

import numpy as np

from formation_envs.constraints import REGISTRY
from formation_envs.formation import Formation

Array = np.ndarray

#: The registered two-member (edge) types, by kind.
_EDGE_TYPES = {k: t for k, t in REGISTRY.items() if len(t.member_fields) == 2}


def circle_positions(n_agents: int, spacing: float = 1.0) -> Array:
    """N points evenly on a circle, neighbours ``spacing`` apart, ``(N, 2)``."""
    if int(n_agents) != n_agents or n_agents < 3:
        raise ValueError(f"a ring needs n_agents ≥ 3, got {n_agents!r}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a finite number > 0, got {spacing!r}")
    n = int(n_agents)
    radius = spacing / (2.0 * np.sin(np.pi / n))
    theta = 2.0 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)


def _edge_formation(pos: Array, pairs: list[tuple[int, int]], kind: str) -> Formation:
    if kind not in _EDGE_TYPES:
        raise ValueError(f"kind must be one of {sorted(_EDGE_TYPES)}, got {kind!r}")
    cls = _EDGE_TYPES[kind]
    return Formation.from_shape(pos, [cls(int(t), int(h)) for t, h in pairs])


def ring(n_agents: int, kind: str = "displacement", spacing: float = 1.0) -> Formation:
    """The cycle graph on N agents with ``kind`` constraints (edges i → i+1 mod N)."""
    pos = circle_positions(n_agents, spacing)
    n = len(pos)
    return _edge_formation(pos, [(i, (i + 1) % n) for i in range(n)], kind)


def lattice_positions(n_agents: int, spacing: float = 1.0) -> tuple[Array, list[tuple[int, int]]]:
    """N points on a triangular lattice, row by row (⌈√N⌉ per row), and its neighbour pairs."""
    if int(n_agents) != n_agents or n_agents < 3:
        raise ValueError(f"a triangulated formation needs n_agents ≥ 3, got {n_agents!r}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a finite number > 0, got {spacing!r}")
    n = int(n_agents)
    cols = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    row, col = k // cols, k % cols
    pos = spacing * np.stack([col + 0.5 * (row % 2), row * np.sqrt(3.0) / 2.0], axis=1)
    index = {(int(r), int(c)): int(i) for i, r, c in zip(k, row, col, strict=True)}
    pairs = []
    for i, r, c in zip(
        k.tolist(), row.tolist(), col.tolist(), strict=True
    ):  # construction only, O(N)
        shift = r % 2  # odd rows sit half a spacing to the right
        for rr, cc in ((r, c - 1), (r - 1, c - 1 + shift), (r - 1, c + shift)):
            j = index.get((rr, cc))
            if j is not None:
                pairs.append((j, i))
    return pos, pairs


def triangulated(n_agents: int, kind: str = "distance", spacing: float = 1.0) -> Formation:
    """A triangular-lattice patch of N agents, every neighbour pair constrained (E ≈ 3N)."""
    pos, pairs = lattice_positions(n_agents, spacing)
    return _edge_formation(pos, pairs, kind)


#: Nearest-neighbour offsets of the face-centred cubic lattice at unit spacing (12 of them).
_FCC_OFFSETS = np.array(
    [(a, b, 0) for a in (-1, 1) for b in (-1, 1)]
    + [(a, 0, b) for a in (-1, 1) for b in (-1, 1)]
    + [(0, a, b) for a in (-1, 1) for b in (-1, 1)],
    dtype=float,
) / np.sqrt(2.0)


def compact_lattice(n_agents: int, dim: int = 2) -> Array:
    """N points of the triangular (d = 2) or face-centred cubic (d = 3) lattice at unit spacing,
    ``(N, d)``, grown from the origin: each next point is the lattice point with the most unit
    neighbours already placed (ties: nearest the origin, then by coordinates), so the patch is
    compact and triangulated (unit triangles in 2-D, tetrahedra in 3-D)."""
    if isinstance(n_agents, bool) or int(n_agents) != n_agents or n_agents < 3:
        raise ValueError(f"n_agents must be an integer ≥ 3, got {n_agents!r}")
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    n = int(n_agents)
    reach = int(np.ceil(n ** (1 / dim))) + 2
    k = np.arange(-reach, reach + 1, dtype=float)
    if dim == 2:  # a·(1, 0) + b·(½, √3/2)
        a, b = (g.ravel() for g in np.meshgrid(k, k, indexing="ij"))
        pts = np.stack([a + 0.5 * b, b * np.sqrt(3.0) / 2.0], axis=1)
    else:  # integer points of even coordinate sum, scaled to unit spacing
        grid = np.stack([g.ravel() for g in np.meshgrid(k, k, k, indexing="ij")], axis=1)
        pts = grid[grid.sum(axis=1) % 2 == 0] / np.sqrt(2.0)
    radius = np.round(np.linalg.norm(pts, axis=1), 9)
    rank = np.empty(len(pts), dtype=np.int64)
    rank[np.lexsort((*pts.T[::-1], radius))] = np.arange(len(pts))  # the tie-break order
    near = np.isclose(np.linalg.norm(pts[:, None] - pts[None], axis=-1), 1.0, rtol=1e-9, atol=0)
    count = np.zeros(len(pts), dtype=np.int64)  # placed unit neighbours of each point
    placed = np.zeros(len(pts), dtype=bool)
    order = []
    for _ in range(n):  # construction only: N picks, each vectorised over the candidates
        score = np.where(placed, -1, count * len(pts) - rank)
        best = int(np.argmax(score))
        placed[best] = True
        count += near[best]
        order.append(best)
    return pts[order]


def unit_edges(positions: Array, reach: float = 1.0) -> Array:
    """All pairs (i < j) of points at most ``reach`` apart (1: lattice neighbours), ``(E, 2)``."""
    dist = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    i, j = np.nonzero(np.triu(dist <= reach * (1 + 1e-9), 1))
    return np.stack([i, j], axis=1)


def _triangles(edges: Array, n: int) -> Array:
    """All triangles (i < j < k) of the graph ``edges``, ``(T, 3)``."""
    adj = np.zeros((n, n), dtype=bool)
    adj[edges[:, 0], edges[:, 1]] = adj[edges[:, 1], edges[:, 0]] = True
    i, j = edges.T
    e, k = np.nonzero(adj[i] & adj[j])  # agents adjacent to both ends of edge e
    keep = k > j[e]
    return np.stack([i[e][keep], j[e][keep], k[keep]], axis=1)


#: The constraint layouts of :func:`lattice_formation` (the tasks' ``n_agents`` formations).
LATTICE_KINDS = ("displacement", "distance", "bearing", "angle", "mixed")


def _lattice_constraints(pos: Array, edge_array: Array, kind: str) -> Formation:
    """The formation of ``kind`` constraints on the edges ``edge_array`` of the shape ``pos``."""
    edges = [(int(i), int(j)) for i, j in edge_array]
    if kind == "angle":
        tri = _triangles(edge_array, len(pos)).tolist()
        specs = [REGISTRY["angle"](a, b, c) for a, b, c in tri]
        specs += [REGISTRY["angle"](b, a, c) for a, b, c in tri]
    elif kind == "mixed":
        specs = [REGISTRY["distance"](i, j) for i, j in edges]
        specs += [REGISTRY["bearing"](i, j) for i, j in edges[::2]]
    else:
        specs = [REGISTRY[kind](i, j) for i, j in edges]
    return Formation.from_shape(pos, specs)


def lattice_formation(n_agents: int, dim: int, kind: str) -> Formation:
    """N agents of :func:`compact_lattice` with ``kind`` constraints, rigid by construction.

    ``"displacement"``, ``"distance"``, ``"bearing"``: that type on every unit edge;
    ``"angle"`` (d = 2 only): the angles at two corners of every unit triangle; ``"mixed"``:
    distances on every unit edge plus a bearing on every other one (which fix the rotation).
    Where unit edges leave the patch flexible (a few small 3-D patches), the next longer
    lattice distances are constrained too, until ``Formation.rigidity()`` is rigid.
    """
    if kind not in LATTICE_KINDS:
        raise ValueError(f"kind must be one of {LATTICE_KINDS}, got {kind!r}")
    if kind == "angle" and dim != 2:
        raise ValueError(f"angle constraints are 2-D only, got dim={dim!r}")
    pos = compact_lattice(n_agents, dim)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    shells = np.unique(np.round(dist[np.triu_indices(len(pos), 1)], 9))
    for reach in shells:  # every pair at the last shell: rigid for N ≥ 3 of every layout
        formation = _lattice_constraints(pos, unit_edges(pos, reach), kind)
        if formation.rigidity().is_rigid:
            break
    formation.require_rigid(f"the {n_agents}-agent {dim}-D lattice formation")
    return formation
