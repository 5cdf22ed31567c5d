"""The lecture's facts about learned models, as tests."""

import numpy as np
import pytest
import torch

import mbplan
from mbplan.models import (
    DynamicsModel,
    LinearEnsemble,
    MLPModel,
    ProbabilisticEnsemble,
    decompose_uncertainty,
)
from tests.conftest import holdout_member_mse, interval_data


def test_decompose_uncertainty():
    mean = torch.tensor([[[1.0]], [[3.0]]])  # (E=2, B=1, d=1)
    var = torch.tensor([[[0.5]], [[1.5]]])
    aleatoric, epistemic = decompose_uncertainty(mean, var)
    assert aleatoric.item() == pytest.approx(1.0)
    assert epistemic.item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"\(E, B, d\)"):
        decompose_uncertainty(mean[0], var[0])


def test_epistemic_variance_grows_outside_the_data_and_a_single_mlp_reports_none():
    x, y = interval_data()  # data on [-1, 1], width 2
    ens = ProbabilisticEnsemble(1, 1, num_members=5, hidden=64, depth=2, seed=0)
    ens.fit(x, y, epochs=300, patience=30)
    inside = torch.tensor([[-0.5], [0.0], [0.5]])
    outside = torch.tensor([[-5.0], [5.0]])  # two interval-widths beyond each edge
    _, ep_in = decompose_uncertainty(*ens.predict(inside))
    _, ep_out = decompose_uncertainty(*ens.predict(outside))
    assert ep_out.min() >= 10 * ep_in.max()
    mlp = MLPModel(1, 1, hidden=64, depth=2)
    mlp.fit(x, y, epochs=100)
    aleatoric, epistemic = decompose_uncertainty(*mlp.predict(outside))
    assert torch.all(aleatoric == 0) and torch.all(epistemic == 0)


def test_linear_ensemble_disagreement_grows_away_from_the_data():
    x, y = interval_data(n=100, noise=0.2)
    lin = LinearEnsemble(1, 1, num_members=8, degree=1, seed=0)
    lin.fit(x, y)
    q = torch.tensor([[0.0], [1.0], [3.0], [6.0]])
    _, ep = decompose_uncertainty(*lin.predict(q))
    ep = ep.flatten()
    assert torch.all(ep[1:] > ep[:-1])
    assert ep[-1] > 20 * ep[0]
    with pytest.raises(RuntimeError, match="before fit"):
        LinearEnsemble(1, 1).predict(q)


def test_aleatoric_std_matches_known_heteroscedastic_noise():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2000, 1, generator=g) * 4 - 2

    def noise_std(z):
        return 0.1 + 0.15 * z**2

    y = torch.sin(x) + noise_std(x) * torch.randn(2000, 1, generator=g)
    ens = ProbabilisticEnsemble(1, 1, num_members=5, hidden=64, depth=2, seed=0)
    ens.fit(x, y, epochs=400, patience=20)
    q = torch.linspace(-1.8, 1.8, 9).unsqueeze(1)
    aleatoric, _ = decompose_uncertainty(*ens.predict(q))
    ratio = aleatoric.sqrt() / noise_std(q)
    assert torch.all((ratio > 0.75) & (ratio < 1.25)), ratio.flatten()


def _pendulum_transitions(n, seed=0):
    task = mbplan.make_task("Pendulum-v1")
    env = task.make_env()
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    while len(rows) < n:
        a = env.action_space.sample()
        nxt, _, term, trunc, _ = env.step(a)
        rows.append((obs, a, nxt))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    return (np.array(c) for c in zip(*rows, strict=True))


@pytest.fixture(scope="module")
def pendulum_model():
    obs, act, nxt = _pendulum_transitions(2500)
    model = DynamicsModel(ProbabilisticEnsemble(4, 3, num_members=5, hidden=200, depth=3, seed=0), 3, 1)
    metrics = model.fit(obs[:2000], act[:2000], nxt[:2000], epochs=100, patience=10)
    return model, metrics, (obs[2000:], act[2000:], nxt[2000:])


