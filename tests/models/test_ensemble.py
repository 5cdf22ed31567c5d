"""The probabilistic ensemble's own arithmetic: its initialisation, shapes, buffers, loss and
the model a task builds from it (models/ensemble.py; the learning claims are in test_models.py)."""

import math
import warnings

import pytest
import torch

import mbplan
from mbplan.models import MLPModel, ProbabilisticEnsemble
from mbplan.models.ensemble import ensemble_dynamics, member_groups


def test_the_defaults_and_the_pets_initialisation():
    ens = ProbabilisticEnsemble(3, 2)
    assert (ens.num_members, len(ens.weights), ens.weights[1].shape) == (5, 4, (5, 200, 200))
    assert ens.weights[-1].shape == (5, 200, 4)  # a mean and a log-variance per output
    # PETS's truncated normal: std 1 / (2 sqrt(d_in)) cut at +-1 / sqrt(d_in) (two stds),
    # whose std is 0.8796 of the untruncated one; 200 000 draws per hidden layer
    for w in (w.detach() for w in ens.weights[1:3]):
        bound = 1.0 / math.sqrt(200)
        assert float(w.abs().max()) <= bound
        assert float(w.std()) == pytest.approx(0.8796 * bound / 2, rel=0.01)
        assert float(w.abs().max()) > 0.99 * bound  # the tails reach the cut
    assert all(torch.equal(b, torch.zeros_like(b)) for b in ens.biases)
    assert (float(ens.max_logvar.detach().mean()), float(ens.min_logvar.detach().mean())) == (0.5, -10.0)
    mlp = MLPModel(3, 2, hidden=8, depth=1)
    assert mlp.weights[-1].shape == (1, 8, 2)  # a deterministic member predicts means only
    mlp = MLPModel(3, 2)
    assert (len(mlp.weights), mlp.weights[1].shape) == (4, (1, 200, 200))


def test_the_normalisers_are_the_datas_and_a_constant_feature_keeps_unit_scale():
    # population std (not Bessel's); a column whose std is below 1e-6 is left unscaled
    # (dividing by ~0 would blow it up); one of 1e-6 exactly is scaled
    x = torch.tensor([[1.0, 5.0, -1e-6, 0.0, 0.0], [3.0, 5.0, 1e-6, 2e-6, 1.9e-6]], dtype=torch.float64)
    y = torch.tensor([[0.0], [4.0]], dtype=torch.float64)
    ens = ProbabilisticEnsemble(5, 1, num_members=2, hidden=4, depth=1, dtype=torch.float64)
    ens.set_normalizers(x, y)
    assert ens.x_mean.tolist() == pytest.approx([2.0, 5.0, 0.0, 1e-6, 0.95e-6])
    assert ens.y_mean.tolist() == [2.0]
    assert ens.x_std.tolist() == [1.0, 1.0, 1e-6, 1e-6, 1.0] and ens.y_std.tolist() == [2.0]


def test_sizes_that_cannot_make_a_network_are_refused():
    for sizes in ((0, 1, 1, 1, 1), (1, 0, 1, 1, 1), (1, 1, 0, 1, 1), (1, 1, 1, 0, 1), (1, 1, 1, 1, -1)):
        with pytest.raises(ValueError, match="need in_dim, out_dim, num_members, hidden >= 1"):
            ProbabilisticEnsemble(*sizes)
    ProbabilisticEnsemble(1, 1, 1, 1, 0)  # no hidden layer: a linear member
    for elites in (0, 4):
        with pytest.raises(ValueError, match=r"num_elites must be in \[1, 3\]"):
            ProbabilisticEnsemble(1, 1, 3, num_elites=elites)
    ProbabilisticEnsemble(1, 1, 3, num_elites=1)
    ProbabilisticEnsemble(1, 1, 3, num_elites=3)


def test_inputs_must_be_rows_or_one_batch_per_member():
    ens = ProbabilisticEnsemble(2, 1, num_members=3, hidden=4, depth=1)
    assert ens.predict(torch.zeros(5, 2))[0].shape == (3, 5, 1)
    assert ens.predict(torch.zeros(3, 5, 2))[0].shape == (3, 5, 1)
    for shape in ((4, 5, 2), (2, 5, 2), (3, 1, 5, 2), (2,), (3,)):
        with pytest.raises(ValueError, match=r"inputs must be \(B, 2\) or \(3, B, 2\)"):
            ens.predict(torch.zeros(shape))
    for features in (1, 3):
        with pytest.raises(ValueError, match=f"inputs must have 2 features, got {features}$"):
            ens.predict(torch.zeros(5, features))


