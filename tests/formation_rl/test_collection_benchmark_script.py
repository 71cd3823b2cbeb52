"""scripts/collection_benchmark.py: every variant collects and updates, and bad input exits 2."""

from __future__ import annotations

import pytest
from rl_helpers import load_script

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")


@pytest.mark.slow
def test_every_variant_is_timed(capsys):
    bench = load_script("collection_benchmark")
    res = bench.main(["--rollouts", "1", "--threads", "2"])
    assert torch.get_num_threads() == 1  # restored for whatever runs next
    for name in ("1", "2"):
        t = res["variants"][name]
        assert t["collect"] > 0 and t["update"] > 0, name
        assert 0 < t["env"] < t["collect"], name  # the env side is timed inside collection
        assert t["learner"] == pytest.approx(t["collect"] - t["env"]), name
    out = capsys.readouterr().out
    assert "| 2 |" in out and "env side (s)" in out and "collection / 1 thread" in out


@pytest.mark.parametrize("argv", [["--rollouts", "0"], ["--threads", "0"]])
def test_bad_arguments_exit_with_a_message(argv, capsys):
    bench = load_script("collection_benchmark")
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert "must be positive integers" in capsys.readouterr().err