def test_pendulum_model_predicts_held_out_deltas(pendulum_model):
    model, metrics, (obs, act, nxt) = pendulum_model
    assert metrics.epochs_run >= 5 and metrics.holdout_mse[metrics.best_epoch] < 0.05
    x, u = torch.as_tensor(obs), torch.as_tensor(act)
    delta = torch.as_tensor(nxt) - x
    pred = model(x, u) - x
    normalised_mse = (((pred - delta) ** 2).mean(dim=0) / delta.var(dim=0)).mean()
    assert normalised_mse < 0.05


def test_pendulum_open_loop_error_grows_with_the_horizon(pendulum_model):
    model, _, _ = pendulum_model
    task = mbplan.make_task("Pendulum-v1")
    errors = np.zeros(20)
    for seed in range(5):
        env = task.make_env()
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=100 + seed)
        x = torch.as_tensor(obs).unsqueeze(0)
        for t in range(20):
            a = env.action_space.sample()
            obs, *_ = env.step(a)
            x = model(x, torch.as_tensor(a).unsqueeze(0))
            errors[t] += np.linalg.norm(x[0].numpy() - obs) / 5
    print("open-loop error by step:", np.round(errors, 3))
    assert errors[0] < 0.05
    assert errors[19] > 3 * errors[0]
    assert errors[:5].mean() < errors[15:].mean()


def test_a_planner_exploits_a_single_model_and_risk_stops_it():
    """The lecture's exploitation picture.

    Data cover x in [-3, 0] of f(x) = sin(x); the planner may choose any x in [-3, 4]
    to maximise the model's prediction. A single network confidently extrapolates and
    the planner's best point lands in the data desert, where its claim is wrong;
    penalising the ensemble's disagreement keeps the choice near the data.
    Tanh networks saturate at levels the data do not pin down, so their members
    disagree far from the data.
    """
    g = torch.Generator().manual_seed(0)
    x = torch.rand(100, 1, generator=g) * 3 - 3
    y = torch.sin(x) + 0.02 * torch.randn(100, 1, generator=g)
    fit = dict(epochs=500, patience=50, batch_size=16)
    for seed in range(3):
        single = MLPModel(1, 1, hidden=64, depth=2, activation="tanh", seed=seed)
        single.fit(x, y, **fit)
        ens = ProbabilisticEnsemble(1, 1, 5, hidden=64, depth=2, activation="tanh", seed=seed)
        ens.fit(x, y, **fit)
        # Both models fit the data they have: the difference is only in the desert.
        assert (single.predict(x)[0][0] - torch.sin(x)).abs().max() < 0.1
        assert (ens.predict(x)[0].mean(dim=0) - torch.sin(x)).abs().max() < 0.1

        def greedy(actions, model=single):
            mean, _ = model.predict(actions[:, 0, :])
            return -mean[0, :, 0]

        def cautious(actions, model=ens, beta=6.0):
            mean, var = model.predict(actions[:, 0, :])
            _, epistemic = decompose_uncertainty(mean, var)
            return -mean.mean(dim=0)[:, 0] + beta * epistemic.sqrt()[:, 0]

        picks = {}
        for name, objective in (("greedy", greedy), ("cautious", cautious)):
            res = mbplan.CEM([-3.0], [4.0], 200, iterations=6, seed=seed).plan(objective, horizon=1)
            picks[name] = (res.actions.item(), -res.cost)
        u_greedy, claimed = picks["greedy"]
        u_cautious = picks["cautious"][0]
        assert u_greedy > 2.0, picks  # deep in the desert
        assert claimed - np.sin(u_greedy) > 0.5, picks  # promising far more than the truth gives
        assert u_cautious < 0.25, picks  # at the data (which end at 0)
        assert np.sin(u_cautious) > np.sin(u_greedy) + 0.5  # and truly better off


def test_ensemble_argument_and_data_errors():
    with pytest.raises(ValueError, match="activation"):
        ProbabilisticEnsemble(1, 1, activation="sigmoidish")
    ens = ProbabilisticEnsemble(2, 1, num_members=2, hidden=8, depth=1)
    with pytest.raises(ValueError, match=r"inputs must have shape \(n, 2\)"):
        ens.fit(torch.zeros(10, 3), torch.zeros(10, 1))
    with pytest.raises(ValueError, match="NaN or inf"):
        ens.fit(torch.full((10, 2), float("nan")), torch.zeros(10, 1))
    model = DynamicsModel(ens, 1, 1)
    with pytest.raises(ValueError, match="action must have 1"):
        model.predict(torch.zeros(4, 1), torch.zeros(4, 2))


