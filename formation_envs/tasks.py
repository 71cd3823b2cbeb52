"""The five tasks and the paper's Section 5 examples as presets (docs/theory.md §4).

Agent numbers here are 0-based: the paper's agent k is index k − 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from formation_envs.constraints import KINDS, Angle, Bearing, Displacement, Distance, SignedArea
from formation_envs.errors import unknown_name
from formation_envs.formation import Formation
from formation_envs.shapes import lattice_formation

Array = np.ndarray

_R2 = float(np.sqrt(2.0))
_S = _R2 / 2.0
_PI = float(np.pi)

#: Initial positions of the paper's examples 1–3 (diamond, agents 1..4).
_DIAMOND_START = ((1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (3.0, 2.0))


@dataclass(frozen=True)
class PaperExample:
    """One of the paper's simulation examples: the formation, q(0), v* and a horizon (s)."""

    name: str
    formation: Formation
    initial_positions: Array
    target_velocity: Array
    horizon: float
    description: str = ""


@dataclass(frozen=True)
class Task:
    """A formation task: which constraint types it accepts, its paper presets and the layout
    of its ``n_agents`` formations (a :data:`~formation_envs.shapes.LATTICE_KINDS` name)."""

    name: str
    kinds: frozenset[str]
    presets: dict[str, PaperExample] = field(repr=False)
    lattice_kind: str = ""
    default_preset: str = "paper"

    @property
    def dims(self) -> tuple[int, ...]:
        """The dimensions d its ``n_agents`` formations exist in (angles: the plane only)."""
        return (2,) if self.lattice_kind == "angle" else (2, 3)

    def sized_formation(self, n_agents: int, dim: int = 2) -> Formation:
        """The task's rigid formation of ``n_agents`` agents in R^dim: a compact lattice patch
        (:func:`formation_envs.shapes.lattice_formation`); raises ``ValueError`` for N < 3
        or a dimension the task's constraints do not have."""
        if not self.lattice_kind:
            raise ValueError(f"the {self.name} task has no n_agents formations (no lattice_kind)")
        if dim not in self.dims:
            raise ValueError(
                f"the {self.name} task's n_agents formations exist in dim {self.dims}, got "
                f"dim={dim!r}"
            )
        if isinstance(n_agents, bool) or not isinstance(n_agents, int | np.integer):
            raise ValueError(f"n_agents must be an integer ≥ 3, got {n_agents!r}")
        return _sized_formation(self.lattice_kind, int(n_agents), int(dim))

    def check_formation(self, formation: Formation) -> None:
        """Raise ``ValueError`` if ``formation`` uses a constraint type this task does not take."""
        wrong = [c for c in formation.constraints if c.kind not in self.kinds]
        if wrong:
            allowed = ", ".join(sorted(self.kinds))
            raise ValueError(
                f"the {self.name} task takes {allowed} constraints only; got {wrong[0]!r}"
            )


def _displacement_line() -> Formation:
    return Formation(
        4,
        2,
        [
            Displacement(0, 1, (-1.0, 1.0)),
            Displacement(1, 2, (1.0, 1.0)),
            Displacement(2, 3, (1.0, -1.0)),
        ],
    )


def _displacement_ring() -> Formation:
    return Formation(
        4,
        2,
        [
            Displacement(0, 1, (-1.0, 1.0)),
            Displacement(1, 2, (1.0, 1.0)),
            Displacement(2, 3, (1.0, -1.0)),
            Displacement(3, 0, (-1.0, -1.0)),
        ],
    )


#: Graph B3 of examples 2 and 3: edges (1→2), (2→3), (3→4), (4→1), (4→2).
_B3 = ((0, 1), (1, 2), (2, 3), (3, 0), (3, 1))


def _distance_b3() -> Formation:
    # Erratum (docs/theory.md §4): the printed sides √2/2 with diagonal 2 cannot be realised.
    targets = (_R2, _R2, _R2, _R2, 2.0)
    return Formation(4, 2, [Distance(t, h, d) for (t, h), d in zip(_B3, targets, strict=True)])


#: The intended diamond of examples 1–3 (Example 1's displacements), agents 1..4.
_DIAMOND = ((0.0, 0.0), (-1.0, 1.0), (0.0, 2.0), (1.0, 1.0))


def _distance_b3_area() -> Formation:
    """Example 2 plus the signed areas of triangles (1,2,4) and (2,3,4) (docs/theory.md §6),
    targets from the intended diamond: they rule out the fold of agents 1 and 3."""
    areas = [SignedArea(0, 1, 3), SignedArea(1, 2, 3)]
    diamond = np.array(_DIAMOND)
    return Formation(
        4,
        2,
        [*_distance_b3().constraints, *(a.with_target_from(diamond) for a in areas)],
        reference_positions=diamond,
    )


