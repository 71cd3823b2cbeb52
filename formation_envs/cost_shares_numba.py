"""The optional numba fast path of the per-agent rewards (:mod:`formation_envs.cost_shares`;
the simulator's ``backend="numba"``): the agents' own terms c_{k,i} and their rewards r_{k,i}
in one compiled call, the numpy path's numbers bit for bit (``tests/test_kernels_numba.py``).

The constraint energies' shares Σ_{j ∋ i} w_j |e_j|² / |members_j| stay numpy's matrix product
(its summation order is the BLAS library's); everything else repeats numpy operation by
operation: |ξ_i|² and |ũ_i|² as ``einsum`` sums them, Σ_l c_{k,l} in numpy's pairwise order.
"""

from __future__ import annotations

import numpy as np

from formation_envs.jit import njit
from formation_envs.kernels_numba import _pairwise, _sq

Array = np.ndarray


@njit
def _rewards(qdot, vstar, masses, force, shares, effort_weight, team, step_reward, beta, out):
    bsz, n, d = qdot.shape
    terms = np.empty(n)
    for b in range(bsz):
        for i in range(n):
            x0, x1 = qdot[b, i, 0] - vstar[b, 0], qdot[b, i, 1] - vstar[b, 1]
            x2 = qdot[b, i, 2] - vstar[b, 2] if d == 3 else 0.0
            f2 = force[b, i, 2] if d == 3 else 0.0
            kinetic = (0.5 * masses[b, i]) * _sq(x0, x1, x2, d)
            effort = effort_weight * _sq(force[b, i, 0], force[b, i, 1], f2, d)
            terms[i] = (kinetic + shares[b, i]) + effort
        total = _pairwise(terms, 0, n)
        ok = np.isfinite(total) and total > 0 and np.isfinite(step_reward[b])
        weight = beta * (step_reward[b] if ok else 0.0)
        for i in range(n):
            spread = n * (terms[i] / total) - 1.0 if ok else 0.0
            out[b, i] = team[b] + weight * spread


def agent_rewards(
    qdot: Array,
    v_star: Array,
    masses: Array,
    force: Array,
    shares: Array,
    effort_weight: float,
    team: Array,
    step_reward: Array,
    beta: float,
) -> Array:
    """r_{k,i} (B, N): ``CostShares.terms`` then ``cost_shares.agent_rewards``, with the
    energy shares ``shares`` (B, N) = (w ⊙ |e|²) @ share already computed."""
    out = np.empty(masses.shape)
    _rewards(
        qdot, v_star, masses, force, shares, float(effort_weight), team, step_reward,
        float(beta), out,
    )  # fmt: skip
    return out
