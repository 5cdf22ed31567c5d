"""Each task's batched torch functions agree with its Gymnasium env."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import mbplan  # noqa: F401 - registers the envs
from mbplan.tasks import TASKS, make_task

OWN_ENVS = ["mbplan/CartPoleSwingUp-v0", "mbplan/PointObstacle-v0", "mbplan/Cart1D-v0"]


@pytest.mark.parametrize("env_id", OWN_ENVS)
def test_check_env_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec is not None and env.spec.max_episode_steps is not None


@pytest.mark.parametrize("env_id", sorted(k for k in TASKS if make_task(k).has_dynamics))
def test_batched_model_and_cost_match_the_env(env_id):
    kwargs = {"push": 0.0} if env_id == "mbplan/Cart1D-v0" else {}
    task = make_task(env_id, **kwargs)
    env = task.make_env()
    env.action_space.seed(0)
    rng = np.random.default_rng(0)
    obs_batch, act_batch, next_batch, rew_batch = [], [], [], []
    obs, _ = env.reset(seed=0)
    for _ in range(300):
        a = env.action_space.sample()
        nxt, r, term, trunc, _ = env.step(a)
        obs_batch.append(obs)
        act_batch.append(a)
        next_batch.append(nxt)
        rew_batch.append(r)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    x = torch.as_tensor(np.array(obs_batch))
    u = torch.as_tensor(np.array(act_batch))
    pred = task.dynamics(x, u)  # float32, batched
    assert pred.dtype == torch.float32 and pred.shape == x.shape
    np.testing.assert_allclose(pred.numpy(), np.array(next_batch), rtol=1e-4, atol=1e-4)
    cost = task.cost(x, u, torch.as_tensor(np.array(next_batch)))
    np.testing.assert_allclose(-cost.numpy(), np.array(rew_batch), rtol=1e-4, atol=1e-4)
    assert not task.terminated(pred).any()


def test_pendulum_matches_gymnasium_from_exact_states():
    """From float64 states set by hand (not float32 observations), to 1e-6."""
    task = make_task("Pendulum-v1")
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(50):
        th, thdot, u = rng.uniform(-np.pi, np.pi), rng.uniform(-8, 8), rng.uniform(-2, 2)
        env.state = np.array([th, thdot])
        nxt, r, *_ = env.step(np.array([u]))
        x = torch.tensor([[np.cos(th), np.sin(th), thdot]], dtype=torch.float64)
        a = torch.tensor([[u]], dtype=torch.float64)
        np.testing.assert_allclose(task.dynamics(x, a)[0].numpy(), nxt, atol=1e-6)
        assert -task.cost(x, a, x)[0].item() == pytest.approx(r, abs=1e-6)


def test_cartpole_constants_and_physics():
    task = make_task("mbplan/CartPoleSwingUp-v0")
    env = task.make_env()
    assert env.spec.max_episode_steps == 40
    assert env.action_space.high[0] == 10.0
    # Hanging down at rest is an equilibrium; upright costs 0, hanging costs almost 1.
    down = torch.zeros(1, 4, dtype=torch.float64)
    up = torch.tensor([[0.0, 0.0, np.pi, 0.0]], dtype=torch.float64)
    zero = torch.zeros(1, 1, dtype=torch.float64)
    assert torch.allclose(task.dynamics(down, zero), down)
    assert task.cost(down, zero, up).item() == pytest.approx(0.0, abs=1e-12)
    assert task.cost(down, zero, down).item() == pytest.approx(1 - np.exp(-1.0 / (2 * 0.0625)))
    # Pushing the cart right accelerates it right and swings the hanging pole back.
    nxt = task.dynamics(down, torch.tensor([[10.0]], dtype=torch.float64))
    assert nxt[0, 1] > 0 and nxt[0, 3] < 0
    # Resets start near hanging down: N(0, 0.1^2 I).
    obs, _ = env.reset(seed=3)
    assert np.all(np.abs(obs) < 0.5)


def test_the_cartpole_env_follows_the_lagrangian_of_a_cart_and_a_uniform_rod():
    # An independent reference, not the task's own equations: the Euler-Lagrange
    # equations of a cart (M) with friction b and a uniform rod (m, length l, theta = 0
    # hanging), solved as a 2x2 linear system at every evaluation and integrated by
    # RK4 with 100 sub-steps per 0.1 s, in numpy; the env must follow it step by step.
    m_cart, m, length, b, g = 0.5, 0.5, 0.5, 0.1, 9.82

    def deriv(s, force):
        x_dot, th, th_dot = s[1], s[2], s[3]
        mass = np.array([[m_cart + m, m * length / 2 * np.cos(th)],
                         [m * length / 2 * np.cos(th), m * length**2 / 3]])  # fmt: skip
        rhs = np.array([force - b * x_dot + m * length / 2 * np.sin(th) * th_dot**2,
                        -m * g * length / 2 * np.sin(th)])  # fmt: skip
        x_dd, th_dd = np.linalg.solve(mass, rhs)
        return np.array([x_dot, x_dd, th_dot, th_dd])

    def step(s, force, n=100):
        h = 0.1 / n
        for _ in range(n):
            k1 = deriv(s, force)
            k2 = deriv(s + h / 2 * k1, force)
            k3 = deriv(s + h / 2 * k2, force)
            k4 = deriv(s + h * k3, force)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    env = gym.make("mbplan/CartPoleSwingUp-v0")
    obs, _ = env.reset(seed=0)
    ref = obs.astype(np.float64)
    rng = np.random.default_rng(0)
    for _ in range(25):
        force = float(rng.uniform(-10, 10))
        obs, *_ = env.step(np.array([force], dtype=np.float32))
        ref = step(ref, float(np.float32(force)))
        assert np.allclose(obs, ref, atol=1e-4, rtol=1e-4), (obs, ref)
        ref = obs.astype(np.float64)  # the observation is float32: restart from it
    assert abs(ref[2]) > 0.5  # the forces moved the pole: the test compared real motion


def test_point_obstacle_wall_blocks_and_is_penalised():
    task = make_task("mbplan/PointObstacle-v0")
    at_wall = torch.tensor([[-0.15, 0.0, 1.0, 0.0]])
    push = torch.tensor([[1.0, 0.0]])
    nxt = task.dynamics(at_wall, push)
    assert torch.allclose(nxt, torch.tensor([[-0.15, 0.0, 0.0, 0.0]]))
    assert task.in_collision(at_wall, push).item()
    moving_away = torch.tensor([[-0.15, 0.0, -1.0, 0.0]])
    assert not task.in_collision(moving_away, push).item()
    free = task.cost(moving_away, push, task.dynamics(moving_away, push))
    assert task.cost(at_wall, push, nxt).item() > free.item() + 9.0
    env = task.make_env()
    env.reset(seed=0)
    env.unwrapped.set_state([-0.15, 0.0, 1.0, 0.0])
    _, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert info["collision"]


def test_cart1d_push_is_seeded_and_unknown_to_the_model():
    task = make_task("mbplan/Cart1D-v0", push=1.0)
    assert task.target == 1.0 and task.push == 1.0

    def trajectory(seed):
        env = task.make_env()
        env.reset(seed=seed)
        return [env.step(np.array([0.5], dtype=np.float32))[0] for _ in range(10)]

    a, b, c = trajectory(0), trajectory(0), trajectory(1)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    with pytest.raises(ValueError, match="push"):
        gym.make("mbplan/Cart1D-v0", push=-1.0)


def test_unknown_env_id_and_bad_actions():
    with pytest.raises(ValueError, match="unknown env id 'Nope-v0'"):
        make_task("Nope-v0")
    env = gym.make("mbplan/Cart1D-v0")
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(1))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_the_0_1_per_agent_dicts_become_task_settings_with_a_deprecation_warning():
    """Code written against mbplan 0.1 (``pets_defaults={...}`` and the rest, as keywords
    of ``from_functions`` or class attributes) keeps its settings, warned, for one version;
    the dicts never reach the env's constructor."""
    import warnings

    import mbplan.agents  # noqa: F401 - the configs the settings are checked against
    from mbplan.tasks import PendulumTask

    def cost(s, a, n):
        return s[:, 0]

    with pytest.warns(DeprecationWarning, match=r"pets_defaults .*TaskSettings"):
        task = mbplan.Task.from_functions(
            "Pendulum-v1", cost, env_id="t/Old-v0", pets_defaults={"horizon": 7}, defaults={"samples": 50}
        )
    assert task.settings_for("pets") == {"horizon": 7} and task.settings_for("plan") == {"samples": 50}
    assert task.env_kwargs == {}
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="horizon"):
        mbplan.Task.from_functions("Pendulum-v1", cost, env_id="t/Old-v1", pets_defaults={"horizon": 0})

    with pytest.warns(DeprecationWarning, match="class Old: mbpo_defaults"):

        class Old(PendulumTask):
            env_id = "t/Old-v2"
            mbpo_defaults = {"gradient_steps": 3}  # noqa: RUF012

    assert Old().settings_for("mbpo")["gradient_steps"] == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")

        class New(PendulumTask):  # the 0.2 form: no warning
            env_id = "t/New-v0"
            settings = (mbplan.TaskSettings("mbpo", gradient_steps=3),)

    assert New().settings_for("mbpo") == {"gradient_steps": 3}