def test_training_is_seeded_and_restores_the_best_weights():
    x, y = interval_data(n=200)

    def fit():
        ens = ProbabilisticEnsemble(1, 1, 3, hidden=16, depth=1, seed=1, num_elites=2)
        return ens, ens.fit(x, y, epochs=30, patience=5, seed=2)

    (a, ma), (b, mb) = fit(), fit()
    assert ma.holdout_mse == mb.holdout_mse
    assert torch.equal(a.predict(x[:5])[0], b.predict(x[:5])[0])
    assert len(a.elites) == 2
    assert ma.holdout_nll[ma.best_epoch] == min(ma.holdout_nll)


def test_a_relative_improvement_threshold_ends_a_creeping_fit_and_keeps_its_best_weights():
    # With patience reset only by a 1% drop, a fit whose holdout score creeps down stops
    # sooner; until then both runs train alike, and each restores its lowest score.
    x, y = interval_data(n=200)
    runs = {}
    for rel in (0.0, 0.01):
        ens = ProbabilisticEnsemble(1, 1, 3, hidden=32, depth=2, seed=1)
        runs[rel] = ens.fit(x, y, epochs=300, patience=5, stop_on="mse", min_improvement=rel, seed=2)
    any_drop, one_pct = runs[0.0], runs[0.01]
    assert one_pct.epochs_run < any_drop.epochs_run
    assert one_pct.holdout_mse == any_drop.holdout_mse[: one_pct.epochs_run]
    assert one_pct.holdout_mse[one_pct.best_epoch] == min(one_pct.holdout_mse)
    # where it stopped, no epoch in the last `patience` beat the last counted score by 1%
    scores = one_pct.holdout_mse
    counted = min(scores[:-5])
    assert all(s >= counted * 0.99 for s in scores[-5:])
    with pytest.raises(ValueError, match="min_improvement must be in"):
        ProbabilisticEnsemble(1, 1, 2).fit(x, y, min_improvement=1.5)


def test_the_per_member_rule_restores_each_members_own_best_weights_and_stops_as_mbpos_code():
    # MBPO's code: an epoch counts when any member beats its own best holdout MSE by 1%,
    # each member's weights at its own best are restored, and the fit stops once
    # `patience` epochs in a row count for no member; holdout rows are capped.
    x, y = interval_data(n=400, noise=0.2)
    ens = ProbabilisticEnsemble(1, 1, 4, hidden=32, depth=2, seed=1, num_elites=2)
    m = ens.fit(x, y, epochs=300, patience=6, stop_on="mse", min_improvement=0.01,
                improvement="member", holdout_ratio=0.25, max_holdout=50, seed=2)  # fmt: skip
    assert m.epochs_run < 300 and m.epochs_run == m.best_epoch + 1 + 6
    # the holdout split as train_ensemble draws it: 100 rows by the ratio, capped at 50
    per_member = holdout_member_mse(ens, x, y, seed=2, n_hold=50)
    assert per_member.tolist() == pytest.approx(m.member_holdout_mse, rel=1e-5)
    # restored members score lower than the last epoch's mean: they are not the final weights
    assert float(per_member.mean()) < m.holdout_mse[-1]
    assert sorted(ens.elites) == sorted(np.argsort(m.member_holdout_mse)[:2].tolist())
    with pytest.raises(ValueError, match="improvement must be 'mean' or 'member'"):
        ProbabilisticEnsemble(1, 1, 2).fit(x, y, improvement="any")
    with pytest.raises(ValueError, match="max_holdout must be >= 1"):
        ProbabilisticEnsemble(1, 1, 2).fit(x, y, max_holdout=0)


