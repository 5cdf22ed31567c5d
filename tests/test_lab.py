"""``mbplan lab``: the widgets and labs as live pages, checked in a real headless Chromium.

The browser tests start ``mbplan lab`` as a user does, load every page, and move each
page's slider with the keyboard as a person would; the plotted data must change, within
the issue's 0.5 s budget, with no console error. ``.ci/run`` installs Debian's chromium
and chromium-driver; where either (or bokeh, selenium) is missing they skip, saying why.
"""

from __future__ import annotations

import numpy as np
import pytest

from mbplan.demos import compute
from mbplan.demos.labs import PENCIL_SAMPLES, lab_cem_pencil, pencil_draws, shooting_trial
from tests import lab_browser as lb

BUDGET_S = 0.5

# ----------------------------------------------------------------- the computations


def test_obstacle_refits_keep_every_round_and_the_library_refuses_more_elites_than_samples():
    refits = compute.obstacle_refits(100, 10, iterations=3, horizon=12, seed=0)
    assert len(refits) == 3
    for r in refits:
        assert r.paths.shape == (100, 13, 2) and r.mean_path.shape == (13, 2)
        # the elites are the cheapest, in order
        assert np.array_equal(np.sort(r.costs)[:10], r.costs[r.elites])
    assert refits[-1].costs.min() < refits[0].costs.min()
    with pytest.raises(ValueError, match="num_elites must be in"):
        compute.obstacle_refits(50, 200)


