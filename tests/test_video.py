"""Recorded episodes, the envs' frames, and the trajectory a run leaves to look at."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import mbplan.tasks  # noqa: F401 - registers mbplan's envs
from mbplan import video
from mbplan.agents import PETS, PETSConfig
from mbplan.agents.pilco import PILCO, PILCOConfig
from mbplan.agents.sac import SAC, SACConfig
from mbplan.mpc import MPC
from mbplan.plan import PlanConfig, run_plan
from mbplan.planners import make_planner
from mbplan.rollout import RolloutCost
from mbplan.tasks import make_task
from mbplan.tasks.base import signals_for

OWN_ENVS = ["mbplan/CartPoleSwingUp-v0", "mbplan/Cart1D-v0", "mbplan/PointObstacle-v0"]


def mp4_frames(path) -> list[np.ndarray]:
    return video.read_mp4(path)


def moving(frames: list[np.ndarray]) -> bool:
    """Whether the frames are not all the same picture."""
    return any(not np.array_equal(frames[0], f) for f in frames[1:])


@pytest.mark.parametrize("env_id", OWN_ENVS)
def test_own_envs_draw_their_state(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert (
        isinstance(first, np.ndarray) and first.ndim == 3 and first.shape[2] == 3 and first.dtype == np.uint8
    )
    for _ in range(5):
        env.step(env.action_space.high)
    assert not np.array_equal(first, env.render()), "the frame does not follow the state"
    plain = gym.make(env_id)
    plain.reset(seed=0)
    assert plain.render() is None  # no render_mode: no frames, as Gymnasium's envs
    with pytest.raises(ValueError, match="render_mode"):
        type(plain.unwrapped)(render_mode="ansi")


def test_plan_video_on_an_own_env_has_a_frame_per_step(tmp_path) -> None:
    cfg = PlanConfig(env="mbplan/CartPoleSwingUp-v0", samples=32, horizon=5, iterations=1, max_steps=12,
                     episodes=2, video=True)  # fmt: skip
    summary = run_plan(cfg, tmp_path / "run", quiet=True)
    assert summary["videos"] == [f"videos/episode-000{i}.{ext}" for i in (0, 1) for ext in ("mp4", "gif")]
    frames = mp4_frames(tmp_path / "run/videos/episode-0001.mp4")
    assert len(frames) == 12 and moving(frames)
    from PIL import Image

    with Image.open(tmp_path / "run/videos/episode-0000.gif") as gif:
        assert gif.n_frames == 12 and gif.width <= video.GIF_WIDTH


def test_plan_video_on_mujoco_renders_headless_and_follows_the_body(tmp_path) -> None:
    cfg = PlanConfig(env="InvertedPendulum-v5", samples=16, horizon=5, max_steps=15, video=True)
    run_plan(cfg, tmp_path / "run", quiet=True)
    frames = mp4_frames(tmp_path / "run/videos/episode-0000.mp4")
    assert len(frames) == 15 and moving(frames)
    assert frames[0].shape[:2] == (480, 480)


def test_the_camera_follows_a_runner() -> None:
    env = video.render_env(lambda **kw: gym.make("HalfCheetah-v5", **kw), print)
    assert env is not None
    env.reset(seed=0)
    first = env.render()
    for _ in range(40):  # push the cheetah forwards: the free camera would keep looking at the start
        env.unwrapped.data.qvel[0] = 4.0
        env.step(np.zeros(6))
    last = env.render()  # the scene update moves a tracking camera
    viewer = env.unwrapped.mujoco_renderer.viewer
    assert env.unwrapped.data.qpos[0] > 3.0
    assert viewer.cam.lookat[0] == pytest.approx(env.unwrapped.data.qpos[0], abs=0.6)
    assert first.shape == last.shape


def test_no_renderer_says_so_in_one_line_and_the_run_finishes(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setattr(video, "_probe", lambda backend: f"no {backend} here")
    video.choose_gl.cache_clear()
    try:
        cfg = PlanConfig(env="InvertedPendulum-v5", samples=16, horizon=5, max_steps=5, video=True)
        summary = run_plan(cfg, tmp_path / "run", quiet=False)
    finally:
        video.choose_gl.cache_clear()
    out = capsys.readouterr().out.splitlines()
    notices = [ln for ln in out if "video off" in ln]
    assert len(notices) == 1 and "egl" in notices[0] and "osmesa" in notices[0], out
    assert summary["env_steps"] == 5 and "videos" not in summary
    assert not (tmp_path / "run/videos").exists()


def test_gif_only_when_pyav_is_missing(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(video, "has_mp4_writer", lambda: False)
    said: list[str] = []
    videos = video.EpisodeVideos(tmp_path, total=1, say=said.append)
    frames = [np.full((8, 10, 3), v, dtype=np.uint8) for v in (0, 100, 200)]
    written = videos.save("one", frames, [1.0, 2.0, 3.0], "label", fps=10)
    assert [p.name for p in written] == ["one.gif"] and len(said) == 1 and "PyAV" in said[0]
    videos.save("two", frames, [1.0, 2.0, 3.0], "label", fps=10)
    assert len(said) == 1  # said once per run, not per clip


def test_annotation_writes_the_running_return() -> None:
    frames = [np.zeros((60, 200, 3), dtype=np.uint8)] * 2
    marked = video.annotate(frames, [1.0, 2.0], "episode 0")
    assert all(m.any() for m in marked) and not np.array_equal(
        marked[0], marked[1]
    )  # "return 1.0", "return 3.0"


def test_which_episodes_are_recorded() -> None:
    v = video.EpisodeVideos("/tmp/unused", total=10, every=4)
    assert [i for i in range(10) if v.wants(i)] == [0, 4, 8, 9]
    assert video.default_every(10) == 3 and video.default_every(1) == 1 and video.default_every(101) == 25
    v = video.EpisodeVideos("/tmp/unused", total=10)
    assert [i for i in range(10) if v.wants(i)] == [0, 3, 6, 9]


def test_pets_records_the_chosen_episodes_and_joins_them(tmp_path) -> None:
    cfg = PETSConfig(env="mbplan/Cart1D-v0", episodes=3, population=16, iterations=1, particles=2,
                     ensemble_size=2, hidden=8, depth=1, epochs=2, horizon=4, max_steps=6,
                     video=True, video_every=2)  # fmt: skip
    PETS(cfg, tmp_path / "run", quiet=True).train()
    folder = tmp_path / "run/videos"
    assert sorted(p.name for p in folder.glob("episode-*.mp4")) == ["episode-0000.mp4", "episode-0002.mp4"]
    assert len(mp4_frames(folder / "learning.mp4")) == 12  # both clips, one after the other
    rows = list(csv.DictReader(open(tmp_path / "run/trajectory.csv")))
    assert len(rows) == 7 and rows[-1]["action[0]"] == ""  # the newest episode: 6 steps + its last state
    stds = [float(r["plan_particle_std"]) for r in rows[:-1]]
    assert all(np.isfinite(stds)) and max(stds) > 0  # two members disagree


def test_sac_films_an_evaluation_without_changing_its_return(tmp_path) -> None:
    base = dict(env="mbplan/Cart1D-v0", total_steps=100, learning_starts=50, batch_size=16, hidden=(8,),
                eval_every=50, eval_episodes=3)  # fmt: skip
    plain = SAC(SACConfig(**base), tmp_path / "plain", quiet=True).train()
    filmed = SAC(SACConfig(**base, video=True, video_every=1), tmp_path / "filmed", quiet=True).train()
    assert filmed["eval_returns"] == plain["eval_returns"]
    clips = sorted((tmp_path / "filmed/videos").glob("eval-*.mp4"))
    assert [p.name for p in clips] == ["eval-00000050.mp4", "eval-00000100.mp4"]
    assert len(mp4_frames(clips[0])) == 50  # the first episode of the evaluation, 50 steps
    assert (tmp_path / "filmed/videos/learning.gif").exists()


def test_pilco_films_its_trials(tmp_path) -> None:
    cfg = PILCOConfig(env="mbplan/CartPoleSwingUp-v0", trials=1, horizon=8, basis_functions=4,
                      opt_iterations=2, gp_iterations=2, video=True)  # fmt: skip
    PILCO(cfg, tmp_path / "run", quiet=True).train()
    clips = sorted((tmp_path / "run/videos").glob("trial-*.mp4"))
    assert [p.name for p in clips] == ["trial-000.mp4", "trial-001.mp4"]
    assert [len(mp4_frames(p)) for p in clips] == [8, 8]


def test_trajectory_csv_holds_every_step(tmp_path) -> None:
    cfg = PlanConfig(
        env="mbplan/PointObstacle-v0", planner="mppi", samples=32, horizon=5, max_steps=7, episodes=2
    )
    summary = run_plan(cfg, tmp_path / "run", quiet=True)
    rows = list(csv.DictReader(open(tmp_path / "run/trajectory.csv")))
    assert len(rows) == 2 * 8
    assert list(rows[0])[:8] == ["episode", "step", "px", "py", "vx", "vy", "action[0]", "action[1]"]
    for ep in (0, 1):
        rewards = [float(r["reward"]) for r in rows if r["episode"] == str(ep) and r["reward"]]
        assert sum(rewards) == summary["episode_returns"][ep]  # every reward, in step order
        ess = [float(r["plan_ess"]) for r in rows if r["episode"] == str(ep) and r["reward"]]
        assert all(1.0 <= e <= 32.0 for e in ess)
    assert json.loads((tmp_path / "run/summary.json").read_text())["trajectory"] == "trajectory.csv"


def test_mpc_trace_is_the_plans_own_figures() -> None:
    task = make_task("mbplan/Cart1D-v0")
    env = task.make_env()
    planner = make_planner("cem", env.action_space, samples=20, iterations=2, seed=0)
    mpc = MPC(RolloutCost(task.dynamics, task.cost), planner, 5, replan_every=2)
    x = np.zeros(2, dtype=np.float32)
    for _ in range(4):
        mpc.act(x)
    trace = mpc.trace()
    best, mean = trace["plan_best_cost"], trace["plan_mean_cost"]
    assert np.isnan(best[[1, 3]]).all() and np.isfinite(best[[0, 2]]).all()  # plans at steps 0 and 2
    assert np.all(best[[0, 2]] <= mean[[0, 2]])
    assert "plan_ess" not in trace  # CEM has no effective sample size
    assert best[2] == mpc.last_result.iterations[-1].best_cost
    mpc.reset()
    assert mpc.trace()["plan_best_cost"].size == 0


@pytest.mark.parametrize(
    ("env_id", "checks"),
    [
        (
            "Hopper-v5",
            {"forward velocity": ("qvel", 0), "torso height": ("qpos", 1), "torso angle": ("qpos", 2)},
        ),
        ("HalfCheetah-v5", {"forward velocity": ("qvel", 0), "torso angle": ("qpos", 2)}),
        ("InvertedPendulum-v5", {"pole angle": ("qpos", 1), "cart position": ("qpos", 0)}),
    ],
)
def test_locomotion_signals_read_the_physics_they_name(env_id: str, checks: dict) -> None:
    task = make_task(env_id)
    env = task.make_env()
    obs, _ = env.reset(seed=1)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
    data = env.unwrapped.data
    sigs = {s.name: s for s in signals_for(task, obs.shape[0])}
    assert len(sigs) <= 3 and all(s.unit for s in sigs.values())
    for name, (field, i) in checks.items():
        value = sigs[name].values(obs[None])[0]
        assert value == pytest.approx(getattr(data, field)[i], abs=1e-6), name


def test_pendulum_angle_signal_is_the_angle() -> None:
    task = make_task("Pendulum-v1")
    th = np.array([0.3, -2.0, 3.0])
    obs = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)
    np.testing.assert_allclose(task.signals[0].values(obs), th, atol=1e-12)


def test_a_task_without_signals_draws_its_first_entries() -> None:
    sigs = signals_for(None, 17)
    assert [s.name for s in sigs] == ["obs[0]", "obs[1]", "obs[2]", "obs[3]"]


def test_particle_spread_of_the_cheapest_sequence() -> None:
    from mbplan.models import DynamicsModel, ProbabilisticEnsemble
    from mbplan.rollout import TrajectorySampler

    task = make_task("mbplan/Cart1D-v0")
    ens = ProbabilisticEnsemble(3, 2, 3, 8, 1, seed=0)
    model = DynamicsModel(ens, 2, 1)
    actions = torch.rand(6, 4, 1, generator=torch.Generator().manual_seed(0)) * 2 - 1
    state = torch.zeros(2)
    for propagation, positive in (("tsinf", True), ("mean", False)):
        sampler = TrajectorySampler(model, task.cost, num_particles=6, propagation=propagation, seed=3)
        assert np.isnan(sampler.last_particle_std)
        twin = TrajectorySampler(model, task.cost, num_particles=6, propagation=propagation, seed=3)
        costs = sampler(state, actions)
        pc = twin.particle_costs(state, actions)  # the same draws: the same generator state
        expected = float(pc[costs.argmin()].std(unbiased=False)) if pc.shape[1] > 1 else 0.0
        assert sampler.last_particle_std == pytest.approx(expected)
        assert (sampler.last_particle_std > 0) is positive


def test_choose_gl_keeps_a_users_working_backend(monkeypatch) -> None:
    assert "not one of" in (video._probe("bogus") or "")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(video, "_probe", lambda backend: None if backend == "egl" else "no")
    video.choose_gl.cache_clear()
    try:
        assert video.choose_gl() == ("egl", "")
    finally:
        video.choose_gl.cache_clear()


def test_vmpc_films_the_first_episode_of_an_evaluation_played_over_vector_envs(tmp_path) -> None:
    from mbplan.agents import ValueMPC, ValueMPCConfig

    base = dict(env="mbplan/Cart1D-v0", model="ensemble", total_steps=20, learning_starts=10, eval_every=20,
                batch_size=8, hidden=(8,), samples=8, iterations=1, horizon=3, proposals=2, model_every=10,
                ensemble_size=2, model_hidden=8, model_depth=1, model_epochs=2, particles=2, max_steps=12,
                eval_episodes=3, eval_num_envs=2)  # fmt: skip
    plain = ValueMPC(ValueMPCConfig(**base), tmp_path / "plain", quiet=True).train()
    filmed_config = ValueMPCConfig(**base, video=True, video_every=1)
    filmed = ValueMPC(filmed_config, tmp_path / "filmed", quiet=True).train()
    assert filmed["eval_returns"] == plain["eval_returns"]
    clips = sorted((tmp_path / "filmed/videos").glob("eval-*.mp4"))
    assert [p.name for p in clips] == ["eval-00000020.mp4"]
    assert len(mp4_frames(clips[0])) == 12  # the evaluation's first episode, every step