def _bearing_b3() -> Formation:
    targets = ((-_S, _S), (_S, _S), (_S, -_S), (-_S, -_S), (-1.0, 0.0))
    return Formation(4, 2, [Bearing(t, h, s) for (t, h), s in zip(_B3, targets, strict=True)])


def _angle_two_triangles() -> Formation:
    """Triangles (1,2,3) and (1,3,4) sharing edge 1–3 (docs/paper_choices.md).

    θ1 = ∠(2,1,3) = π/2 at agent 1, φ1 = ∠(1,2,3) = π/4 at agent 2,
    θ2 = ∠(3,1,4) = π/4 at agent 1, φ2 = ∠(1,4,3) = π/4 at agent 4.
    """
    return Formation(
        4,
        2,
        [
            Angle(0, 1, 2, _PI / 2),
            Angle(1, 0, 2, _PI / 4),
            Angle(0, 2, 3, _PI / 4),
            Angle(3, 0, 2, _PI / 4),
        ],
    )


def _heterogeneous_diamond() -> Formation:
    """The diamond 1=(1,2), 2=(2,3), 3=(2,1), 4=(3,2) with the printed five constraints and one
    completing distance (docs/paper_choices.md): θ = ∠(2,1,3) = π/2, φ = ∠(2,1,4) = π/4,
    d(1,2) = √2, s(3→2) = (0,1), s(1→4) = (1,0), completion d(2,4) = √2.
    """
    return Formation(
        4,
        2,
        [
            Angle(0, 1, 2, _PI / 2),
            Angle(0, 1, 3, _PI / 4),
            Distance(0, 1, _R2),
            Bearing(2, 1, (0.0, 1.0)),
            Bearing(0, 3, (1.0, 0.0)),
            Distance(1, 3, _R2),
        ],
    )


@lru_cache(maxsize=64)
def _sized_formation(kind: str, n_agents: int, dim: int) -> Formation:
    return lattice_formation(n_agents, dim, kind)


def _example(name, formation, q0, v, horizon, description) -> PaperExample:
    return PaperExample(
        name=name,
        formation=formation,
        initial_positions=np.array(q0, dtype=float),
        target_velocity=np.array(v, dtype=float),
        horizon=float(horizon),
        description=description,
    )


def _build_tasks() -> dict[str, Task]:
    one = (1.0, 1.0)
    three = (3.0, 3.0)
    return {
        "displacement": Task(
            "displacement",
            frozenset({"displacement"}),
            lattice_kind="displacement",
            presets={
                "paper": _example(
                    "paper",
                    _displacement_ring(),
                    _DIAMOND_START,
                    one,
                    20.0,
                    "Example 1, cyclic ring graph",
                ),
                "paper_line": _example(
                    "paper_line",
                    _displacement_line(),
                    _DIAMOND_START,
                    one,
                    20.0,
                    "Example 1, acyclic line graph",
                ),
            },
        ),
        "distance": Task(
            "distance",
            frozenset({"distance", "signed_area"}),
            lattice_kind="distance",
            presets={
                "paper": _example("paper", _distance_b3(), _DIAMOND_START, one, 20.0, "Example 2"),
                "paper_area": _example(
                    "paper_area",
                    _distance_b3_area(),
                    _DIAMOND_START,
                    one,
                    20.0,
                    "Example 2 plus two signed areas: no fold",
                ),
            },
        ),
        "bearing": Task(
            "bearing",
            frozenset({"bearing"}),
            lattice_kind="bearing",
            presets={
                "paper": _example("paper", _bearing_b3(), _DIAMOND_START, one, 20.0, "Example 3")
            },
        ),
        "angle": Task(
            "angle",
            frozenset({"angle"}),
            lattice_kind="angle",
            presets={
                "paper": _example(
                    "paper",
                    _angle_two_triangles(),
                    ((3.1357, 3.1311), (4.1515, 4.0342), (4.1486, 2.1412), (3.0784, 0.0064)),
                    three,
                    50.0,
                    "Example 4",
                )
            },
        ),
        "heterogeneous": Task(
            "heterogeneous",
            frozenset(KINDS),  # every registered type
            lattice_kind="mixed",
            presets={
                "paper": _example(
                    "paper",
                    _heterogeneous_diamond(),
                    ((1.0844, 2.1311), (2.1831, 3.0071), (2.1584, 1.1698), (3.1919, 2.1868)),
                    three,
                    30.0,
                    "Example 5",
                )
            },
        ),
    }


TASKS: dict[str, Task] = _build_tasks()


def get_task(name: str) -> Task:
    """The task called ``name``; an unknown name suggests the closest (``did you mean …``)."""
    if not isinstance(name, str) or name not in TASKS:
        raise unknown_name("task", name, TASKS)
    return TASKS[name]