def test_early_stopping_can_watch_the_holdout_mse_instead_of_the_nll():
    # A small noisy set: the holdout NLL is best at another epoch than the holdout MSE
    # (the variance head keeps changing after the mean); each criterion restores its own.
    x, y = interval_data(n=120, noise=0.3)
    runs = {}
    for stop_on in ("nll", "mse"):
        ens = ProbabilisticEnsemble(1, 1, 3, hidden=64, depth=2, seed=1)
        runs[stop_on] = ens.fit(x, y, epochs=150, patience=150, batch_size=16, stop_on=stop_on, seed=2)
    nll, mse = runs["nll"], runs["mse"]
    assert nll.holdout_nll == mse.holdout_nll  # same training; only the restored epoch differs
    assert nll.holdout_nll[nll.best_epoch] == min(nll.holdout_nll)
    assert mse.holdout_mse[mse.best_epoch] == min(mse.holdout_mse)
    assert nll.best_epoch != mse.best_epoch
    with pytest.raises(ValueError, match="stop_on must be 'nll' or 'mse'"):
        ProbabilisticEnsemble(1, 1, 2).fit(x, y, stop_on="loss")


@pytest.mark.parametrize("stop_on", ["nll", "mse"])
def test_the_mean_rule_leaves_the_model_at_its_best_epoch_not_its_last(stop_on):
    # the bookkeeping (holdout_*[best_epoch] == min) would pass a fit that forgot to
    # restore the best weights; the restored model's own holdout scores would not
    from mbplan.training import _holdout_scores

    x, y = interval_data(n=120, noise=0.3)
    ens = ProbabilisticEnsemble(1, 1, 3, hidden=64, depth=2, seed=1)
    m = ens.fit(x, y, epochs=150, patience=40, batch_size=16, stop_on=stop_on, holdout_ratio=0.25, seed=2)
    scores = m.holdout_nll if stop_on == "nll" else m.holdout_mse
    assert (
        m.best_epoch < m.epochs_run - 1 and scores[-1] > scores[m.best_epoch] * 1.01 + 1e-3
    )  # the case arises
    hold = torch.randperm(120, generator=torch.Generator().manual_seed(2))[:30]
    xn, yn = (x - ens.x_mean) / ens.x_std, (y - ens.y_mean) / ens.y_std
    mse, nll = _holdout_scores(ens, xn[hold], yn[hold])
    now = float((nll if stop_on == "nll" else mse).mean())
    assert now == pytest.approx(scores[m.best_epoch], rel=1e-5)


def test_bfloat16_inference_stays_close_to_float32():
    # the README's promise for --bfloat16 planning: the same trained ensemble's
    # predictions in bfloat16 within a few percent of float32's
    x, y = interval_data(n=400)
    f32 = ProbabilisticEnsemble(1, 1, 3, hidden=64, depth=2, seed=1)
    f32.fit(x, y, epochs=60, seed=2)
    bf16 = ProbabilisticEnsemble(1, 1, 3, hidden=64, depth=2, seed=1, inference_dtype=torch.bfloat16)
    bf16.load_state_dict(f32.state_dict())  # weights, bounds and normalisers
    q = torch.linspace(-1, 1, 200).unsqueeze(1)
    (m32, v32), (m16, v16) = f32.predict(q), bf16.predict(q)
    assert m16.dtype == torch.float32 and not torch.equal(m16, m32)  # bfloat16 did run
    with torch.no_grad():  # and the float32 inference path is the trained forward itself
        fwd, _ = f32(((q - f32.x_mean) / f32.x_std).unsqueeze(0).expand(3, -1, -1))
    assert torch.allclose(m32, fwd * f32.y_std + f32.y_mean, atol=1e-5)
    scale = float(m32.abs().max())
    assert float((m16 - m32).abs().max()) < 0.03 * scale
    assert float(((v16 - v32).abs() / v32).median()) < 0.05


def test_the_learned_log_variance_bounds_hold_far_from_the_data_and_move_in_training():
    x, y = interval_data(n=300, noise=0.1)
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=32, depth=2, seed=0)
    before = (ens.max_logvar.detach().clone(), ens.min_logvar.detach().clone())
    ens.fit(x, y, epochs=80, patience=80, seed=1)
    assert not torch.equal(ens.max_logvar.detach(), before[0]) or not torch.equal(
        ens.min_logvar.detach(), before[1]
    )
    far = torch.tensor([[-1e3], [-50.0], [0.0], [50.0], [1e3]])
    xe = ((far - ens.x_mean) / ens.x_std).unsqueeze(0).expand(2, -1, -1)
    _, logvar = ens(xe)
    assert torch.isfinite(logvar).all()
    assert bool((logvar <= ens.max_logvar + 1e-5).all() and (logvar >= ens.min_logvar - 1e-5).all())
