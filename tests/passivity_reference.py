"""numpy references of every constraint type's slot formulas, written independently of the
compiled ones in ``formation_envs/constraints/<type>.py``: the error a member computes from its
relative measurements and the passivity law's per-slot force, and u^f from them. The tests hold
the compiled law to these (bit for bit in 2-D, where both sum in the same order)."""

from __future__ import annotations

import numpy as np

from baselines.gains import Gains
from formation_envs.constraints.kernels import TINY
from formation_envs.observation import ObservationLayout

Array = np.ndarray
_sum = np.add.reduce


def _dot(a: Array, b: Array) -> Array:
    return _sum(a * b, axis=-1, keepdims=True)


def _unit_and_norm(x: Array) -> tuple[Array, Array]:
    r = np.maximum(np.sqrt(_sum(x * x, axis=-1, keepdims=True)), TINY)
    return x / r, r


def _project(s: Array, x: Array) -> Array:
    return x - s * _dot(s, x)


def _rot(x: Array) -> Array:
    return np.stack([x[..., 1], -x[..., 0]], axis=-1)


def _angle_legs(f: dict[str, Array], a: str, b: str) -> tuple[Array, Array]:
    vertex = f["is_vertex"] > 0.5
    return np.where(vertex, f[a], -f[a]), np.where(vertex, f[b], f[b] - f[a])


def _angle_force(f: dict[str, Array], damping: float) -> Array:
    u, v = _angle_legs(f, "r1", "r2")
    du, dv = _angle_legs(f, "w1", "w2")
    su, nu = _unit_and_norm(u)
    sv, nv = _unit_and_norm(v)
    gu, gv = _project(su, sv) / nu, _project(sv, su) / nv
    tau = f["error"][..., :1] + damping * (_dot(gu, du) + _dot(gv, dv))
    return np.where(f["is_vertex"] > 0.5, (gu + gv) * tau, -gu * tau)


def _bearing_force(f: dict[str, Array], damping: float) -> Array:
    s1, n1 = _unit_and_norm(f["r1"])
    return _project(s1, f["error"] + damping * _project(s1, f["w1"]) / n1) / n1


def _signed_area_force(f: dict[str, Array], damping: float) -> Array:
    rot1, rot2 = _rot(f["r1"]), _rot(f["r2"])
    edot = 0.5 * (_dot(rot2, f["w1"]) - _dot(rot1, f["w2"]))
    return -0.5 * (rot1 - rot2) * (f["error"][..., :1] + damping * edot)


#: The passivity law's force on the observing agent per slot: (slot fields, D) → (…, K, d).
FORCE_TERMS = {
    "displacement": lambda f, damping: f["error"] + damping * f["w1"],
    "distance": lambda f, damping: (
        f["r1"] * (f["error"][..., :1] + damping * _dot(f["r1"], f["w1"]))
    ),
    "bearing": _bearing_force,
    "angle": _angle_force,
    "signed_area": _signed_area_force,
}


def _angle_error(target: Array, vertex: Array, r1: Array, r2: Array) -> Array:
    va = np.where(vertex[:, None], r1, -r1)
    vb = np.where(vertex[:, None], r2, r2 - r1)
    unit_a, _ = _unit_and_norm(va)
    unit_b, _ = _unit_and_norm(vb)
    return np.sum(unit_a * unit_b, axis=-1) - target[..., 0]


def _unit(x: Array) -> Array:
    return _unit_and_norm(x)[0]


#: The error a member computes from r1, r2 and its slot target: (…, R, d) or (…, R) scalars.
SLOT_ERRORS = {
    "displacement": lambda target, vertex, r1, r2: r1 - target,
    "distance": lambda target, vertex, r1, r2: np.sum(r1**2, axis=-1) - target[..., 0] ** 2,
    "bearing": lambda target, vertex, r1, r2: _unit(r1) - target,
    "angle": _angle_error,
    "signed_area": lambda target, vertex, r1, r2: (
        0.5 * (r1[..., 0] * r2[..., 1] - r1[..., 1] * r2[..., 0]) - target[..., 0]
    ),
}


def formation_force(layout: ObservationLayout, obs: Array, gains: Gains) -> Array:
    """u^f_i ``(..., d)`` from observations ``(..., size)``: per slot the term of its type (the
    argmax of its one-hot: an all-zero slot counts as type 0), times its mask, summed."""
    obs = np.asarray(obs, dtype=float)
    if gains.k_f != 1.0:
        obs = obs.copy()
        slots = obs[..., layout.slots].reshape(*obs.shape[:-1], layout.max_degree, -1)
        slots[..., layout.slot_offsets["error"]] *= gains.k_f
        obs[..., layout.slots] = slots.reshape(*obs.shape[:-1], -1)
    f = layout.unpack(obs)
    kind = np.argmax(f["kind"], axis=-1)[..., None]
    terms = [FORCE_TERMS[k](f, gains.damping(k)) for k in layout.kinds]
    forces = np.select([kind == c for c in range(layout.n_kinds)], terms)
    return _sum(forces * f["mask"], axis=-2)
