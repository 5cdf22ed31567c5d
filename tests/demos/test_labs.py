import pytest

from mbplan.demos.labs import SHOOTING_NOISE, lab_cem_pencil, lab_ensemble_disagreement, lab_random_shooting


def test_best_of_n_beats_guess_once_and_the_gap_grows_with_n():
    res = lab_random_shooting(sample_counts=(1, 5, 50), trials=300, seed=0)
    gap = {n: res[n]["guess"] - res[n]["shooting"] for n in res}
    # N = 1 is a single random guess too: no systematic gap.
    assert abs(gap[1]) < 0.2 * res[1]["guess"]
    assert res[5]["shooting"] < 0.3 * res[5]["guess"]
    assert gap[1] < gap[5] < gap[50]
    # ... but no planner gets under the system's own noise.
    assert res[50]["shooting"] > SHOOTING_NOISE**2


def test_one_cem_refit_by_hand():
    r = lab_cem_pencil()
    assert r.elites.tolist() == [2.5, 3.5, 1.5]
    assert (r.mean_before, r.var_before) == (0.0, 4.0)
    assert r.mean_after == pytest.approx(2.5)
    assert r.var_after == pytest.approx(2.0 / 3.0)


def test_ensemble_disagreement_grows_as_you_leave_the_data():
    d = lab_ensemble_disagreement(distances=(0.0, 1.0, 2.0, 4.0, 8.0))
    values = [d[k] for k in sorted(d)]
    assert all(b > a for a, b in zip(values, values[1:], strict=False))
    assert d[8.0] > 10 * d[0.0]
