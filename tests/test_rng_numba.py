"""formation_envs.rng_numba draws each copy's standard normals from its own PCG64 Generator
exactly as numpy does: the same numbers, the same generator states after, streams that numpy
calls continue; generators it does not serve are refused (the caller's loop runs)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba", reason="the kernel needs numba")

from formation_envs import rng_numba  # noqa: E402


def _states(rngs):
    return [r.bit_generator.state for r in rngs]


def test_the_self_check_passes():
    assert rng_numba.self_check()


def test_draws_and_states_are_numpys_over_many_steps():
    mine = [np.random.default_rng(s) for s in range(32)]
    ref = [np.random.default_rng(s) for s in range(32)]
    draws, got, want = rng_numba.NormalDraws(), np.empty((32, 40)), np.empty((32, 40))
    for _ in range(500):
        assert draws.fill(mine, got)
        for k, r in enumerate(ref):
            r.standard_normal(out=want[k])
        assert got.tobytes() == want.tobytes()
    assert _states(mine) == _states(ref)
    # numpy's own calls continue the same streams, and the kernel continues numpy's
    np.testing.assert_array_equal(mine[3].standard_normal(7), ref[3].standard_normal(7))
    assert draws.fill(mine, got)
    for k, r in enumerate(ref):
        r.standard_normal(out=want[k])
    assert got.tobytes() == want.tobytes()


def test_a_long_stream_covers_the_ziggurat_tails():
    """4 million draws: the wedge and tail branches (exp, log1p) run thousands of times."""
    got = np.empty((1, 4_000_000))
    assert rng_numba.NormalDraws().fill([np.random.default_rng(11)], got)
    want = np.random.default_rng(11).standard_normal(4_000_000)
    assert got[0].tobytes() == want.tobytes()
    assert np.abs(want).max() > 3.6541528853610088  # beyond r: the tail branch ran


def test_replaced_and_reseeded_generators_are_followed():
    rngs = [np.random.default_rng(s) for s in range(4)]
    draws, got = rng_numba.NormalDraws(), np.empty((4, 6))
    assert draws.fill(rngs, got)
    rngs[2] = np.random.default_rng(99)  # Engine.seed replaces a copy's generator
    rngs[1].bit_generator.state = np.random.default_rng(5).bit_generator.state  # a restore
    assert draws.fill(rngs, got)
    np.testing.assert_array_equal(got[2], np.random.default_rng(99).standard_normal(6))
    np.testing.assert_array_equal(got[1], np.random.default_rng(5).standard_normal(6))


def test_other_generators_are_refused():
    draws, out = rng_numba.NormalDraws(), np.empty((2, 3))
    other = [np.random.default_rng(0), np.random.Generator(np.random.MT19937(0))]
    assert not draws.fill(other, out)
    # nothing was drawn: both streams start where fresh generators do
    np.testing.assert_array_equal(other[0].random(3), np.random.default_rng(0).random(3))
    fresh = np.random.Generator(np.random.MT19937(0))
    np.testing.assert_array_equal(other[1].random(3), fresh.random(3))
    assert not draws.fill([np.random.default_rng(0)], np.empty((1, 3), np.float32))
