"""Fitting ensembles: Adam with weight decay, bootstraps, holdout early stopping.

Each member trains on its own bootstrap resample of the training split (PETS); every
epoch the holdout split scores each member, training stops once the watched score
(``stop_on``: the mean holdout NLL of probabilistic members, or the mean holdout MSE;
deterministic members always the MSE) has not improved for ``patience`` epochs, and
the best weights are restored. An improvement resets the patience only when it beats
the score of the last one that did by ``min_improvement`` (relative), so a fit that
creeps down by hundredths of a percent per epoch stops; the weights restored are still
the lowest-scoring ones seen. With ``improvement="member"`` the rule is MBPO's code's
instead: each member keeps its own best holdout MSE and its own weights at it, an epoch
counts as an improvement when any member beats its own best by ``min_improvement``, and
each member's best weights are restored (the log-variance bounds, shared by the
members, stay as trained unless there is one member). ``max_holdout`` caps the holdout
rows (MBPO's code: 5 000). The members with the lowest holdout MSE become the elites.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from mbplan.fused_adam import FusedAdamStep

#: The holdout scores early stopping can watch (:attr:`TrainConfig.stop_on`).
STOP_ON = ("nll", "mse")
#: How an epoch's holdout scores count as an improvement (:attr:`TrainConfig.improvement`).
IMPROVEMENT = ("mean", "member")


@dataclass
class TrainConfig:
    """Settings of :func:`train_ensemble`.

    Attributes:
        epochs: the most passes over the data.
        batch_size: rows per member per step.
        lr: Adam's learning rate.
        weight_decay: L2 penalty on all weights.
        holdout_ratio: fraction of the rows kept out for early stopping and elites.
        patience: epochs without holdout improvement before stopping.
        min_improvement: the relative drop of the watched score below the last
            counted improvement that resets patience (0: any drop).
        stop_on: the holdout score early stopping watches: ``"nll"`` (probabilistic
            members' Gaussian NLL, which also scores the variance head) or ``"mse"``
            (the mean's error alone; always used for deterministic members).
        improvement: ``"mean"``: the members' mean score must drop; ``"member"``:
            any member's own holdout MSE must drop below its own best (MBPO's code),
            and each member's best weights are restored.
        max_holdout: the most holdout rows (``None``: no cap).
        bootstrap: resample the training rows per member (with replacement).
        seed: seed of the split, bootstraps and minibatch order.
        progress: show a progress bar.
    """

    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 5e-5
    holdout_ratio: float = 0.1
    patience: int = 10
    min_improvement: float = 0.0
    stop_on: str = "nll"
    improvement: str = "mean"
    max_holdout: int | None = None
    bootstrap: bool = True
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.patience < 1:
            raise ValueError(f"invalid training settings: {self}")
        if not 0.0 <= self.min_improvement < 1.0:
            raise ValueError(f"min_improvement must be in [0, 1), got {self.min_improvement}")
        if not 0.0 <= self.holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in [0, 1), got {self.holdout_ratio}")
        if self.stop_on not in STOP_ON:
            raise ValueError(f"stop_on must be 'nll' or 'mse', got {self.stop_on!r}")
        if self.improvement not in IMPROVEMENT:
            raise ValueError(f"improvement must be 'mean' or 'member', got {self.improvement!r}")
        if self.max_holdout is not None and self.max_holdout < 1:
            raise ValueError(f"max_holdout must be >= 1 or None, got {self.max_holdout}")


@dataclass
class TrainingMetrics:
    """Per-epoch figures of a fit (losses on normalised targets).

    Attributes:
        train_loss: mean training loss (NLL, or MSE for deterministic members).
        train_mse: mean training MSE over members.
        holdout_nll: mean holdout Gaussian NLL over members (nan for deterministic).
        holdout_mse: mean holdout MSE over members.
        best_epoch: the epoch whose weights were restored.
        member_holdout_mse: per member, at the best epoch.
    """

    train_loss: list[float] = field(default_factory=list)
    train_mse: list[float] = field(default_factory=list)
    holdout_nll: list[float] = field(default_factory=list)
    holdout_mse: list[float] = field(default_factory=list)
    best_epoch: int = -1
    member_holdout_mse: list[float] = field(default_factory=list)

    @property
    def epochs_run(self) -> int:
        """Epochs actually trained."""
        return len(self.train_loss)


def _holdout_scores(model: Any, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Per-member MSE and NLL ``(E,)`` on normalised holdout data ``(n, .)``.

    The forward is the prediction path's in the weights' own dtype: the same products
    and activations as ``model(x)``, written into buffers kept between epochs instead
    of a fresh ``(E, n, hidden)`` tensor per layer (a tenth of an epoch at MBPO's sizes
    went to those)."""
    with torch.no_grad():
        xe = x.unsqueeze(0).expand(model.num_members, -1, -1)
        mean, logvar = model.forward_no_grad(xe)
        sq = (mean - y) ** 2
        mse = sq.mean(dim=(1, 2))
        if model.probabilistic:
            nll = (sq * torch.exp(-logvar) + logvar + math.log(2 * math.pi)).mean(dim=(1, 2)) / 2
        else:
            nll = torch.full_like(mse, math.nan)
    return mse, nll


def _stacked(t: Tensor, e: int) -> bool:
    """Whether a state entry holds one slice per member along its first dimension.

    With one member, every entry of that shape is the member's (the shared log-variance
    bounds included, ``(1, 1, out)``), so it too restores its best under the member rule."""
    return t.ndim >= 2 and t.shape[0] == e


def _copy_members(model: Any, state: dict[str, Tensor], members: Tensor) -> None:
    """Copy the members flagged in ``members (E,)`` from ``model`` into ``state`` in place."""
    e = members.numel()
    for key, value in model.state_dict().items():
        if _stacked(value, e):
            rows = members.to(value.device)
            state[key][rows] = value[rows].detach()


def train_ensemble(model: Any, x: Tensor, y: Tensor, config: TrainConfig) -> TrainingMetrics:
    """Fit a :class:`~mbplan.models.ensemble.ProbabilisticEnsemble` to ``x (n, in)``, ``y (n, out)``.

    The Adam state is kept on the model (``model.optimizer_state``) and continued by
    the next fit, as a learning loop that refits every episode expects.

    Returns:
        The per-epoch metrics; the model holds the best weights, its normalisers and
        its elites afterwards.
    """
    device, dtype = model.x_mean.device, model.x_mean.dtype
    x, y = x.to(device, dtype), y.to(device, dtype)
    g = torch.Generator().manual_seed(config.seed)
    n = x.shape[0]
    perm = torch.randperm(n, generator=g)
    n_hold = int(round(n * config.holdout_ratio)) if n >= 10 else 0
    if config.max_holdout is not None:
        n_hold = min(n_hold, config.max_holdout)
    hold_idx, train_idx = perm[:n_hold].to(device), perm[n_hold:].to(device)
    model.set_normalizers(x[train_idx], y[train_idx])
    xn, yn = (x - model.x_mean) / model.x_std, (y - model.y_mean) / model.y_std
    n_train, e = train_idx.numel(), model.num_members
    if config.bootstrap and e > 1:
        member_rows = train_idx[torch.randint(0, n_train, (e, n_train), generator=g).to(device)]
    else:
        member_rows = train_idx.unsqueeze(0).expand(e, -1)
    # fused: one kernel per step for all the members' tensors instead of a dozen small
    # ops per tensor (~10% of an epoch at MBPO's sizes); the same Adam arithmetic, called
    # directly on the gradients autograd returns (Adam.step's bookkeeping and zeroing the
    # .grad fields cost ~0.5 ms a batch), never flushing a moment: Adam.step's numbers
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True)
    if getattr(model, "optimizer_state", None) is not None:
        opt.load_state_dict(model.optimizer_state)
        opt.param_groups[0]["fused"] = True  # a state saved before fusing carries its own flag
    unused = () if model.probabilistic else (model.max_logvar, model.min_logvar)  # not in an MSE loss
    params = [p for p in model.parameters() if all(p is not u for u in unused)]
    adam = FusedAdamStep(opt, flush_every=None, params=params)
    metrics = TrainingMetrics()
    best_score, best_state, since_counted = math.inf, copy.deepcopy(model.state_dict()), 0
    counted = math.inf  # the score of the last improvement that reset patience
    best_member_mse = torch.zeros(e)
    per_member = config.improvement == "member"
    member_best = torch.full((e,), math.inf)  # "member": each member's own best holdout MSE
    bar = tqdm(range(config.epochs), desc="fit model", leave=False, disable=not config.progress)
    for epoch in bar:
        model.train()
        order = torch.argsort(torch.rand(e, n_train, generator=g), dim=1).to(device)
        rows = torch.gather(member_rows, 1, order)
        losses, mses = [], []
        for start in range(0, n_train, config.batch_size):
            idx = rows[:, start : start + config.batch_size]
            flat = idx.reshape(-1)  # one gather per tensor (advanced indexing is ~4x slower)
            loss, mse = model.loss(
                xn.index_select(0, flat).view(*idx.shape, -1), yn.index_select(0, flat).view(*idx.shape, -1)
            )
            adam.apply(list(torch.autograd.grad(loss, params)))
            losses.append(float(loss.detach()) / e)
            mses.append(float(mse.mean()))
        model.eval()
        metrics.train_loss.append(sum(losses) / len(losses))
        metrics.train_mse.append(sum(mses) / len(mses))
        if n_hold:
            member_mse, member_nll = _holdout_scores(model, xn[hold_idx], yn[hold_idx])
        else:
            member_mse, member_nll = torch.tensor([metrics.train_mse[-1]] * e), torch.full((e,), math.nan)
        metrics.holdout_mse.append(float(member_mse.mean()))
        metrics.holdout_nll.append(float(member_nll.mean()))
        use_nll = config.stop_on == "nll" and model.probabilistic and n_hold
        score = metrics.holdout_nll[-1] if use_nll else metrics.holdout_mse[-1]
        bar.set_postfix(holdout_mse=f"{score:.4f}")
        if per_member:
            current = member_mse.detach().cpu()
            gain = (member_best - current) / member_best  # inf -> nan on the first epoch
            better = torch.where(torch.isfinite(member_best), gain > config.min_improvement, True)
            if bool(better.any()):
                _copy_members(model, best_state, better)
                member_best = torch.where(better, current, member_best)
                best_member_mse, metrics.best_epoch = member_best.clone(), epoch
            improved = bool(better.any())
        else:
            if score < best_score - 1e-6:
                best_score, metrics.best_epoch = score, epoch
                best_state = copy.deepcopy(model.state_dict())
                best_member_mse = member_mse.detach().cpu()
            margin = max(1e-6, config.min_improvement * abs(counted)) if math.isfinite(counted) else 0.0
            improved = score < counted - margin
            if improved:
                counted = score
        if improved:
            since_counted = 0
        else:
            since_counted += 1
            if since_counted >= config.patience:
                break
    bar.close()
    if per_member:  # each member's best weights; what is not per member stays as trained
        final = model.state_dict()
        best_state = {k: v if _stacked(v, e) else final[k] for k, v in best_state.items()}
    model.load_state_dict(best_state)
    model.optimizer_state = copy.deepcopy(FusedAdamStep.state_dict(opt))  # a counter per parameter
    model.set_elites(best_member_mse)
    metrics.member_holdout_mse = best_member_mse.tolist()
    return metrics
