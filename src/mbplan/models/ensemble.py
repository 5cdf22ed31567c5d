"""Probabilistic ensemble of neural networks (PETS, Chua et al. 2018), and the single MLP.

All E members are evaluated in one batched forward: layer weights are stacked
``(E, d_in, d_out)`` and applied with ``baddbmm``, so there is no Python loop over
members. Each member outputs the mean and log-variance of the (normalised) target; the
log-variance is squashed between learned soft bounds,
``logvar = max - softplus(max - raw)``, ``logvar = min + softplus(logvar - min)``
(PETS appendix A.1), and the bounds themselves are pulled together by a small penalty
in the loss. Inputs and targets are normalised with statistics of the training data.

Prediction (no gradient) runs a separate path that writes every layer into a buffer
kept between calls and applies the activation in place: on a CPU, allocating fresh
multi-megabyte tensors (and faulting their pages in) cost more than the arithmetic.
It can also run in bfloat16 (``inference_dtype``), which uses the AMX units of recent
Intel CPUs; ``benchmarks/models.py`` measures the speed and the error.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbplan.models.base import DynamicsModel, Regressor, check_xy
from mbplan.types import in_dtype

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
#: In-place versions, used by the inference path, which writes into reused buffers.
INPLACE_ACTIVATIONS = {
    "silu": lambda t: F.silu(t, inplace=True),
    "relu": torch.relu_,
    "tanh": torch.tanh_,
    "elu": lambda t: F.elu(t, inplace=True),
}


class ProbabilisticEnsemble(nn.Module, Regressor):
    """E independent MLPs ``in_dim -> out_dim`` trained on bootstraps of the data.

    Args:
        in_dim: input size.
        out_dim: target size.
        num_members: E (PETS: 5).
        hidden: width of each hidden layer (PETS: 200).
        depth: number of hidden layers (PETS: 3 for the cart-pole, 4 elsewhere).
        activation: ``"silu"`` (swish, as in PETS), ``"relu"``, ``"tanh"`` or ``"elu"``.
        probabilistic: predict a variance and train by Gaussian NLL; if False the
            members are deterministic, trained by MSE, and report zero variance.
        num_elites: members kept for prediction after fitting, ranked on the holdout
            set (default: all).
        seed: seed for the weight initialisation (None: 0).
        device: parameter device.
        dtype: parameter dtype.
        inference_dtype: dtype of :meth:`predict`'s forward (default: ``dtype``);
            ``torch.bfloat16`` trades about 0.3% of a next-state std for speed.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        num_members: int = 5,
        hidden: int = 200,
        depth: int = 3,
        activation: str = "silu",
        *,
        probabilistic: bool = True,
        num_elites: int | None = None,
        seed: int | None = 0,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        inference_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if in_dim < 1 or out_dim < 1 or num_members < 1 or hidden < 1 or depth < 0:
            raise ValueError(
                f"need in_dim, out_dim, num_members, hidden >= 1 and depth >= 0; got "
                f"{in_dim}, {out_dim}, {num_members}, {hidden}, {depth}"
            )
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(ACTIVATIONS)}")
        if num_elites is not None and not 1 <= num_elites <= num_members:
            raise ValueError(f"num_elites must be in [1, {num_members}], got {num_elites}")
        self.in_dim, self.out_dim, self.num_members = int(in_dim), int(out_dim), int(num_members)
        self.probabilistic = probabilistic
        self.num_elites = num_elites
        self.act = ACTIVATIONS[activation]()
        self.activation = activation
        self.inference_dtype = inference_dtype
        self._cast: list[tuple[Tensor, Tensor]] | None = None  # weights in inference_dtype
        self._buffers_by_layer: dict[int, Tensor] = {}
        #: Adam's state after the last fit, continued by the next one (and checkpointed).
        self.optimizer_state: dict[str, Any] | None = None
        g = torch.Generator().manual_seed(0 if seed is None else int(seed))
        sizes = [in_dim] + [hidden] * depth + [out_dim * (2 if probabilistic else 1)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(sizes[:-1], sizes[1:], strict=True):
            # PETS: truncated normal with std 1 / (2 sqrt(d_in)).
            w = torch.empty(num_members, d_in, d_out)
            nn.init.trunc_normal_(w, std=1.0 / (2.0 * math.sqrt(d_in)), a=-1.0 / math.sqrt(d_in),
                                  b=1.0 / math.sqrt(d_in), generator=g)  # fmt: skip
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(num_members, 1, d_out)))
        self._pairs = list(zip(self.weights, self.biases, strict=True))
        self.max_logvar = nn.Parameter(torch.full((1, 1, out_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, 1, out_dim), -10.0))
        self.register_buffer("x_mean", torch.zeros(in_dim))
        self.register_buffer("x_std", torch.ones(in_dim))
        self.register_buffer("y_mean", torch.zeros(out_dim))
        self.register_buffer("y_std", torch.ones(out_dim))
        self.x_mean: Tensor
        self.x_std: Tensor
        self.y_mean: Tensor
        self.y_std: Tensor
        self._elites: list[int] = list(range(num_members))
        self.to(device=device, dtype=dtype)

    # ---------------------------------------------------------------- forward
    def forward(self, x_norm: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised mean and log-variance ``(E, B, out)`` from normalised ``(E, B, in)``."""
        h = x_norm
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self.act(h)
        if not self.probabilistic:
            return h, torch.full_like(h, -math.inf)
        mean, raw = h[..., : self.out_dim], h[..., self.out_dim :]
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def _as_members(self, x: Tensor) -> Tensor:
        if x.ndim == 2:
            return x.unsqueeze(0).expand(self.num_members, -1, -1)
        if x.ndim == 3 and x.shape[0] == self.num_members:
            return x
        raise ValueError(
            f"inputs must be (B, {self.in_dim}) or ({self.num_members}, B, {self.in_dim}), "
            f"got {tuple(x.shape)}"
        )

    def set_inference_dtype(self, dtype: torch.dtype | None) -> None:
        """:meth:`predict`'s forward dtype from now on (None: the weights' own)."""
        self.inference_dtype = dtype
        self._cast = None

    def _apply(self, fn: Any, recurse: bool = True) -> Any:
        """As ``nn.Module._apply`` (``to``, ``cuda``, ...), listing the layers again."""
        out = super()._apply(fn, recurse)
        self._pairs = list(zip(self.weights, self.biases, strict=True))
        self._cast = None
        return out

    def _inference_weights(self) -> list[tuple[Tensor, Tensor]]:
        """Each layer's ``(weight, bias)`` for :meth:`_infer`, which runs without autograd:
        the parameters themselves, listed once (a ``ParameterList``'s indexing costs
        microseconds, eight times a forward), or their copies in ``inference_dtype``.
        :meth:`forward`, the path autograd and ``torch.func`` see, reads the
        ``ParameterList``s as a module's forward does."""
        dtype = self.inference_dtype
        if dtype is None or dtype == self._pairs[0][0].dtype:
            return self._pairs
        if self._cast is None:
            self._cast = [(w.detach().to(dtype), b.detach().to(dtype)) for w, b in self._pairs]
        return self._cast

    def _buffer(self, layer: int, shape: tuple[int, ...], like: Tensor) -> Tensor:
        buf = self._buffers_by_layer.get(layer)
        if (
            buf is None or buf.shape != shape or buf.dtype != like.dtype or buf.device != like.device
            # a buffer made under inference mode (a planner's) cannot be written outside it
            or (buf.is_inference() and not torch.is_inference_mode_enabled())
        ):  # fmt: skip
            buf = torch.empty(shape, dtype=like.dtype, device=like.device)
            self._buffers_by_layer[layer] = buf
        return buf

    @torch.no_grad()
    def forward_no_grad(self, x_norm: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`forward`'s numbers without autograd, in the weights' own dtype, into the
        buffers :meth:`predict` reuses (so the mean is overwritten by the next call)."""
        return self._infer(x_norm, self._pairs)

    def _infer(self, x_norm: Tensor, weights: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
        """:meth:`forward` without autograd, into reused buffers, through ``weights`` (each
        layer's ``(weight, bias)``, in their dtype: :meth:`_inference_weights`' for
        :meth:`predict`, the parameters themselves for :meth:`forward_no_grad`).

        The mean it returns is a view of the last layer's buffer, which the next call
        overwrites: its caller reads it at once."""
        h = in_dtype(x_norm, weights[0][0].dtype)
        act_ = INPLACE_ACTIVATIONS[self.activation]
        last = len(weights) - 1
        for i, (w, b) in enumerate(weights):
            out = self._buffer(i, (h.shape[0], h.shape[1], w.shape[-1]), h)
            torch.baddbmm(b, h, w, out=out)
            if i < last:
                act_(out)
            h = out
        h = in_dtype(h, self.max_logvar.dtype)
        if not self.probabilistic:
            return h, torch.full_like(h, -math.inf)
        raw = h[..., self.out_dim :]
        max_logvar, min_logvar = self.max_logvar, self.min_logvar
        logvar = max_logvar - F.softplus(max_logvar - raw)
        logvar = min_logvar + F.softplus(logvar - min_logvar)
        return h[..., : self.out_dim], logvar

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Denormalised mean and variance ``(E, B, out)``; no gradient."""
        xe = self._as_members(in_dtype(x, self.x_mean.dtype))
        if xe.shape[-1] != self.in_dim:
            raise ValueError(f"inputs must have {self.in_dim} features, got {xe.shape[-1]}")
        y_std = self.y_std
        with torch.no_grad():
            mean_n, logvar_n = self._infer((xe - self.x_mean) / self.x_std, self._inference_weights())
            mean = mean_n * y_std + self.y_mean  # a new tensor: the buffer's view is read here
            var = torch.exp(logvar_n) * y_std.square()
        return mean, var

    def load_state_dict(self, *args: Any, **kwargs: Any) -> Any:
        """As :meth:`torch.nn.Module.load_state_dict`, refreshing the inference weights."""
        self._cast = None
        return super().load_state_dict(*args, **kwargs)

    @property
    def elites(self) -> list[int]:
        """Members ranked best on the last fit's holdout set (all before fitting)."""
        return list(self._elites)

    def checkpoint(self) -> dict[str, Any]:
        """Weights, normalisers, elites and optimiser state, for :meth:`restore`."""
        return {"state": self.state_dict(), "elites": self.elites, "optimizer": self.optimizer_state}

    def restore(self, ckpt: dict[str, Any]) -> None:
        """Load what :meth:`checkpoint` returned."""
        self.load_state_dict(ckpt["state"])
        self._elites = list(ckpt["elites"])
        self.optimizer_state = ckpt["optimizer"]

    def set_elites(self, holdout_mse: Tensor) -> None:
        """Keep the ``num_elites`` members with the lowest holdout MSE ``(E,)``."""
        k = self.num_elites or self.num_members
        self._elites = sorted(torch.argsort(holdout_mse)[:k].tolist())

    def set_normalizers(self, x: Tensor, y: Tensor) -> None:
        """Fit input and target normalisation to training data ``(n, in)``, ``(n, out)``."""
        for name, data in (("x", x), ("y", y)):
            mean = data.mean(dim=0)
            std = data.std(dim=0, unbiased=False)
            std = torch.where(std < 1e-6, torch.ones_like(std), std)
            getattr(self, f"{name}_mean").copy_(mean)
            getattr(self, f"{name}_std").copy_(std)

    def loss(self, x_norm: Tensor, y_norm: Tensor) -> tuple[Tensor, Tensor]:
        """Training loss and per-member MSE, on normalised ``(E, b, .)`` batches.

        Gaussian NLL ``mean((mu - y)^2 / var + log var)`` summed over members, plus
        ``0.01 (sum max_logvar - sum min_logvar)``; MSE for deterministic members.
        """
        mean, logvar = self(x_norm)
        sq = (mean - y_norm) ** 2
        mse = sq.mean(dim=(1, 2))
        if not self.probabilistic:
            return mse.sum(), mse.detach()
        nll = (sq * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
        return nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum()), mse.detach()

    def fit(self, x: Tensor, y: Tensor, **kwargs: Any) -> Any:
        """Train on ``(n, in)`` inputs and ``(n, out)`` targets.

        Keyword arguments are :class:`mbplan.training.TrainConfig` fields.
        """
        from mbplan.training import TrainConfig, train_ensemble

        check_xy(x, y, self.in_dim, self.out_dim)
        self._cast = None
        try:
            return train_ensemble(self, x, y, TrainConfig(**kwargs))
        finally:
            self._cast = None


class MLPModel(ProbabilisticEnsemble):
    """A single deterministic network: the lecture's "one confident curve".

    It reports zero variance everywhere, so it has no way to say "I don't know".
    Arguments as :class:`ProbabilisticEnsemble` (without members or variance).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 200, depth: int = 3, **kwargs: Any) -> None:
        super().__init__(in_dim, out_dim, 1, hidden, depth, probabilistic=False, **kwargs)


def ensemble_dynamics(
    task: Any,
    obs_dim: int,
    act_dim: int,
    *,
    members: int,
    hidden: int,
    depth: int,
    seed: int,
    device: str | torch.device,
    num_elites: int | None = None,
    inference_dtype: torch.dtype | None = None,
) -> tuple[ProbabilisticEnsemble, DynamicsModel]:
    """A task's learned dynamics: a :class:`ProbabilisticEnsemble` over
    ``[task.preprocess(state), action]`` predicting the state change (PETS's, MBPO's and
    vmpc's model).

    Args:
        task: gives ``feature_dim(obs_dim)`` and ``preprocess``.
        obs_dim: nx.
        act_dim: nu.
        members: E.
        hidden: units per hidden layer.
        depth: hidden layers.
        seed: the weights' and bootstraps' seed.
        device: where it computes.
        num_elites: members used by trajectory sampling (all when None).
        inference_dtype: :meth:`ProbabilisticEnsemble.predict`'s dtype (None: float32).

    Returns:
        ``(ensemble, model)``: the ensemble, and the dynamics model around it.
    """
    ensemble = ProbabilisticEnsemble(
        task.feature_dim(obs_dim) + act_dim, obs_dim, members, hidden, depth,
        num_elites=num_elites, seed=seed, device=device, inference_dtype=inference_dtype,
    )  # fmt: skip
    return ensemble, DynamicsModel(ensemble, obs_dim, act_dim, preprocess=task.preprocess)


def member_groups(member: Tensor, num_members: int) -> tuple[Tensor, Tensor]:
    """Rows grouped by ensemble member, so one batched forward serves all of them.

    Row ``i`` is to go through member ``member[i]``. Each member's rows are gathered,
    in their order, into row ``m`` of an ``(E, per)`` index, ``per`` the largest
    group; shorter groups are padded with row 0, marked invalid. Then
    ``x[idx]`` is the ensemble's ``(E, per, nx)`` input and ``out[idx[valid]] =
    y[valid]`` puts its outputs back in row order. Used by PETS's trajectory sampling
    and MBPO's branched rollouts.

    Args:
        member: ``(B,)`` long, the member of each row, in ``[0, num_members)``.
        num_members: E.

    Returns:
        ``idx (E, per)`` long and ``valid (E, per)`` bool, on ``member``'s device.
    """
    order = torch.argsort(member, stable=True)
    counts = torch.bincount(member, minlength=num_members)
    per = int(counts.max())
    starts = torch.cumsum(counts, 0) - counts
    sorted_member = member[order]
    pos = torch.arange(member.numel(), device=member.device) - starts[sorted_member]
    idx = torch.zeros(num_members, per, dtype=torch.long, device=member.device)
    valid = torch.zeros(num_members, per, dtype=torch.bool, device=member.device)
    idx[sorted_member, pos] = order
    valid[sorted_member, pos] = True
    return idx, valid
