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


def test_torch_is_pinned_to_the_cpu_wheel():
    pyproject = (ROOT / "pyproject.toml").read_text()
    torch_lines = [line for line in pyproject.splitlines() if '"torch' in line]
    assert torch_lines and all("torch==2.13.0" in line for line in torch_lines)
