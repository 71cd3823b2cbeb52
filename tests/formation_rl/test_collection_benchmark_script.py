"""scripts/collection_benchmark.py: every variant collects and updates, and bad input exits 2."""

from __future__ import annotations

import os

import pytest
from rl_helpers import load_script

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")


def test_every_variant_is_timed(capsys, monkeypatch):
    monkeypatch.delenv("FORMATION_ENVS_BACKEND", raising=False)
    bench = load_script("collection_benchmark")
    res = bench.main(["--rollouts", "1", "--threads", "2", "--numpy", "--exact"])
    assert torch.get_num_threads() == 1  # restored for whatever runs next
    assert "FORMATION_ENVS_BACKEND" not in os.environ  # the numpy variant's switch, undone
    for name in ("sb3", "fast", "fast-2", "fast-numpy", "fast-exact"):
        assert res[name]["collect"] > 0 and res[name]["update"] > 0, name
    out = capsys.readouterr().out
    assert "| fast-2 |" in out and "| fast-numpy |" in out and "collection / sb3" in out
    assert "| fast-exact |" in out
    tanh = res["tanh"]
    assert tanh["torch_rollout"] > 0 and tanh["numpy_minibatch"] > 0
    assert tanh["max_ulp"] <= 1  # both faithful: never more than one unit in the last place apart
    assert 0 < tanh["differ"] < 1 and tanh["torch_exact"] > 0.99
    assert "torch's tanh layers in `fast`'s update" in out and "rounding over 10⁶ entries" in out


@pytest.mark.parametrize("argv", [["--rollouts", "0"], ["--threads", "0"]])
def test_bad_arguments_exit_with_a_message(argv, capsys):
    bench = load_script("collection_benchmark")
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert "must be positive integers" in capsys.readouterr().err