def test_predictions_denormalise_the_forward_and_never_alias_its_buffers():
    torch.manual_seed(0)
    x, y = torch.randn(50, 2) * 3 + 1, torch.randn(50, 2) * torch.tensor([5.0, 0.2]) - 4
    ens = ProbabilisticEnsemble(2, 2, num_members=3, hidden=6, depth=2, seed=0)
    ens.set_normalizers(x, y)
    q = torch.randn(7, 2)
    with torch.no_grad():
        mean_n, logvar_n = ens(((q - ens.x_mean) / ens.x_std).expand(3, -1, -1))  # autograd forward
    mean, var = ens.predict(q)
    assert torch.allclose(mean, mean_n * ens.y_std + ens.y_mean, atol=1e-5)
    assert torch.allclose(var, torch.exp(logvar_n) * ens.y_std**2, rtol=1e-5)
    # the inference buffers are reused across calls, reshaped when the batch or the dtype
    # changes (no resize warning), and what predict returned is not overwritten later
    first = mean.clone(), var.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bigger = ens.predict(torch.randn(20, 2))
        ens.predict(torch.randn(3, 7, 2))
        ens.set_inference_dtype(torch.bfloat16)
        low = ens.predict(q)
        ens.set_inference_dtype(None)
        again = ens.predict(q)
    assert torch.equal(mean, first[0]) and torch.equal(var, first[1])
    assert bigger[0].shape == (3, 20, 2) and torch.equal(again[0], first[0])
    assert torch.allclose(low[0], first[0], atol=0.1) and not torch.equal(low[0], first[0])


