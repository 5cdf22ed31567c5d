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


def test_states_round_trip_as_data_and_checkpoints_of_earlier_versions_still_load(tmp_path):
    import numpy as np
    import torch

    from mbplan.runs import load_state, save_state

    g = torch.Generator().manual_seed(3)
    state = {
        "obs": np.arange(5, dtype=np.float32),
        "qpos": ("mujoco", np.linspace(0, 1, 4), np.zeros(3), 7),
        "rng": np.random.default_rng(1).bit_generator.state,
        "gen": g.get_state(),
        "scalar": np.float64(2.5),
        "rows": [(1000, 3.5)],
    }
    save_state(state, tmp_path / "new.pt")
    back = load_state(tmp_path / "new.pt")
    assert back["obs"].dtype == np.float32 and np.array_equal(back["obs"], state["obs"])
    assert back["qpos"][0] == "mujoco" and np.array_equal(back["qpos"][1], state["qpos"][1])
    assert back["rng"] == state["rng"] and torch.equal(back["gen"], state["gen"]) and back["scalar"] == 2.5
    assert back["rows"] == [(1000, 3.5)]
    # written as mbplan wrote checkpoints before save_state: numpy arrays pickled as such
    torch.save(state, tmp_path / "old.pt")
    old = load_state(tmp_path / "old.pt")
    assert np.array_equal(old["obs"], state["obs"]) and old["scalar"] == 2.5


def test_trimming_progress_on_resume_is_atomic(tmp_path, monkeypatch):
    # a kill while progress.csv is rewritten lost every row (found by benchmarks/fault_soak.py)
    import os

    import pytest

    from mbplan.runs import RunDir

    run = RunDir(tmp_path / "r")
    for i in range(3):
        run.append_progress({"episode": i, "ret": float(i)})
    before = (tmp_path / "r" / "progress.csv").read_text()

    def killed(*args):
        raise KeyboardInterrupt("killed before the swap")

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        RunDir(tmp_path / "r").resume_progress(2)
    assert (tmp_path / "r" / "progress.csv").read_text() == before
    monkeypatch.undo()
    again = RunDir(tmp_path / "r")
    again.resume_progress(2)
    again.append_progress({"episode": 2, "ret": 5.0})
    rows = (tmp_path / "r" / "progress.csv").read_text().splitlines()
    assert rows == ["episode,ret", "0,0.0", "1,1.0", "2,5.0"]
