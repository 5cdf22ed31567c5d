"""What a learned model is: a regressor with per-member mean and variance, and the
dynamics model that wraps one.

A *regressor* maps inputs ``(B, in)`` to a mean and a variance per ensemble member,
``(E, B, out)`` each. For an ensemble, the two kinds of uncertainty the lecture names
come straight from those (PETS, Chua et al. 2018):

- aleatoric = the mean over members of their predicted variances (the world's noise);
- epistemic = the variance over members of their predicted means (our ignorance,
  which shrinks with data and grows away from it).

A :class:`DynamicsModel` turns a regressor into ``(state, action) -> next state``:
it builds the inputs (with an optional observation preprocessing such as angles to
sin/cos), predicts the state *difference*, and adds it back.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mbplan.types import in_dtype


def decompose_uncertainty(mean: Tensor, var: Tensor) -> tuple[Tensor, Tensor]:
    """Aleatoric and epistemic variance of an ensemble's predictions.

    Args:
        mean: ``(E, B, d)`` member means.
        var: ``(E, B, d)`` member variances.

    Returns:
        ``(aleatoric, epistemic)``, each ``(B, d)``: the mean of ``var`` over members
        and the (population) variance of ``mean`` over members.
    """
    if mean.shape != var.shape or mean.ndim != 3:
        raise ValueError(
            f"mean and var must both be (E, B, d), got {tuple(mean.shape)} and {tuple(var.shape)}"
        )
    return var.mean(dim=0), mean.var(dim=0, unbiased=False)


class Regressor(ABC):
    """An ensemble of ``num_members`` regressors from ``in_dim`` to ``out_dim``."""

    in_dim: int
    out_dim: int
    num_members: int

    @abstractmethod
    def fit(self, x: Tensor, y: Tensor, **kwargs: Any) -> Any:
        """Fit to inputs ``(n, in)`` and targets ``(n, out)``; returns training metrics."""

    @abstractmethod
    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance ``(E, B, out)`` for ``x`` of shape ``(B, in)`` (every member
        sees every row) or ``(E, B, in)`` (member ``e`` sees ``x[e]``)."""

    @property
    def elites(self) -> list[int]:
        """Members to use for prediction (all unless a holdout chose fewer)."""
        return list(range(self.num_members))


def check_xy(x: Tensor, y: Tensor, in_dim: int, out_dim: int) -> None:
    """Refuse training data of the wrong shape or with NaN / inf, naming the problem."""
    if x.ndim != 2 or x.shape[1] != in_dim:
        raise ValueError(f"inputs must have shape (n, {in_dim}), got {tuple(x.shape)}")
    if y.ndim != 2 or y.shape[1] != out_dim or y.shape[0] != x.shape[0]:
        raise ValueError(f"targets must have shape ({x.shape[0]}, {out_dim}), got {tuple(y.shape)}")
    if x.shape[0] < 2:
        raise ValueError(f"need at least 2 training rows, got {x.shape[0]}")
    for name, t in (("inputs", x), ("targets", y)):
        bad = ~torch.isfinite(t)
        if bad.any():
            rows = torch.nonzero(bad.any(dim=1)).flatten()[:5].tolist()
            raise ValueError(f"training {name} hold NaN or inf (rows {rows}...)")


Preprocess = Callable[[Tensor], Tensor]


class SequenceModel(ABC):
    """A model that rolls whole action sequences at once (e.g. the MuJoCo simulator);
    MPC scores through it with :class:`~mbplan.rollout.SequenceRolloutCost`."""

    @abstractmethod
    def rollout_sequences(self, state: Tensor, actions: Tensor) -> Tensor:
        """Every visited state ``(N, H, nx)`` of actions ``(N, H, nu)`` from ``state (nx,)``."""


class DynamicsModel:
    """A learned ``f(state, action) -> next_state`` around a :class:`Regressor`.

    The regressor sees ``[preprocess(state), action]`` and predicts
    ``next_state - state``; predictions add the state back (variances are unchanged).

    Args:
        regressor: any :class:`Regressor` with ``in_dim = feature_dim + action_dim``
            and ``out_dim = obs_dim``.
        obs_dim: nx.
        action_dim: nu.
        preprocess: maps ``(B, nx)`` states to ``(B, feature_dim)`` inputs (default:
            identity), e.g. an angle to its sin and cos.
    """

    def __init__(
        self, regressor: Regressor, obs_dim: int, action_dim: int, preprocess: Preprocess | None = None
    ) -> None:
        self.regressor = regressor
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.preprocess = preprocess
        if regressor.out_dim != self.obs_dim:
            raise ValueError(f"regressor predicts {regressor.out_dim} outputs, the state has {obs_dim}")

    @property
    def num_members(self) -> int:
        """E."""
        return self.regressor.num_members

    @property
    def elites(self) -> list[int]:
        """Members used by trajectory sampling."""
        return self.regressor.elites

    def inputs(self, state: Tensor, action: Tensor) -> Tensor:
        """Regressor inputs ``(..., in)`` from states ``(..., nx)`` and actions ``(..., nu)``."""
        if state.shape[-1] != self.obs_dim:
            raise ValueError(
                f"state must have {self.obs_dim} entries in its last dimension, got {tuple(state.shape)}"
            )
        if action.shape[-1] != self.action_dim:
            raise ValueError(
                f"action must have {self.action_dim} entries in its last dimension, got {tuple(action.shape)}"
            )
        feats = state if self.preprocess is None else self.preprocess(state)
        return torch.cat([feats, in_dtype(action, feats.dtype)], dim=-1)

    def fit(self, obs: Any, action: Any, next_obs: Any, **kwargs: Any) -> Any:
        """Fit on transitions (arrays or tensors, batch-first); kwargs go to the regressor."""
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        u = torch.as_tensor(np.asarray(action), dtype=torch.float32).reshape(len(x), -1)
        nx = torch.as_tensor(np.asarray(next_obs), dtype=torch.float32)
        return self.regressor.fit(self.inputs(x, u), nx - x, **kwargs)

    def fit_buffer(self, buffer: Any, **kwargs: Any) -> Any:
        """Fit on every transition of a :class:`~mbplan.buffer.ReplayBuffer`."""
        data = buffer.get()
        return self.fit(data.obs, data.action, data.next_obs, **kwargs)

    def predict(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Next-state mean and variance ``(E, B, nx)``; every member sees every row.

        ``state`` and ``action`` may also be ``(E, B, .)``: member ``e`` sees row block ``e``.
        """
        mean, var = self.regressor.predict(self.inputs(state, action))
        base = state if state.ndim == 3 else state.unsqueeze(0)
        return mean + in_dtype(base, mean.dtype), var

    def __call__(self, state: Tensor, action: Tensor) -> Tensor:
        """Deterministic next state ``(B, nx)``: the mean over elite members."""
        mean, _ = self.predict(state, action)
        return mean[self.elites].mean(dim=0)
