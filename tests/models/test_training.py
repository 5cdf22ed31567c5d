"""`train_ensemble`'s edges, as its mutation session found them untested (docs/testing.md)."""

import copy
import math

import pytest
import torch

from mbplan.models import ProbabilisticEnsemble
from mbplan.training import TrainConfig, TrainingMetrics, _holdout_scores
from tests.conftest import holdout_member_mse, interval_data


def test_the_holdout_nll_is_the_gaussian_negative_log_likelihood_per_entry():
    class Fixed:
        num_members, probabilistic = 2, True

        def forward_no_grad(self, xe):
            mean = torch.stack([xe[0] * 0.5, xe[1] - 1.0])
            logvar = torch.stack([torch.full_like(xe[0], -1.0), torch.full_like(xe[1], 0.7)])
            return mean, logvar

    x = torch.linspace(-1, 1, 14).reshape(7, 2)  # two features: every member sees every row
    y = torch.cos(x)
    mse, nll = _holdout_scores(Fixed(), x, y)
    for e, (mean, logvar) in enumerate([(x * 0.5, -1.0), (x - 1.0, 0.7)]):
        law = torch.distributions.Normal(mean, math.exp(logvar / 2))
        assert float(nll[e]) == pytest.approx(float(-law.log_prob(y).mean()), rel=1e-5)
        assert float(mse[e]) == pytest.approx(float(((mean - y) ** 2).mean()), rel=1e-6)


def test_the_training_figures_are_the_fits_own():
    # one batch, every row, no holdout, deterministic members: the first epoch's training
    # MSE is the initial weights' own, and the loss (the MSE summed over members) per member
    x, y = interval_data(n=40)
    ens = ProbabilisticEnsemble(1, 1, 3, hidden=8, depth=1, probabilistic=False, seed=0)
    ens.set_normalizers(x, y)
    with torch.no_grad():
        xn, yn = (x - ens.x_mean) / ens.x_std, (y - ens.y_mean) / ens.y_std
        first = float(((ens(xn.expand(3, -1, -1))[0] - yn) ** 2).mean())
    m = ens.fit(x, y, epochs=3, patience=10, holdout_ratio=0.0, bootstrap=False, seed=0)
    assert m.train_mse[0] == pytest.approx(first, rel=1e-5)
    assert m.train_loss == pytest.approx(m.train_mse, rel=1e-6)
    # with no holdout the watched score is the training MSE, per member, and no NLL
    assert m.holdout_mse == pytest.approx(m.train_mse, rel=1e-6) and all(math.isnan(v) for v in m.holdout_nll)
    assert m.member_holdout_mse == pytest.approx([m.train_mse[m.best_epoch]] * 3, rel=1e-6)


def test_several_batches_an_epoch_and_a_second_fit_continuing_adam(capsys):
    # 600 rows in batches of 256 (the last one short): every batch trains, the epoch's
    # figures are the batches' means; the next fit continues the optimiser's state
    x, y = interval_data(n=600)
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, probabilistic=False, seed=0)
    m = ens.fit(x, y, epochs=5, patience=10, holdout_ratio=0.0, seed=0)
    assert all(math.isfinite(v) for v in m.train_loss) and m.train_mse[-1] < m.train_mse[0] < 10
    assert m.train_loss == pytest.approx(m.train_mse, rel=1e-6)
    steps = int(next(iter(ens.optimizer_state["state"].values()))["step"])
    assert steps == 5 * 3
    ens.fit(x, y, epochs=2, patience=10, holdout_ratio=0.0, seed=0)
    assert int(next(iter(ens.optimizer_state["state"].values()))["step"]) == steps + 2 * 3
    assert capsys.readouterr().err == ""  # no progress bar unless asked for


