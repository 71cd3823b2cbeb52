"""The README's two commands are the ones CI and a newcomer run."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split("```bash", 1)[1].split("```", 1)[0]
    return [line.strip() for line in block.strip().splitlines()]


def test_readme_opens_with_two_commands():
    text = (ROOT / "README.md").read_text()
    assert text.index("```bash") < text.index("\n## "), "the commands must come first"
    commands = _readme_commands()
    assert len(commands) == 2
    assert "train.py" in commands[0]
    assert "pytest" in commands[1]


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _readme_commands()[1] in [line.strip() for line in ci]


def _torch_requirements() -> list:
    """Every torch requirement of pyproject.toml's extras (``packaging`` Requirements)."""
    import pytest
    from packaging.requirements import Requirement

    tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for group in extras["optional-dependencies"].values() for r in group]
    return [r for r in reqs if r.name == "torch"]


def test_extras_take_a_torch_range_and_the_commands_pin_the_cpu_build():
    """The extras name a torch range (so a user's own torch in it installs beside them); both
    README commands, and so CI, install with the constraints file that pins the CPU build."""
    reqs = _torch_requirements()
    assert reqs, "no torch requirement in the extras"
    for req in reqs:
        assert "==" not in str(req.specifier), f"{req}: a range, not a pin"
        assert req.specifier.contains("2.13.0") and req.specifier.contains("2.14.0"), req
    pins = (ROOT / "constraints" / "cpu.txt").read_text().split("\n")
    pins = [line.strip() for line in pins if line.strip() and not line.startswith("#")]
    assert pins == ["torch==2.13.0"]
    for command in _readme_commands():
        assert "pip install -c constraints/cpu.txt -e" in command, command


def test_the_readme_barrier_example_runs_and_keeps_agents_apart():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Collision-free by construction", 1)[1]
    code = section.split("```python", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code.replace("print(", "_ = ("), "README", "exec"), scope)  # noqa: S102
    info = scope["infos"]["agent_0"]
    assert not any(scope["terminations"].values())
    assert info["min_distance"] > 0.3 and info["formation_error"] > 0.1  # apart, distorted
