"""A replay buffer of transitions, with seeded sampling, bootstraps and exact save/load.

Stored as numpy arrays (the Gymnasium boundary); models convert batches to tensors.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FIELDS = ("obs", "action", "next_obs", "reward", "terminated", "truncated")


@dataclass
class TransitionBatch:
    """A batch of transitions, each field batch-first.

    Attributes:
        obs: ``(B, nx)``.
        action: ``(B, nu)``.
        next_obs: ``(B, nx)``.
        reward: ``(B,)``.
        terminated: ``(B,)`` bool.
        truncated: ``(B,)`` bool.
    """

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def apply(self, fn: Callable[..., np.ndarray], *others: TransitionBatch) -> TransitionBatch:
        """A batch whose every field is ``fn`` of this batch's field and the same field
        of each of ``others`` (``batch.apply(lambda a: a[:8])``, ``a.apply(f, b)``)."""
        return TransitionBatch(*(fn(*(getattr(t, f) for t in (self, *others))) for f in FIELDS))


class ReplayBuffer:
    """A ring buffer of transitions.

    Args:
        obs_dim: nx.
        action_dim: nu.
        capacity: the most transitions kept; the oldest are overwritten past it.
        seed: seed of the buffer's own generator (sampling and bootstraps).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, capacity: int = 1_000_000, seed: int | None = None
    ) -> None:
        if obs_dim < 1 or action_dim < 0 or capacity < 1:
            raise ValueError(
                f"need obs_dim >= 1, action_dim >= 0, capacity >= 1; got {obs_dim}, {action_dim}, {capacity}"
            )
        self.obs_dim, self.action_dim, self.capacity = int(obs_dim), int(action_dim), int(capacity)
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.truncated = np.zeros(capacity, dtype=bool)
        self._next = 0
        self._size = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        obs: Any,
        action: Any,
        next_obs: Any,
        reward: float,
        terminated: bool = False,
        truncated: bool = False,
    ) -> None:
        """Add one transition; refuses NaN or inf and wrong shapes with a named error."""
        self.add_batch(
            np.asarray(obs, dtype=np.float32).reshape(1, -1),
            np.asarray(action, dtype=np.float32).reshape(1, -1),
            np.asarray(next_obs, dtype=np.float32).reshape(1, -1),
            np.asarray([reward], dtype=np.float32),
            np.asarray([terminated], dtype=bool),
            np.asarray([truncated], dtype=bool),
        )

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        next_obs: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        """Add ``B`` transitions at once (batch-first arrays)."""
        obs = np.asarray(obs, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32).reshape(len(obs), -1)
        next_obs = np.asarray(next_obs, dtype=np.float32)
        reward = np.asarray(reward, dtype=np.float32).reshape(-1)
        terminated = np.asarray(terminated, dtype=bool).reshape(-1)
        truncated = np.asarray(truncated, dtype=bool).reshape(-1)
        b = len(obs)
        shapes = {
            "obs": (obs.shape, (b, self.obs_dim)),
            "action": (action.shape, (b, self.action_dim)),
            "next_obs": (next_obs.shape, (b, self.obs_dim)),
            "reward": (reward.shape, (b,)),
            "terminated": (terminated.shape, (b,)),
            "truncated": (truncated.shape, (b,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"transition field {name!r} has shape {got}, expected {want}")
        for name, arr in (("obs", obs), ("action", action), ("next_obs", next_obs), ("reward", reward)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"transition refused: {name} holds NaN or inf")
        idx = (self._next + np.arange(b)) % self.capacity
        self.obs[idx], self.action[idx], self.next_obs[idx] = obs, action, next_obs
        self.reward[idx], self.terminated[idx], self.truncated[idx] = reward, terminated, truncated
        self._next = int((self._next + b) % self.capacity)
        self._size = int(min(self.capacity, self._size + b))

    def _order(self) -> np.ndarray:
        """Indices of the stored transitions, oldest first."""
        if self._size < self.capacity:
            return np.arange(self._size)
        return (self._next + np.arange(self.capacity)) % self.capacity

    def get(self, indices: np.ndarray | None = None) -> TransitionBatch:
        """The transitions at ``indices`` (positions, oldest first), or all of them (copies)."""
        if indices is None:
            idx = self._order()
        else:  # the slots of those positions only: sampling costs the batch, not the capacity
            idx = np.asarray(indices)
            if idx.size and (idx.min() < -self._size or idx.max() >= self._size):
                raise IndexError(
                    f"positions must be in [-{self._size}, {self._size}), got {idx.min()}..{idx.max()}"
                )
            idx = self._slots(idx)
        return TransitionBatch(*(getattr(self, f)[idx] for f in FIELDS))  # fancy indexing copies

    def _slots(self, positions: np.ndarray) -> np.ndarray:
        """The array slots of positions (oldest first; negatives count from the newest)."""
        idx = np.asarray(positions) % self._size
        if self._size == self.capacity and self._next:
            idx = (idx + self._next) % self.capacity
        return idx

    def n_step(
        self, positions: np.ndarray, n: int, gamma: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``n``-step returns from the transitions at ``positions``, in the order they were added.

        From position ``p`` the steps ``p, p + 1, ...`` are summed while they belong to
        the same episode: the sum stops after a step that ended it (terminated or
        truncated), after ``n`` steps, or at the newest transition (an episode still
        running). Transitions must have been added in the order they happened.

        Args:
            positions: ``(B,)`` in ``[0, len)``, oldest first.
            n: the most steps summed, ``>= 1``.
            gamma: the discount.

        Returns:
            ``obs (B, nx)`` at ``p``; ``reward (B,)`` = ``sum_{k<m} gamma^k r_{p+k}``;
            ``next_obs (B, nx)``, the observation after the last summed step; and
            ``discount (B,)`` = ``gamma^m``, or 0 where the last summed step terminated
            (so the target is ``reward + discount * V(next_obs)``).
        """
        if int(n) < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        p = np.asarray(positions, dtype=np.int64).reshape(-1)
        if p.size and (self._size == 0 or p.min() < 0 or p.max() >= self._size):
            raise IndexError(f"positions must be in [0, {self._size}), got {p.min()}..{p.max()}")
        ks = np.arange(int(n))
        pos = p[:, None] + ks[None, :]  # (B, n)
        valid = pos < self._size
        slots = self._slots(np.minimum(pos, self._size - 1))
        ended = (self.terminated[slots] | self.truncated[slots]) & valid
        used = valid & (np.cumsum(ended, axis=1) - ended == 0)  # no episode end before step k
        m = used.sum(axis=1)  # >= 1: step 0 is always used
        powers = float(gamma) ** ks
        reward = (self.reward[slots] * powers * used).sum(axis=1).astype(np.float32)
        last = slots[np.arange(len(p)), m - 1]
        discount = np.where(self.terminated[last], 0.0, float(gamma) ** m).astype(np.float32)
        return self.obs[slots[:, 0]], reward, self.next_obs[last], discount

    def sample(self, batch_size: int) -> TransitionBatch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty buffer")
        return self.get(self.rng.integers(0, self._size, size=batch_size))

    def bootstrap_indices(self, num_members: int, size: int | None = None) -> np.ndarray:
        """``(E, size)`` positions drawn with replacement, one resample per member."""
        if self._size == 0:
            raise ValueError("cannot bootstrap an empty buffer")
        n = self._size if size is None else int(size)
        return self.rng.integers(0, self._size, size=(num_members, n))

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the buffer exactly, RNG state included."""
        data = self.get()
        out: dict[str, Any] = {f: getattr(data, f) for f in FIELDS}
        out["meta"] = np.array([self.obs_dim, self.action_dim, self.capacity])
        out["rng_state"] = np.array(repr(self.rng.bit_generator.state))
        return out

    def save(self, path: str | Path) -> Path:
        """Write the buffer to ``path`` (a ``.npz`` file), atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **self.state_dict())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ReplayBuffer:
        """Read a buffer written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as z:
            obs_dim, action_dim, capacity = (int(v) for v in z["meta"])
            buf = cls(obs_dim, action_dim, capacity)
            if len(z["obs"]):
                buf.add_batch(*(z[f] for f in FIELDS))
            buf.rng.bit_generator.state = ast.literal_eval(str(z["rng_state"]))
        return buf