@pytest.mark.parametrize("probabilistic,dims", [(True, (1, 1)), (False, (1, 1)), (True, (3, 2))])
def test_a_fit_is_autograd_and_torchs_adam_step_to_the_bit(probabilistic, dims):
    # the loop written the plain way (advanced indexing, backward, Adam.step) from the same
    # draws: the fit's weights and Adam state are the same bits; a deterministic ensemble's
    # unused variance bounds get no state and no step, as Adam.step leaves them
    x, y = interval_data(n=600)
    if dims != (1, 1):  # several inputs and targets: each batch's rows keep their features
        x = torch.cat([x, x.square(), -x], dim=1)[:, : dims[0]]
        y = torch.cat([y, 2 * y + x[:, :1]], dim=1)[:, : dims[1]]
    ens = ProbabilisticEnsemble(*dims, 3, hidden=16, depth=2, probabilistic=probabilistic, seed=0)
    ref = copy.deepcopy(ens)
    epochs, decay = 3, 1e-3
    m = ens.fit(x, y, epochs=epochs, patience=10, holdout_ratio=0.0, weight_decay=decay, seed=4)
    assert m.best_epoch == epochs - 1  # the last weights are the restored ones

    g = torch.Generator().manual_seed(4)
    n, e = x.shape[0], ref.num_members
    train = torch.randperm(n, generator=g)
    ref.set_normalizers(x[train], y[train])
    xn, yn = (x - ref.x_mean) / ref.x_std, (y - ref.y_mean) / ref.y_std
    member_rows = train[torch.randint(0, n, (e, n), generator=g)]
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3, weight_decay=decay, fused=True)
    for _ in range(epochs):
        rows = torch.gather(member_rows, 1, torch.argsort(torch.rand(e, n, generator=g), dim=1))
        for start in range(0, n, 256):
            idx = rows[:, start : start + 256]
            loss, _ = ref.loss(xn[idx], yn[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    for (name, p), q in zip(ens.named_parameters(), ref.parameters(), strict=True):
        assert torch.equal(p, q), name
    want = opt.state_dict()["state"]
    got = ens.optimizer_state["state"]
    assert sorted(got) == sorted(want) and len(want) == (8 if probabilistic else 6)
    for k, state in want.items():
        for key, value in state.items():
            assert torch.equal(got[k][key], value), (k, key)
    first, second = sorted(got)[:2]
    assert got[first]["step"] is not got[second]["step"]  # a counter of its own per parameter, as saved
    if not probabilistic:
        assert float(ens.max_logvar.detach().max()) == 0.5 and float(ens.min_logvar.detach().min()) == -10.0


def test_the_holdout_forward_is_the_modules_own():
    # the holdout is scored through the prediction path's reused buffers: the same bits as
    # the module's forward under no_grad, probabilistic or not
    for probabilistic in (True, False):
        ens = ProbabilisticEnsemble(3, 2, 4, hidden=32, depth=3, probabilistic=probabilistic, seed=1)
        xe = torch.randn(4, 50, 3, generator=torch.Generator().manual_seed(2))
        with torch.no_grad():
            want = ens(xe)
        for _ in range(2):  # the second call writes into the first's buffers
            got = ens.forward_no_grad(xe)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def test_names_built_at_run_time_choose_the_same_rules():
    # settings read from a command line are equal strings, not the literals themselves; on
    # this small noisy set each rule restores another epoch or other members than its rival
    x, y = interval_data(n=120, noise=0.3)

    def fit(stop_on, improvement):
        ens = ProbabilisticEnsemble(1, 1, 3, hidden=64, depth=2, seed=1)
        m = ens.fit(
            x, y, epochs=150, patience=150, batch_size=16, stop_on=stop_on, improvement=improvement, seed=2
        )
        return m.best_epoch, m.member_holdout_mse

    nll, mse, member = fit("nll", "mean"), fit("mse", "mean"), fit("mse", "member")
    assert nll != mse and member != mse
    for name, want in (("nll", nll), ("mse", mse)):
        assert fit("".join(list(name)), "mean") == want
    assert fit("mse", "".join(list("member"))) == member


def test_a_holdout_needs_ten_rows():
    x, y = interval_data(n=10)
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0)
    assert math.isfinite(ens.fit(x, y, epochs=2, holdout_ratio=0.1).holdout_nll[0])  # one row held out
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0)
    assert math.isnan(ens.fit(x[:9], y[:9], epochs=2, holdout_ratio=0.1).holdout_nll[0])


