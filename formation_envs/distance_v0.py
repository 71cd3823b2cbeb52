"""Distance-based rigid formation (paper §4.1, eq. (cld), Theorem 2).

Description
-----------
    Each constraint fixes |q_head − q_tail| → d_j*. The error e_j = |z_j|² − d_j*² has energy
    ¼e_j². Invariant to rigid motions; the formation must be infinitesimally distance rigid.
    Every agent also tracks the common velocity v*.

    Presets: ``preset="paper"``: example 2 on graph B3 with sides √2 and diagonal 2 (the printed
    √2/2 cannot be realised: theory §4); from the paper's q(0) it folds agents 1 and 3 together.
    ``preset="paper_area"``: the same plus the signed areas of triangles (1,2,4) and (2,3,4)
    (``SignedArea``, docs/theory.md §6), which rule out the fold: it reaches the intended
    diamond. The task takes distance and signed-area constraints.

Action Space / Observation Space / Rewards / Starting State / Episode End / Arguments
-----------------------------------------------------------------------------------
    See below (common to all five tasks).

Version History
---------------
    v0: initial release (0.1.0); what changed within v0 is common to all five tasks (below).

Usage::

    from formation_envs import distance_v0
    env = distance_v0.parallel_env(preset="paper")
    gymnasium.make("formation_envs/Distance-v0")  # centralised view
"""

from formation_envs.env import make_env_fns

env, parallel_env, raw_env = make_env_fns("distance", __doc__)

__all__ = ["env", "parallel_env", "raw_env"]
