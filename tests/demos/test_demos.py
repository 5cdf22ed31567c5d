"""Every demo draws real pictures from the real code, and the CLI reaches them."""

import pytest
from PIL import Image

from mbplan.cli import main
from mbplan.demos import DEMOS, run_demo


@pytest.mark.parametrize("name", ["cem", "mppi-temperature", "lab-cem-pencil", "lab-disagreement"])
def test_fast_demos_write_pictures(name, tmp_path):
    (demo,) = run_demo(name, tmp_path)
    assert demo.name == name and len(demo.explanation) > 100
    assert demo.paths  # a demo that drew nothing fails here
    for path in demo.paths:
        assert_drawn(path)


def assert_drawn(path):
    """The picture holds a drawing: many colours, and ink on a good part of it (a blank
    or axes-only figure has a handful of colours and is nearly all white)."""
    import numpy as np

    with Image.open(path) as im:
        assert im.size[0] > 400 and im.size[1] > 250
        pixels = np.asarray(im.convert("RGB"), dtype=np.int16)
    colours = len(np.unique(pixels.reshape(-1, 3), axis=0))
    ink = float((np.abs(pixels - 255).sum(axis=2) > 60).mean())
    assert colours > 200 and ink > 0.03, (path.name, colours, ink)


def test_a_blank_figure_fails_the_drawn_check(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.set_title("empty")
    fig.savefig(tmp_path / "blank.png")
    plt.close(fig)
    with pytest.raises(AssertionError):
        assert_drawn(tmp_path / "blank.png")


@pytest.mark.slow
def test_obstacle_demo_writes_panels_and_a_gif(tmp_path):
    (demo,) = run_demo("obstacle", tmp_path, iterations=3)
    gif = [p for p in demo.paths if p.suffix == ".gif"][0]
    with Image.open(gif) as im:
        assert im.n_frames == 3


def test_demo_cli_and_errors(tmp_path, capsys):
    assert main(["demo", "lab-cem-pencil", "--out", str(tmp_path)]) == 0
    # the numbers the lab computes from its samples and elites, not the fixed text around them
    assert "Their mean is 2.5 and their population variance 0.6667" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--push belongs"):
        main(["demo", "cem", "--push", "1.0", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown demo"):
        run_demo("nope", tmp_path)
    assert set(DEMOS) >= {"obstacle", "mpc-vs-open-loop", "cem", "mppi-temperature", "ensemble"}


@pytest.mark.slow
def test_demo_all_draws_every_widget_and_lab(tmp_path, capsys):
    # the README's `mbplan demo all`: every demo, each picture a real drawing
    assert main(["demo", "all", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"{len(DEMOS)} demo(s) drawn" in out
    for name in DEMOS:
        assert f"== {name}: " in out
    pictures = sorted(tmp_path.glob("*.png"))
    assert len(pictures) >= len(DEMOS)
    for path in pictures:
        assert_drawn(path)