@pytest.mark.parametrize("improvement", ["mean", "member"])
def test_a_fit_that_does_not_move_stops_after_its_patience(improvement):
    # a learning rate too small to change a float32 weight: the first epoch is the only
    # improvement, then `patience` epochs count for nothing and the fit stops
    x, y = interval_data(n=100)
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0)
    m = ens.fit(x, y, epochs=50, patience=3, lr=1e-30, stop_on="mse", improvement=improvement, seed=0)
    assert m.epochs_run == 4 and m.best_epoch == 0


def scripted(monkeypatch, scores):
    """Make every epoch's holdout scores (each member's MSE and NLL) the next of ``scores``."""
    import mbplan.training as training

    it = iter(scores)

    def fake(model, x, y):
        s = float(next(it))  # float64: a score is exactly the value scripted
        full = torch.full((model.num_members,), s, dtype=torch.float64)
        return full, full.clone()

    monkeypatch.setattr(training, "_holdout_scores", fake)


def test_an_improvement_below_a_millionth_does_not_reset_the_patience(monkeypatch):
    scripted(monkeypatch, 1.0 - 1e-7 * torch.arange(50, dtype=torch.float64))  # creeping down
    x, y = interval_data(n=100)
    m = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0).fit(x, y, epochs=50, patience=3, seed=0)
    assert m.epochs_run == 4 and m.best_epoch == 0


def test_a_score_exactly_a_millionth_lower_is_not_an_improvement(monkeypatch):
    scripted(monkeypatch, [1.0] + [1.0 - 1e-6] * 49)
    x, y = interval_data(n=100)
    m = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0).fit(x, y, epochs=50, patience=3, seed=0)
    assert m.epochs_run == 4 and m.best_epoch == 0


def test_the_member_rule_counts_only_a_relative_gain_above_its_threshold(monkeypatch):
    # each member's holdout MSE falls by 0.5% once, then stays: below a 1% threshold
    scripted(monkeypatch, [0.1] + [0.0995] * 49)
    x, y = interval_data(n=100)
    ens = ProbabilisticEnsemble(1, 1, 2, hidden=8, depth=1, seed=0)
    m = ens.fit(
        x, y, epochs=50, patience=3, stop_on="mse", improvement="member", min_improvement=0.01, seed=0
    )
    assert m.epochs_run == 4 and m.best_epoch == 0


@pytest.mark.parametrize("score", [float("nan"), 0.5])
def test_scores_that_never_improve_stop_a_long_patience(monkeypatch, score):
    # NaN scores never improve (the fit stops after `patience` epochs, not one sooner); a
    # patience past CPython's cached small integers still ends the fit
    patience = 3 if score != score else 300
    scripted(monkeypatch, [score] * 400 if score != score else [1.0] + [score] * 399)
    x, y = interval_data(n=20)
    m = ProbabilisticEnsemble(1, 1, 2, hidden=4, depth=1, seed=0).fit(x, y, epochs=400, patience=patience)
    assert m.epochs_run == (patience if score != score else patience + 2)