def test_one_layer_deep_shapes_where_the_input_and_hidden_widths_differ():
    # the buffers take each layer's output width, not its input width or the member count
    ens = ProbabilisticEnsemble(1, 3, num_members=2, hidden=5, depth=1, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean, var = ens.predict(torch.randn(4, 1))
    assert mean.shape == var.shape == (2, 4, 3)
    with torch.no_grad():
        ref, _ = ens(torch.zeros(2, 4, 1))  # zero inputs: the biases' path
    assert torch.allclose(ens.predict(torch.zeros(4, 1))[0], ref)


def test_the_loss_is_the_gaussian_nll_summed_over_members_plus_the_bounds_penalty():
    torch.manual_seed(1)
    ens = ProbabilisticEnsemble(2, 2, num_members=3, hidden=6, depth=1, seed=0)
    with torch.no_grad():
        ens.max_logvar.fill_(0.3)
        ens.min_logvar.fill_(-2.0)
    xb, yb = torch.randn(3, 8, 2), torch.randn(3, 8, 2)
    loss, mse = ens.loss(xb, yb)
    mean, logvar = ens(xb)
    sq = (mean - yb) ** 2
    nll = (sq * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
    assert float(loss.detach()) == pytest.approx(float(nll.detach()) + 0.01 * (0.3 * 2 + 2.0 * 2), rel=1e-6)
    assert mse.tolist() == pytest.approx(sq.mean(dim=(1, 2)).tolist(), rel=1e-6)
    mlp = MLPModel(2, 2, hidden=6, depth=1)
    loss, mse = mlp.loss(xb[:1], yb[:1])
    ref = ((mlp(xb[:1])[0] - yb[:1]) ** 2).mean()
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-6)


def test_a_tasks_ensemble_reads_its_features_and_the_action_and_takes_its_sizes_by_name():
    task = mbplan.make_task("mbplan/CartPoleSwingUp-v0")  # 4 states -> 5 features (sin, cos)
    ens, model = ensemble_dynamics(task, 4, 1, members=2, hidden=8, depth=1, seed=0, device="cpu")
    assert (ens.in_dim, ens.out_dim, ens.num_members) == (5 + 1, 4, 2)
    mean, var = model.predict(torch.zeros(3, 4), torch.zeros(3, 1))
    assert mean.shape[-1] == 4 and var.shape == mean.shape
    with pytest.raises(TypeError):
        ensemble_dynamics(task, 4, 1, 2, 8, 1, 0, "cpu")  # the sizes are keyword-only


def _reference_forward(ens, x_norm):
    """The members' networks written out layer by layer, (E, B, in) -> mean, log-variance."""
    act = {"silu": torch.nn.functional.silu, "relu": torch.relu, "tanh": torch.tanh,
           "elu": torch.nn.functional.elu}[ens.activation]  # fmt: skip
    h = x_norm
    for i, (w, b) in enumerate(zip(ens.weights, ens.biases, strict=True)):
        h = h @ w + b
        if i < len(ens.weights) - 1:
            h = act(h)
    if not ens.probabilistic:
        return h, None
    mean, raw = h[..., : ens.out_dim], h[..., ens.out_dim :]
    upper = ens.max_logvar - torch.nn.functional.softplus(ens.max_logvar - raw)
    return mean, ens.min_logvar + torch.nn.functional.softplus(upper - ens.min_logvar)


@pytest.mark.parametrize("activation", ["silu", "relu", "tanh", "elu"])
@pytest.mark.parametrize("depth", [1, 2])
def test_the_forward_and_the_inference_path_are_the_members_networks(activation, depth):
    # an even and an odd number of layers, every activation (the inference path applies
    # its in-place twin into the reused buffers); random biases so no layer is trivial
    ens = ProbabilisticEnsemble(2, 2, num_members=3, hidden=5, depth=depth, activation=activation, seed=3)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for b in ens.biases:
            b.copy_(torch.randn(b.shape, generator=g))
        x = torch.randn(3, 6, 2, generator=g) * 2
        mean, logvar = ens(x)
        ref_mean, ref_logvar = _reference_forward(ens, x)
        assert torch.allclose(mean, ref_mean, atol=1e-6) and torch.allclose(logvar, ref_logvar, atol=1e-6)
        pred_mean, pred_var = ens.predict(x)  # unit normalisers: predict is the forward
        assert torch.allclose(pred_mean, ref_mean, atol=1e-6)
        assert torch.allclose(pred_var, torch.exp(ref_logvar), rtol=1e-5)
    mlp = MLPModel(2, 2, hidden=5, depth=depth, activation=activation)
    with torch.no_grad():
        mean, logvar = mlp(x[:1])
        assert torch.allclose(mean, _reference_forward(mlp, x[:1])[0], atol=1e-6)
        assert torch.all(logvar == -math.inf)  # zero variance: exp(-inf)
        assert torch.all(mlp.predict(x[0])[1] == 0)


def test_the_seed_sets_the_weights_and_none_is_zero():
    def first(**kw):
        return ProbabilisticEnsemble(2, 1, num_members=2, hidden=4, depth=1, **kw).weights[0].detach()

    assert torch.equal(first(), first(seed=0)) and torch.equal(first(seed=None), first(seed=0))
    assert torch.equal(first(seed=7), first(seed=7)) and not torch.equal(first(seed=7), first(seed=0))


def test_predict_reuses_its_buffers_yet_reads_the_current_weights():
    ens = ProbabilisticEnsemble(2, 1, num_members=2, hidden=4, depth=1, seed=0)
    x = torch.randn(5, 2)
    before = ens.predict(x)[0]
    ptrs = [ens._buffers_by_layer[i].data_ptr() for i in range(2)]
    with torch.no_grad():
        ens.biases[-1] += 1.0  # an edit in place, outside fit: no cache may hide it
    after = ens.predict(x)[0]
    assert [ens._buffers_by_layer[i].data_ptr() for i in range(2)] == ptrs  # the same memory
    assert torch.allclose(after, before + 1.0, atol=1e-6)


def test_predict_follows_the_weights_after_the_module_is_moved_or_cast():
    ens = ProbabilisticEnsemble(2, 1, num_members=2, hidden=4, depth=1, seed=0)
    x = torch.randn(5, 2)
    ens.set_inference_dtype(torch.bfloat16)
    ens.predict(x)  # makes the bfloat16 copies of the float32 weights
    ens.to(torch.float64)
    with torch.no_grad():
        ens.weights[-1] += 1.0  # the float64 weights, edited in place
    ens.set_inference_dtype(None)
    mean, _ = ens.predict(x.double())
    with torch.no_grad():
        mean_n, _ = ens(((x.double() - ens.x_mean) / ens.x_std).expand(2, -1, -1))
    assert mean.dtype == torch.float64
    assert torch.allclose(mean, mean_n * ens.y_std + ens.y_mean, atol=1e-12)
    ens.set_inference_dtype(torch.bfloat16)  # copies of the float64 weights, edit included
    low, _ = ens.predict(x.double())
    assert torch.allclose(low, mean, atol=0.1)


def test_buffers_made_under_a_planners_inference_mode_do_not_break_a_predict_outside_it():
    ens = ProbabilisticEnsemble(2, 1, num_members=2, hidden=4, depth=1, seed=0)
    x = torch.randn(5, 2)
    with torch.inference_mode():
        inside = ens.predict(x)[0].clone()
    outside = ens.predict(x)[0]  # writing an inference buffer here would raise
    assert not outside.is_inference() and torch.equal(outside, inside)
    ptrs = [ens._buffers_by_layer[i].data_ptr() for i in range(2)]
    with torch.inference_mode():  # and back: a normal buffer is written inside, no new one needed
        assert torch.equal(ens.predict(x)[0], inside)
    assert [ens._buffers_by_layer[i].data_ptr() for i in range(2)] == ptrs


def test_member_groups_keep_the_row_order_within_each_member_at_scale():
    # 10 000 rows: torch's unstable sort reorders equal keys at this size
    member = torch.randint(0, 3, (10_000,), generator=torch.Generator().manual_seed(0))
    idx, valid = member_groups(member, 3)
    for m in range(3):
        rows = idx[m][valid[m]]
        assert torch.all(rows[1:] > rows[:-1]) and torch.all(member[rows] == m)
    assert int(valid.sum()) == 10_000
