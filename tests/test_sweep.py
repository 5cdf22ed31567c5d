"""Sweeps: runs over seeds x settings, resumed after a kill, failures reported, reports drawn."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from mbplan.cli import UsageError, main
from mbplan.sweep import SweepError, bootstrap_ci, grid, iqm, parse_sets, split_cores

PLAN = ["plan", "--env", "mbplan/Cart1D-v0", "--samples", "30", "--horizon", "4", "--max-steps", "6"]
SAC = ["train", "sac", "--env", "Pendulum-v1", "--steps", "300", "--learning-starts", "50", "--batch-size",
       "16", "--hidden", "16", "--eval-every", "100", "--eval-episodes", "1",
       "--max-steps", "50"]  # fmt: skip


def test_the_grid_is_every_setting_with_every_seed(tmp_path):
    sets = parse_sets(["horizon=15,25", "--planner=cem,icem"])
    assert sets == [("horizon", ["15", "25"]), ("planner", ["cem", "icem"])]
    runs = grid(tmp_path, [0, 1], sets)
    assert len(runs) == 8 and len({r.path for r in runs}) == 8
    assert runs[0].label == "horizon=15,planner=cem" and runs[0].path.name == "seed=0"
    assert runs[0].argv(["plan"])[-7:] == [
        "--planner",
        "cem",
        "--seed",
        "0",
        "--out",
        str(runs[0].path),
        "--quiet",
    ]
    switches = grid(tmp_path, [0], parse_sets(["compile=true,false"]))
    assert [r.argv(["plan"])[1] for r in switches] == ["--compile", "--no-compile"]  # a switch takes no value
    for bad, message in [
        ("horizon", "needs NAME=V1"),
        ("horizon=", "needs NAME=V1"),
        ("seed=1,2", "--seeds"),
    ]:
        with pytest.raises(SweepError, match=message):
            parse_sets([bad])
    with pytest.raises(SweepError, match="twice"):
        parse_sets(["horizon=1", "horizon=2"])


def test_workers_times_threads_never_exceed_the_cores():
    assert split_cores(None, None, cores=2) == (2, 1)
    assert split_cores(1, None, cores=2) == (1, 2)
    assert split_cores(None, 2, cores=2) == (1, 2)
    with pytest.raises(SweepError, match="slow each other down"):
        split_cores(2, 2, cores=2)


def test_bootstrap_band_and_iqm():
    v = [1.0, 2.0, 3.0, 4.0, 100.0]
    import numpy as np

    lo, hi = bootstrap_ci(np.array(v))
    assert lo < np.mean(v) < hi
    assert iqm(np.array(v)) == pytest.approx(3.0)  # the outlier is trimmed
    assert bootstrap_ci(np.array([5.0])) == (5.0, 5.0)


def _rows(out):
    return list(csv.DictReader((out / "sweep.csv").open()))


def test_a_local_sweep_writes_each_run_and_the_report_and_skips_finished_runs(tmp_path, capsys):
    out = tmp_path / "sw"
    argv = ["sweep", "--out", str(out), "--seeds", "0", "1", "--set", "planner=cem,mppi", "--", *PLAN]
    assert main(argv) == 0
    rows = _rows(out)
    assert sorted((r["setting"], r["seed"]) for r in rows) == [
        ("planner=cem", "0"), ("planner=cem", "1"), ("planner=mppi", "0"), ("planner=mppi", "1")]  # fmt: skip
    assert all(r["status"] == "finished" and float(r["env_steps"]) == 6 for r in rows)
    assert {r["planner"] for r in rows} == {"cem", "mppi"}  # a column per swept setting
    config = json.loads((out / "runs" / "planner=mppi" / "seed=1" / "config.json").read_text())
    assert config["planner"] == "mppi" and config["seed"] == 1 and config["samples"] == 30
    assert "| planner=cem | 2 |" in (out / "sweep.md").read_text()
    assert (out / "curves.png").stat().st_size > 5_000
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/summary.json")}
    capsys.readouterr()
    assert main(argv) == 0  # again: nothing recomputed
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/summary.json")} == stamps
    assert capsys.readouterr().err.count(": skipped") == 4
    (out / "sweep.md").unlink()
    main(["sweep", "--out", str(out), "--report"])
    assert (out / "sweep.md").exists()


def test_a_sweep_plays_its_runs_over_vector_envs_where_the_command_asks(tmp_path):
    """A sweep is its commands: ``--num-envs`` swept like any setting, each run's episodes
    many at a time, the report as for any run."""
    out = tmp_path / "sw"
    argv = ["sweep", "--out", str(out), "--quiet", "--set", "num-envs=1,3", "--", *PLAN, "--episodes", "3"]
    assert main(argv) == 0
    rows = {r["setting"]: r for r in _rows(out)}
    assert set(rows) == {"num_envs=1", "num_envs=3"} and all(r["status"] == "finished" for r in rows.values())
    for setting, b in (("num_envs=1", 1), ("num_envs=3", 3)):
        summary = json.loads((out / "runs" / setting / "seed=0" / "summary.json").read_text())
        assert summary["num_envs"] == b and len(summary["episode_returns"]) == 3


def test_a_failing_run_is_reported_and_the_others_finish(tmp_path):
    out = tmp_path / "sw"
    code = main(
        ["sweep", "--out", str(out), "--set", "samples=0,20", "--quiet", "--", *PLAN[:-4], "--max-steps", "3"]
    )
    assert code == 1
    rows = {r["setting"]: r for r in _rows(out)}
    assert rows["samples=20"]["status"] == "finished"
    assert rows["samples=0"]["status"] == "failed: error: samples must be an integer >= 1, got 0"
    assert "0 (1 failed)" in (out / "sweep.md").read_text()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--", "plan", "--env", "Pendulum-v1", "--out", "x"], "takes no --out"),
        (["--", "demo", "all"], "must be `plan"),
        (["--set", "nosuch=1,2", "--", *PLAN], "nosuch=1: unrecognized arguments: --nosuch 1"),
        (["--workers", "2", "--threads", "2", "--", *PLAN], "slow each other down"),
        (["--seeds", "1", "1", "--", *PLAN], "distinct"),
    ],
)
def test_a_bad_sweep_is_refused_in_one_line_before_any_run(argv, message, tmp_path):
    if "--workers" in argv and (os.cpu_count() or 1) >= 4:
        pytest.skip("needs a machine with fewer than 4 cores")
    with pytest.raises(UsageError, match=message):
        main(["sweep", "--out", str(tmp_path / "sw"), *argv])
    assert not (tmp_path / "sw" / "runs").exists()


def _wait_for(predicate, timeout=120.0):
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.2)


def test_a_killed_sweep_started_again_skips_finished_runs_and_resumes_the_rest(tmp_path):
    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "mbplan.cli", "sweep", "--out", str(out), "--seeds", "0", "1", "--workers",
            "1", "--threads", "1", "--quiet", "--", *SAC]  # fmt: skip
    first, second = out / "runs" / "default" / "seed=0", out / "runs" / "default" / "seed=1"
    # seed 1 uninterrupted, as the reference, beside the sweep (one thread each, one core each)
    ref = tmp_path / "ref"
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1"}  # as the sweep's runs: the same arithmetic
    cmd = [sys.executable, "-m", "mbplan.cli", *SAC, "--seed", "1", "--out", str(ref), "--quiet"]
    reference = subprocess.Popen(cmd, env=one_thread)
    proc = subprocess.Popen(argv)
    try:  # kill the sweep once seed 0 is done and seed 1 has its first checkpoint
        _wait_for(lambda: (first / "summary.json").exists() and (second / "checkpoint").exists())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    _wait_for(lambda: not (second / "checkpoint.tmp").exists(), 30)  # the orphan checkpoints and stops
    time.sleep(2)
    assert not (second / "summary.json").exists()
    stamp = (first / "summary.json").stat().st_mtime_ns
    assert subprocess.run(argv).returncode == 0
    assert (first / "summary.json").stat().st_mtime_ns == stamp  # not recomputed
    # seed 1 resumed from its checkpoint: the rows and transitions of an uninterrupted run
    assert reference.wait(timeout=600) == 0
    got = json.loads((second / "summary.json").read_text())
    want = json.loads((ref / "summary.json").read_text())
    assert got["eval_returns"] == want["eval_returns"] and got["env_steps"] == want["env_steps"] == 300
    assert len(list(csv.DictReader((second / "progress.csv").open()))) == 3
    assert [r["seed"] for r in _rows(out)] == ["0", "1"]


@pytest.fixture(scope="module")
def ray_instance():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_the_ray_backend_runs_a_sweep_on_a_real_local_instance(ray_instance, tmp_path):
    out = tmp_path / "sw"
    argv = ["sweep", "--out", str(out), "--backend", "ray", "--seeds", "0", "1", "--set", "planner=cem,mppi",
            "--quiet", "--", *PLAN]  # fmt: skip
    assert main(argv) == 0
    rows = _rows(out)
    assert len(rows) == 4 and all(r["status"] == "finished" and float(r["env_steps"]) == 6 for r in rows)
    local = tmp_path / "local"
    main(
        [
            "sweep",
            "--out",
            str(local),
            "--seeds",
            "0",
            "1",
            "--set",
            "planner=cem,mppi",
            "--quiet",
            "--",
            *PLAN,
        ]
    )
    by_run = {(r["setting"], r["seed"]): r["final_return"] for r in _rows(local)}
    assert {(r["setting"], r["seed"]): r["final_return"] for r in rows} == by_run  # the same runs
    with pytest.raises(UsageError, match="--workers is the local backend's"):
        main(["sweep", "--out", str(tmp_path / "x"), "--backend", "ray", "--workers", "2", "--", *PLAN])


def _child_of_run(run_dir, resumed=False):
    """The pid of the mbplan process writing ``run_dir`` (None when there is none)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = open(f"/proc/{entry}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"mbplan.cli" in cmd and str(run_dir).encode() in cmd and (not resumed or b"--resume" in cmd):
            return int(entry)
    return None


def test_on_ray_a_lost_worker_is_retried_and_its_run_resumes_from_its_checkpoint(ray_instance, tmp_path):
    import threading

    out = tmp_path / "sw"
    run_dir = out / "runs" / "default" / "seed=1"
    result = {}
    argv = ["sweep", "--out", str(out), "--backend", "ray", "--seeds", "1", "--quiet", "--", *SAC]
    sweep = threading.Thread(target=lambda: result.setdefault("code", main(argv)))
    sweep.start()
    _wait_for(lambda: (run_dir / "checkpoint").exists() and _child_of_run(run_dir) is not None)
    child = _child_of_run(run_dir)
    worker = int(
        open(f"/proc/{child}/stat").read().rsplit(")", 1)[1].split()[1]
    )  # its parent: the Ray worker
    os.kill(worker, signal.SIGKILL)
    sweep.join(timeout=300)
    assert result["code"] == 0
    ref = tmp_path / "ref"
    one_thread = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mbplan.cli", *SAC, "--seed", "1", "--out", str(ref), "--quiet"]
    assert subprocess.run(cmd, env=one_thread).returncode == 0
    got = json.loads((run_dir / "summary.json").read_text())
    want = json.loads((ref / "summary.json").read_text())
    assert got["eval_returns"] == want["eval_returns"] and got["env_steps"] == 300
    assert len(list(csv.DictReader((run_dir / "progress.csv").open()))) == 3  # no row twice