def test_two_members_train_on_their_own_bootstraps_and_every_row_is_drawn():
    x, y = interval_data(n=30)

    def fit(bootstrap, members=2, n=30):
        ens = ProbabilisticEnsemble(1, 1, members, hidden=8, depth=1, seed=0)
        ens.fit(x[:n], y[:n], epochs=5, holdout_ratio=0.0, bootstrap=bootstrap, seed=1)
        return ens.predict(x)[0]

    assert not torch.allclose(fit(True), fit(False))
    # with two rows, each of 16 members' bootstraps holds both or one of them twice: every
    # row is fitted by the members that drew it and missed by those that drew the other alone
    x, y = torch.tensor([[0.0], [1.0]]), torch.tensor([[-1.0], [1.0]])
    ens = ProbabilisticEnsemble(1, 1, 16, hidden=16, depth=1, seed=0)
    ens.fit(x, y, epochs=300, lr=1e-2, holdout_ratio=0.0, seed=3)
    errors = (ens.predict(x)[0] - y).abs().squeeze(-1)  # (members, rows)
    assert torch.all(errors.min(dim=0).values < 0.1) and torch.all(errors.max(dim=0).values > 0.5)
    # without bootstraps every member trains on both rows
    ens = ProbabilisticEnsemble(1, 1, 16, hidden=16, depth=1, seed=0)
    ens.fit(x, y, epochs=300, lr=1e-2, holdout_ratio=0.0, bootstrap=False, seed=3)
    assert float((ens.predict(x)[0] - y).abs().max()) < 0.1
    # each row is left out by about a quarter of 256 members (a bootstrap of two rows misses
    # a given row w.p. 1/4: 64 +- 7; a draw that favoured the last row, 1/9 and 4/9, is 28 and 114)
    ens = ProbabilisticEnsemble(1, 1, 256, hidden=16, depth=1, seed=0)
    ens.fit(x, y, epochs=300, lr=1e-2, holdout_ratio=0.0, seed=4)
    missed = ((ens.predict(x)[0] - y).abs().squeeze(-1) > 0.5).sum(dim=0)  # (rows,)
    assert torch.all((missed > 43) & (missed < 85)), missed
    # one member alone trains on every row, bootstrap or not
    x, y = interval_data(n=30)
    assert torch.equal(fit(True, members=1), fit(False, members=1))


@pytest.mark.parametrize("members", [1, 2])
def test_the_member_rule_restores_the_best_weights_of_one_or_two_members(members):
    # each member's weights at its recorded best, read back on the holdout split as
    # train_ensemble draws it; one member was left at its last epoch's weights before
    x, y = interval_data(n=200, noise=0.2)
    ens = ProbabilisticEnsemble(1, 1, members, hidden=16, depth=1, seed=1)
    m = ens.fit(x, y, epochs=300, patience=6, stop_on="mse", min_improvement=0.01,
                improvement="member", holdout_ratio=0.25, seed=2)  # fmt: skip
    assert m.epochs_run == m.best_epoch + 1 + 6 < 300
    per_member = holdout_member_mse(ens, x, y, seed=2, n_hold=50)
    assert per_member.tolist() == pytest.approx(m.member_holdout_mse, rel=1e-5)
    assert per_member.tolist() != pytest.approx([m.holdout_mse[-1]] * members, rel=1e-4)  # not the last


def test_the_member_rule_restores_the_best_weights_of_more_members_than_cpython_caches():
    # 300 members: a member count past CPython's cached small integers (-5..256), so that
    # telling a member's stacked tensor by identity (`shape[0] is e`) instead of equality
    # would leave every member at its last epoch's weights
    x, y = interval_data(n=200, noise=0.2)
    members = 300
    ens = ProbabilisticEnsemble(1, 1, members, hidden=8, depth=1, seed=1)
    m = ens.fit(x, y, epochs=40, patience=40, stop_on="mse", min_improvement=0.01,
                improvement="member", holdout_ratio=0.25, seed=2)  # fmt: skip
    per_member = holdout_member_mse(ens, x, y, seed=2, n_hold=50)
    assert per_member.tolist() == pytest.approx(m.member_holdout_mse, rel=1e-5)


def test_the_settings_are_checked_one_by_one():
    TrainConfig(patience=1, epochs=1, batch_size=1, max_holdout=1)
    defaults = TrainConfig()
    assert (defaults.epochs, defaults.batch_size, defaults.seed, defaults.patience) == (200, 256, 0, 10)
    assert TrainingMetrics().best_epoch == -1 and TrainingMetrics().epochs_run == 0  # no epoch yet
    for bad in (dict(epochs=0), dict(batch_size=0), dict(lr=0.0), dict(lr=-1e-3), dict(patience=0)):
        with pytest.raises(ValueError, match="invalid training settings"):
            TrainConfig(**bad)
    for bad_gain in (-0.5, 1.0):
        with pytest.raises(ValueError, match="min_improvement must be in"):
            TrainConfig(min_improvement=bad_gain)
    for ratio in (-0.5, 1.0, 1.5):
        with pytest.raises(ValueError, match="holdout_ratio must be in"):
            TrainConfig(holdout_ratio=ratio)
