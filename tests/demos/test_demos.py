"""Every demo draws real pictures from the real code, and the CLI reaches them."""

import pytest
from PIL import Image

from mbplan.cli import main
from mbplan.demos import DEMOS, run_demo


@pytest.mark.parametrize("name", ["cem", "mppi-temperature", "lab-cem-pencil", "lab-disagreement"])
def test_fast_demos_write_pictures(name, tmp_path):
    (demo,) = run_demo(name, tmp_path)
    assert demo.name == name and len(demo.explanation) > 100
    for path in demo.paths:
        with Image.open(path) as im:
            assert im.size[0] > 400 and im.size[1] > 250


@pytest.mark.slow
def test_obstacle_demo_writes_panels_and_a_gif(tmp_path):
    (demo,) = run_demo("obstacle", tmp_path, iterations=3)
    gif = [p for p in demo.paths if p.suffix == ".gif"][0]
    with Image.open(gif) as im:
        assert im.n_frames == 3


def test_demo_cli_and_errors(tmp_path, capsys):
    assert main(["demo", "lab-cem-pencil", "--out", str(tmp_path)]) == 0
    assert "2/3" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--push belongs"):
        main(["demo", "cem", "--push", "1.0", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown demo"):
        run_demo("nope", tmp_path)
    assert set(DEMOS) >= {"obstacle", "mpc-vs-open-loop", "cem", "mppi-temperature", "ensemble"}