def test_cem_iterations_refit_to_their_elites_and_tighten_toward_the_goal():
    its = compute.cem_iterations(0.1, 100, iterations=5, seed=0)
    assert len(its) == 6 and len(its[0].elites) == 10 and its[-1].samples.shape == (0, 2)
    for a, b in zip(its[:-1], its[1:], strict=True):
        e = a.samples[a.elites]
        np.testing.assert_allclose(b.mean, e.mean(axis=0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b.std, np.maximum(e.std(axis=0), 1e-3), rtol=1e-4, atol=1e-6)
    assert np.linalg.norm(its[-1].mean - np.array(compute.CEM_GOAL)) < 0.5  # from 3.2 away
    assert its[-1].std.max() < its[0].std.max() / 5
    # half the samples as elites barely tightens the cloud
    wide = compute.cem_iterations(0.5, 100, iterations=5, seed=0)
    assert wide[-1].std.max() > its[-1].std.max() * 3


def test_mppi_vote_goes_from_the_cheapest_sample_to_the_plain_mean_as_the_temperature_rises():
    u, costs = compute.mppi_samples(40, seed=0)
    cold, hot = compute.mppi_vote(u, costs, 0.01), compute.mppi_vote(u, costs, 1e4)
    assert abs(cold.weighted_mean - float(u[int(costs.argmin())])) < 1e-3 and cold.ess < 1.5
    assert abs(hot.weighted_mean - hot.plain_mean) < 0.01 and hot.ess > 39
    with pytest.raises(ValueError):
        compute.mppi_vote(u, costs, 0.0)


def test_the_ensemble_choice_uses_the_first_members_and_refuses_bad_settings():
    rng = np.random.default_rng(0)
    grid = np.linspace(-3, 4, 50)
    members = rng.normal(size=(4, 50))
    fit = compute.EnsembleFit(np.zeros(3), np.zeros(3), grid, np.sin(grid), members, np.full((4, 50), 0.1))
    c = compute.ensemble_choice(fit, 0.0, members=3)
    np.testing.assert_allclose(c.mean, members[:3].mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(c.std, members[:3].std(axis=0), rtol=1e-5)
    assert c.pick_mean == c.pick_penalised == grid[np.argmax(c.mean)]
    assert c.pick_single == grid[np.argmax(np.sin(grid))]
    big = compute.ensemble_choice(fit, 100.0, members=3)
    assert big.pick_penalised == grid[np.argmax(c.mean - 100 * c.std)]
    with pytest.raises(ValueError, match="members must be in"):
        compute.ensemble_choice(fit, 1.0, members=5)
    with pytest.raises(ValueError, match="beta must be"):
        compute.ensemble_choice(fit, -1.0)
    with pytest.raises(ValueError, match="the data must end"):
        compute.ensemble_fit(-3.0)


def test_the_pencil_lab_takes_other_samples_and_elites_and_a_shooting_decision_keeps_its_darts():
    r = lab_cem_pencil()
    assert r.mean_after == 2.5 and abs(r.var_after - 2 / 3) < 1e-12
    r2 = lab_cem_pencil(num_elites=2)  # 2.5 and 3.5, both cost 0.25
    assert r2.mean_after == 3.0 and r2.var_after == 0.25
    with pytest.raises(ValueError, match="num_elites"):
        lab_cem_pencil(num_elites=7)
    draws = pencil_draws(6, seed=1)
    assert len(draws) == 6 and draws != PENCIL_SAMPLES and draws == pencil_draws(6, seed=1)
    t = shooting_trial(20, seed=3)
    assert t.actions.shape == (20,) and t.outcomes.shape == (20,)
    assert t.actions[t.chosen] == pytest.approx(t.action)  # the argmin is what is executed
    assert np.argmin(np.abs(t.outcomes - 2.0)) == t.chosen


def test_lab_command_errors_are_one_line(monkeypatch, capsys):
    import builtins

    from mbplan.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["lab", "--port", "70000", "--no-browser"])
    assert exc.value.code == 2 and "a port is in [0, 65535], got 70000" in capsys.readouterr().err
    real_import = builtins.__import__

    def no_bokeh(name, *args, **kwargs):
        if name.startswith("bokeh"):
            raise ImportError("No module named 'bokeh'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_bokeh)
    with pytest.raises(SystemExit) as exc:
        main(["lab", "--no-browser"])
    assert exc.value.code == 2
    assert "mbplan lab needs Bokeh: pip install 'mbplan[lab]'" in capsys.readouterr().err


# ------------------------------------------------------------------- in the browser
#: Per page: which slider the test moves (its place on the page) and the data source it must change.
MOVES = {
    "obstacle": (0, "paths"),
    "mpc": (0, "trajectories"),
    "cem": (0, "elites"),
    "mppi": (0, "weights"),
    "ensemble": (0, "predictions"),
    "lab-shooting": (0, "darts"),
    "lab-cem-pencil": (0, "elites"),
    "lab-disagreement": (0, "data"),
}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    why = lb.missing()
    if why:
        pytest.skip(why)
    with lb.lab_server(tmp_path_factory.mktemp("lab-cache")) as url, lb.chromium() as driver:
        yield url, driver


@pytest.mark.slow
def test_every_page_loads_without_console_errors_and_moving_its_slider_redraws_within_budget(lab, alone):
    from selenium.webdriver.common.keys import Keys

    from mbplan.lab import page_names

    url, driver = lab
    assert sorted(page_names()) == sorted(MOVES)
    driver.get(url)
    links = lb.wait_for(lambda: lb.js_model(driver, "index", "m.text"), 30, "the index")
    for name in MOVES:
        assert f'href="/{name}"' in links
    # the ensemble page's models train in a background process when the server first
    # starts (kept on disk after); the budget is for a learner's moves, timed after it
    lb.open_page(driver, url + "ensemble")
    lb.wait_for(lambda: "trained for 11 of 11" in (lb.js_model(driver, "training", "m.text") or ""),
                240, "the ensemble fits")  # fmt: skip
    timings = {}
    with alone():  # no other test computes while the pages are timed
        for name, (slider, source) in MOVES.items():
            lb.open_page(driver, url + name)
            before = lb.source_data(driver, source)
            assert before not in ("None", "{}")
            handle = lb.slider_handles(driver)[slider]
            pressed = lb.arm_change_clock(driver, source)  # the page's clock, ms
            handle.send_keys(Keys.ARROW_RIGHT)
            # timed on the page's clock, so a slow poll loses no precision and leaves the CPU to the server
            changed = lb.wait_for(
                lambda: lb.changed_at(driver), 5, f"{name}: {source} unchanged", interval=0.1
            )
            timings[name] = (changed - pressed) / 1000.0
            assert lb.source_data(driver, source) != before, f"{name}: {source} changed to the same data"
            assert lb.severe_logs(driver) == [], name
            assert lb.js_model(driver, "error", "m.text") == "", name
    rounded = {k: round(v, 3) for k, v in timings.items()}
    print("seconds from the key press to the changed data (the page's clock):", rounded)
    slow = {k: round(v, 3) for k, v in timings.items() if v > BUDGET_S}
    assert not slow, f"over the {BUDGET_S} s budget: {slow} (all: {timings})"


@pytest.mark.slow
def test_buttons_step_the_planner_and_a_refused_setting_shows_the_library_error_without_killing_the_server(
    lab,
):
    from selenium.webdriver.common.keys import Keys

    url, driver = lab
    status = lb.open_page(driver, url + "obstacle")
    assert status.startswith("round 1 of 6")
    before = lb.source_data(driver, "paths")
    pressed = lb.arm_change_clock(driver, "paths")
    lb.click(driver, "Refit one round")
    changed = lb.wait_for(lambda: lb.changed_at(driver), 5, "a refit changes the paths", interval=0.1)
    assert (changed - pressed) / 1000.0 < BUDGET_S
    assert lb.source_data(driver, "paths") != before
    assert lb.js_model(driver, "status", "m.text").startswith("round 2 of 6")
    lb.click(driver, "Run to convergence")  # plays the remaining rounds, one every 0.6 s, and stops
    lb.wait_for(lambda: lb.js_model(driver, "status", "m.text").startswith("round 6 of 6"), 10, "round 6")
    lb.click(driver, "Back to the first round")
    lb.wait_for(lambda: lb.js_model(driver, "status", "m.text").startswith("round 1 of 6"), 5, "round 1")
    # fewer samples than elites: CEM refuses, and the page shows its words
    lb.press(driver, 0, Keys.HOME)  # N = 50
    lb.wait_for(lambda: "N = 50," in lb.js_model(driver, "status", "m.text"), 5, "N = 50")
    lb.press(driver, 1, Keys.END)  # K = 200
    error = lb.wait_for(lambda: lb.js_model(driver, "error", "m.text"), 5, "an error line")
    assert "num_elites must be in [1, num_samples=50], got 200" in error
    assert lb.severe_logs(driver) == []
    # the server lives on: the page still answers, and another page loads
    lb.press(driver, 1, Keys.HOME)  # K = 5
    lb.wait_for(lambda: lb.js_model(driver, "error", "m.text") == "", 5, "the error clears")
    assert lb.open_page(driver, url + "mppi").startswith("λ = 1")


@pytest.mark.slow
def test_the_pencil_lab_shows_the_lectures_numbers(lab):
    from selenium.webdriver.common.keys import Keys

    url, driver = lab
    status = lb.open_page(driver, url + "lab-cem-pencil")
    assert "μ = 2.5 (from 0), σ² = 0.6667 (= 2/3) (from 4)" in status
    table = lb.js_model(driver, "table", "m.text")
    for u, c in ((-1, 16), (0.5, 6.25), (1.5, 2.25), (2.5, 0.25), (3.5, 0.25), (4.5, 2.25)):
        assert f"<td>{u:g}</td><td>{c:g}</td>" in table
    assert table.count("elite") == 3
    lb.press(driver, 0, Keys.ARROW_LEFT)  # K = 2: the two samples at cost 0.25
    lb.wait_for(lambda: "μ = 3 (from 0), σ² = 0.2500" in lb.js_model(driver, "status", "m.text"), 5, "K = 2")
