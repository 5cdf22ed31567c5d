from mbplan.runs import changed_settings


def test_changed_settings_names_every_difference_and_fills_settings_added_later():
    saved = {"lr": 1e-3, "steps": 100, "hidden": (200, 200)}
    assert changed_settings(saved, dict(saved)) == []
    assert changed_settings(saved, {**saved, "lr": 3e-4, "steps": 500}, free=("steps",)) == ["lr"]
    # a setting the checkpoint predates: compared as the value its code had then
    newer = {**saved, "stop_on": "nll"}
    assert changed_settings(saved, newer, legacy={"stop_on": "nll"}) == []
    assert changed_settings(saved, {**saved, "stop_on": "mse"}, legacy={"stop_on": "nll"}) == ["stop_on"]
    assert changed_settings(saved, newer) == ["stop_on"]  # no legacy value: a change
    assert changed_settings({**saved, "gone": 1}, dict(saved)) == ["gone"]
