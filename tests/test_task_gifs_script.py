"""scripts/task_gifs.py: bad arguments are named errors; one GIF of the paper's controller."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


def load_script(name: str):
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("args", "named"),
    [(["--frames", "1"], "--frames"), (["--size", "8"], "--size"), (["--speed", "0"], "--speed")],
)
def test_bad_arguments_are_named(args, named, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_script("task_gifs").main([*args, "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and named in capsys.readouterr().err


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(SystemExit):
        load_script("task_gifs").main(["--out", str(f)])
    assert "is a file" in capsys.readouterr().err


def test_a_gif_loops_over_the_episode(tmp_path, monkeypatch):
    gifs = load_script("task_gifs")
    monkeypatch.setattr(gifs, "EPISODES", (("bearing", "paper"),))
    gifs.main(["--out", str(tmp_path), "--frames", "4", "--size", "32"])
    from PIL import Image

    im = Image.open(tmp_path / "bearing.gif")
    assert im.n_frames >= 4 and im.size == (32, 32) and im.info["loop"] == 0
